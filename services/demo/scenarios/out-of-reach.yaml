name: out-of-reach
description: >-
  The drone hovers 9 m from its operator, past the range at which their hand can be read, as a drone that
  drifted out there would. The operator calls it back (thumbs up) to 2.5 m and lands it (fist). At 9 m the thumbs
  up is not understood; after 5 s without a command the commander's range recovery (docs/safety.md) flies the
  drone towards the operator until it is within 4.5 m, where their gestures are read again. Run it with
  skyhand demo --scenario out-of-reach --pipeline long-range-appearance; --recover-after 0 turns the recovery off.
start: {distance_m: 9.0, flying: true}
steps:
  - {gesture: thumbs_up, command: back, distance_m: 6.5, timeout_s: 60}
  - {gesture: fist, command: land}
