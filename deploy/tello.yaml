# A DJI Tello flown from a laptop on the Tello's own Wi-Fi (docs/vehicles.md). The laptop runs the drone agent;
# the rest may run on it too (`skyhand up` is for the simulator) or on edge hosts that reach it on another interface.
#
#   laptop: skyhand router
#           skyhand run drone-agent --profile deploy/tello.yaml
#           skyhand run safety-monitor ; skyhand run commander ; skyhand run vision-worker
drone: sky1
bus:
  mode: client
  connect: ["tcp/127.0.0.1:7447"]
  multicast_scouting: false
services:
  drone-agent:
    vehicle: tello
    fps: 15                    # the Tello's stream is 720p at about 30 fps; 15 is what the workers need
    tello:
      host: 192.168.10.1       # the Tello on its own access point
      home_m: [2.0, 0.0, 0.0]  # where it stands: 2 m in front of the operator ...
      power_on_yaw_deg: 180.0  # ... set down facing the operator when switched on
