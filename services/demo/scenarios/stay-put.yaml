name: stay-put
description: take off, hold with an open palm, then show a non-command hand shape that must move nothing, land
start: {distance_m: 1.5}
steps:
  - {gesture: thumbs_up, command: takeoff}
  - {gesture: open_palm, command: hover, hold_s: 3.0, max_drift_m: 0.3}
  - {gesture: other, command: hover, hold_s: 4.0, max_drift_m: 0.3}
  - {gesture: fist, command: land}
