name: square
description: >-
  The default demo, using every default gesture: take off, forward, left, up, hover, right, down, back, land
  (thumbs up means take off on the ground and "come back" in flight). The drone ends where it took off,
  1.5 m from the operator.
start: {distance_m: 1.5}
steps:
  - {gesture: thumbs_up, command: takeoff}
  - {gesture: victory, command: forward, distance_m: 0.6}
  - {gesture: point_left_user, command: left, distance_m: 0.6}
  - {gesture: pointing_up, command: up, distance_m: 0.5}
  - {gesture: open_palm, command: hover, hold_s: 2.0}
  - {gesture: point_right_user, command: right, distance_m: 0.6}
  - {gesture: thumbs_down, command: down, distance_m: 0.7}
  - {gesture: thumbs_up, command: back, distance_m: 0.6}
  - {gesture: fist, command: land}
