name: square
description: >-
  The default demo, using every default gesture: take off, forward, left, up, hover, right, down, up, land.
  There is no "back" gesture, so the drone ends 0.6 m farther out than it started, about 2.1 m from the
  operator (2.3 m at most), where a fist is still large enough to be recognised.
start: {distance_m: 1.5}
steps:
  - {gesture: thumbs_up, command: takeoff}
  - {gesture: victory, command: forward, distance_m: 0.6}
  - {gesture: point_left_user, command: left, distance_m: 0.6}
  - {gesture: pointing_up, command: up, distance_m: 0.5}
  - {gesture: open_palm, command: hover, hold_s: 2.0}
  - {gesture: point_right_user, command: right, distance_m: 0.6}
  - {gesture: thumbs_down, command: down, distance_m: 0.7}
  - {gesture: thumbs_up, command: up, distance_m: 0.3}
  - {gesture: fist, command: land}
