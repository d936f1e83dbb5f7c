name: short-hop
description: >-
  Take off, forward 0.8 m, land: the end-to-end test's flight (about 20 s). It stays within 2.5 m of the
  operator, since a fist (10 cm) at 3 m is under 25 px in the 1280×720 frame.
start: {distance_m: 1.5}
steps:
  - {gesture: thumbs_up, command: takeoff}
  - {gesture: victory, command: forward, distance_m: 0.8}
  - {gesture: fist, command: land}
