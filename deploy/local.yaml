# Everything on one host, loopback only (the default when no profile is given).
drone: sky1
bus:
  mode: client
  connect: ["tcp/127.0.0.1:7447"]
  multicast_scouting: false
