"""The base of the cameras a thread feeds (services/drone_agent/camera_thread.py): a streaming camera that gives the
newest image once, waits for the next, and stops its thread on close."""

import threading
import time

import numpy as np

from services.drone_agent.camera_thread import ThreadedCamera
from services.drone_agent.vehicle import Camera, CameraImage, StreamingCamera
from shared.latest import Latest


class Counting(ThreadedCamera[int]):
    """Sets 1, 2, 3 when told to, then waits for close."""

    def __init__(self) -> None:
        super().__init__(62.2, Latest[int]())
        self.go = threading.Event()
        self.done = threading.Event()

    def start(self) -> None:
        self._start_thread(self._feed, "test-camera")

    def _feed(self) -> None:
        if self.go.wait(5.0):
            for n in (1, 2, 3):
                self._newest.set(n)
            self.done.set()
        self._stop.wait(5.0)

    def _image(self, item: int) -> CameraImage:
        return CameraImage(bgr=np.zeros((2, 2, 3), np.uint8), capture_ns=item)


def test_a_threaded_camera_gives_the_newest_image_once_and_stops_its_thread():
    camera = Counting()
    assert isinstance(camera, Camera) and isinstance(camera, StreamingCamera) and camera.hfov_deg == 62.2
    camera.start()
    thread = camera._thread
    try:
        assert camera.wait_new(0.05) is False and camera.read() is None
        camera.go.set()
        assert camera.done.wait(5.0) and camera.wait_new(5.0)
        image = camera.read()
        assert image is not None and image.capture_ns == 3  # the newest; 1 and 2 were overwritten unread
        assert camera.read() is None and camera.wait_new(0.05) is False  # once
    finally:
        started = time.monotonic()
        camera.close()
    assert thread is not None and not thread.is_alive() and time.monotonic() - started < 2.0
    camera.close()  # twice is harmless
