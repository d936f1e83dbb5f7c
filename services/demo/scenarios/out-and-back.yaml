name: out-and-back
description: >-
  Long range: take off 1.5 m from the operator, fly forward to 10 m from them (victory held all the way), hover
  there, come back (thumbs up in flight) to 2 m, land. At 10 m a hand is about 14 px tall on the 720p camera;
  run it with the long-range-appearance pipeline: skyhand demo --scenario out-and-back --pipeline
  long-range-appearance (the range guard holds the drone at 7 m unless --max-range says otherwise).
start: {distance_m: 1.5}
steps:
  - {gesture: thumbs_up, command: takeoff}
  - {gesture: victory, command: forward, distance_m: 8.5, timeout_s: 60}
  - {gesture: open_palm, command: hover, hold_s: 2.0}
  - {gesture: thumbs_up, command: back, distance_m: 8.0, timeout_s: 60}
  - {gesture: fist, command: land}
