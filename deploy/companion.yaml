# A PX4 or ArduPilot multicopter with a Raspberry Pi companion computer (docs/vehicles.md). The companion runs the
# drone agent; the router and the other services run on an edge host it reaches over Wi-Fi or a LAN.
#
#   edge:      skyhand router --listen tcp/0.0.0.0:7447 ; skyhand run commander ; ...
#   companion: skyhand run drone-agent --profile deploy/companion.yaml --connect tcp/EDGE_IP:7447
drone: sky1
bus:
  mode: client
  connect: []                  # give the edge with --connect tcp/EDGE_IP:7447
  multicast_scouting: false
services:
  drone-agent:
    vehicle: mavlink
    fps: 15
    mavlink:
      endpoint: /dev/serial0   # the flight controller's TELEM port on the Pi's UART
      baud: 921600             # SERIALn_BAUD (ArduPilot) / SER_TEL2_BAUD (PX4) must match
      autopilot: auto          # told by the heartbeat
      camera: 0                # /dev/video0; or a GStreamer pipeline, or a video file
      home_m: [2.0, 0.0, 0.0]  # take-off spot: 2 m in front of the operator, facing them
