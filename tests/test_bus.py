"""The Zenoh adapter on loopback: a router from Python, typed pub/sub, drops, liveliness."""

import threading
import time

import pytest
from waiting import wait_until

from services.launcher import free_port
from shared.bus import Bus, QoS, run_router
from shared.codec import encode
from shared.config import BusSettings
from shared.keys import Service, Topic
from shared.messages import Safety, SafetyLevel


def test_typed_pubsub_drops_garbage_and_keeps_running(router):
    settings = BusSettings(connect=[router])
    a = Bus(settings, "sky1", Service.SAFETY_MONITOR, "a")
    b = Bus(settings, "sky1", Service.DRONE_AGENT, "b")
    got: list[Safety] = []
    try:
        b.subscribe(Topic.SAFETY, Safety, got.append)
        pub = a.publisher(Topic.SAFETY, QoS.COMMAND)
        time.sleep(0.3)
        # What any session on the network could put on the key: garbage, and another drone's message.
        a.session.put(pub.key, b"not a message")
        a.session.put(pub.key, encode(Safety(drone="other", seq=0, stamp_ns=1, level=SafetyLevel.HOVER)))
        sent = pub.put(Safety(stamp_ns=1, level=SafetyLevel.LAND, reason="x"))
        assert (sent.drone, sent.seq, sent.sender) == ("sky1", 0, "a")  # stamped by the publisher
        assert wait_until(lambda: len(got) == 1)
        assert got[0].level is SafetyLevel.LAND and got[0].sender == "a"
        assert pub.put(Safety(stamp_ns=2, level=SafetyLevel.LAND)).seq == 1
        assert wait_until(lambda: b.drops.total == 2)
        assert any("not msgpack" in k for k in b.drops.counts)
        assert any("drone 'other'" in k for k in b.drops.counts)
    finally:
        a.close()
        b.close()


def test_liveliness_sees_services_come_and_go(router):
    settings = BusSettings(connect=[router])
    watcher = Bus(settings, "sky1", Service.SAFETY_MONITOR, "watch")
    events: list[tuple[str, bool]] = []
    try:
        watcher.watch_alive(Service.VISION_WORKER, lambda i, alive: events.append((i, alive)))
        worker = Bus(settings, "sky1", Service.VISION_WORKER, "w1")
        assert wait_until(lambda: ("w1", True) in events)
        worker.close()
        assert wait_until(lambda: ("w1", False) in events)
    finally:
        watcher.close()


def test_a_router_joined_to_another_carries_messages_and_liveliness_across():
    """A companion's router started with connect= the edge's, before the edge's is up: once it is, a client of each
    sees the other's messages and liveliness, as an onboard vision worker's gestures reach the edge's commander."""
    edge_endpoint, companion = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    stop = threading.Event()
    routers = [threading.Thread(target=run_router, args=([companion], stop), kwargs={"connect": [edge_endpoint]},
                                daemon=True),
               threading.Thread(target=run_router, args=([edge_endpoint], stop), daemon=True)]
    routers[0].start()
    time.sleep(1.0)  # the companion's router is retrying an edge that is not there yet
    routers[1].start()
    edge = Bus(BusSettings(connect=[edge_endpoint]), "sky1", Service.COMMANDER, "edge", give_up_after_s=10.0)
    onboard = None
    got: list[Safety] = []
    events: list[tuple[str, bool]] = []
    try:
        edge.subscribe(Topic.SAFETY, Safety, got.append)
        edge.watch_alive(Service.VISION_WORKER, lambda i, alive: events.append((i, alive)))
        onboard = Bus(BusSettings(connect=[companion]), "sky1", Service.VISION_WORKER, "onboard",
                      give_up_after_s=10.0)
        assert wait_until(lambda: ("onboard", True) in events, 20.0), events
        pub = onboard.publisher(Topic.SAFETY, QoS.COMMAND)
        assert wait_until(lambda: (pub.put(Safety(stamp_ns=1, level=SafetyLevel.HOVER)) and bool(got)), 10.0)
        assert got[0].level is SafetyLevel.HOVER
    finally:
        if onboard is not None:
            onboard.close()
        edge.close()
        stop.set()
        for thread in routers:
            thread.join(5)


def test_a_joined_router_rejoins_an_edge_router_that_went_away_and_came_back():
    """The link to the edge drops (its router stops) and comes back: the companion's router joins it again by itself,
    and an onboard client's messages reach the edge once more."""
    edge_endpoint, companion = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    stops = {name: threading.Event() for name in ("companion", "edge", "edge-again")}
    threads = [threading.Thread(target=run_router, args=([companion], stops["companion"]),
                                kwargs={"connect": [edge_endpoint]}, daemon=True)]

    def start_edge(name: str) -> None:
        threads.append(threading.Thread(target=run_router, args=([edge_endpoint], stops[name]), daemon=True))
        threads[-1].start()

    threads[0].start()
    start_edge("edge")
    onboard = Bus(BusSettings(connect=[companion]), "sky1", Service.VISION_WORKER, "onboard", give_up_after_s=10.0)
    pub = onboard.publisher(Topic.SAFETY, QoS.COMMAND)

    def reaches_the_edge(instance: str) -> bool:
        edge = Bus(BusSettings(connect=[edge_endpoint]), "sky1", Service.COMMANDER, instance, give_up_after_s=10.0)
        got: list[Safety] = []
        try:
            edge.subscribe(Topic.SAFETY, Safety, got.append)
            return wait_until(lambda: (pub.put(Safety(drone="sky1", seq=1, stamp_ns=1, level=SafetyLevel.HOVER))
                                       or bool(got)), 20.0)
        finally:
            edge.close()

    try:
        assert reaches_the_edge("before")
        stops["edge"].set()
        threads[-1].join(5)
        start_edge("edge-again")
        assert reaches_the_edge("after")
    finally:
        onboard.close()
        for stop in stops.values():
            stop.set()
        for thread in threads:
            thread.join(5)


def test_a_client_waits_for_a_router_that_starts_later_and_can_be_stopped_meanwhile():
    from shared.bus import StoppedWhileConnecting, open_session

    port = free_port()
    settings = BusSettings(connect=[f"tcp/127.0.0.1:{port}"])
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    started = time.monotonic()
    with pytest.raises(StoppedWhileConnecting, match=str(port)):
        open_session(settings, stop)
    assert time.monotonic() - started < 3.0

    router_stop = threading.Event()
    later = threading.Timer(1.0, run_router, args=([f"tcp/127.0.0.1:{port}"], router_stop))
    later.start()
    try:
        # Bounded: a router that never comes fails the test instead of hanging it.
        bus = Bus(settings, "sky1", Service.COMMANDER, "late", give_up_after_s=20.0)
        bus.close()
    finally:
        router_stop.set()
        later.join(5)


def test_shared_memory_can_be_turned_off_for_hosts_that_share_a_machine():
    import json

    from shared.bus import zenoh_config

    assert json.loads(zenoh_config(BusSettings()).get_json("transport/shared_memory/enabled")) is True
    off = zenoh_config(BusSettings(shared_memory=False))
    assert json.loads(off.get_json("transport/shared_memory/enabled")) is False


def test_over_zenoh_a_drone_with_a_key_obeys_only_what_is_signed_with_it(router, tmp_path):
    from shared import auth

    ours, theirs = tmp_path / "sky1.key", tmp_path / "stranger.key"
    auth.write_key(ours, auth.new_key())
    auth.write_key(theirs, auth.new_key())
    agent = Bus(BusSettings(connect=[router], key_file=str(ours)), "sky1", Service.DRONE_AGENT, "agent")
    monitor = Bus(BusSettings(connect=[router], key_file=str(ours)), "sky1", Service.SAFETY_MONITOR, "monitor")
    stranger = Bus(BusSettings(connect=[router], key_file=str(theirs)), "sky1", Service.RECORDER, "intruder")
    got: list[Safety] = []
    try:
        agent.subscribe(Topic.SAFETY, Safety, got.append)
        time.sleep(0.3)
        sent = monitor.publisher(Topic.SAFETY, QoS.COMMAND).put(Safety(stamp_ns=1, level=SafetyLevel.LAND))
        assert wait_until(lambda: len(got) == 1) and got[0] == sent
        stranger.publisher(Topic.SAFETY, QoS.COMMAND).put(Safety(stamp_ns=2, level=SafetyLevel.NOMINAL))
        stranger.session.put(agent.key(Topic.SAFETY), encode(sent))  # the genuine verdict, captured and resent
        assert wait_until(lambda: agent.drops.total == 2), agent.drops.counts
        assert len(got) == 1
        assert any("forged or altered" in k for k in agent.drops.counts)
        assert any("replayed" in k for k in agent.drops.counts)
    finally:
        for bus in (agent, monitor, stranger):
            bus.close()
