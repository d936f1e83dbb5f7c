# Which gesture makes the drone do what. Edit freely, or pass your own file:
#   skyhand run commander --map my_map.yaml
# Directions are the operator's: forward = away from you, left = your left.
# A gesture may map to one command, or to one per flight state (landed / flying).
speed_mps: 0.5            # horizontal speed of a move command
vertical_speed_mps: 0.4   # speed of up / down
commands:
  open_palm: hover
  fist: land
  thumbs_up: {landed: takeoff, flying: back}   # in flight: "come back to me"
  thumbs_down: down
  pointing_up: up
  point_left_user: left
  point_right_user: right
  victory: forward
# Shapes that are never commands: the drone stops moving and holds.
rejection: [other, none]
