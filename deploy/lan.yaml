# Services on several hosts of one LAN. Explicitly opt-in: it listens beyond loopback and turns
# multicast scouting on, so clients find the router without being told its address.
#
#   edge host:        skyhand router --profile deploy/lan.yaml
#   every other host: skyhand run <service> --profile deploy/lan.yaml [--connect tcp/EDGE_IP:7447]
drone: sky1
bus:
  mode: client
  connect: []                  # rely on scouting; or list tcp/EDGE_IP:7447 here or with --connect
  listen: ["tcp/0.0.0.0:7447"] # used by `skyhand router`
  multicast_scouting: true
services:
  drone-agent:
    fps: 15                    # what a DJI Tello streams
  commander:
    slot_s: 1.0
  vision-worker:
    pipeline: tracking         # or long-range, long-range-appearance (operator 5 m+ away), whole-frame
