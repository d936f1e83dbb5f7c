# Every other host of a deployment behind deploy/secure-router.yaml: the user comes from $SKYHAND_ZENOH_USER (or
# user: here), its password from $SKYHAND_ZENOH_PASSWORD or password_file. The drone's command-channel key
# (skyhand keys) is found as always: $SKYHAND_KEY_FILE or ~/.config/skyhand/keys/DRONE.key.
drone: sky1
bus:
  mode: client
  connect: []                                  # give the router with --connect tls/EDGE_NAME:7447
  multicast_scouting: false
  password_file: ~/.config/skyhand/zenoh/password
  tls:
    root_ca: ~/.config/skyhand/tls/ca.pem
    certificate: ~/.config/skyhand/tls/host.pem
    private_key: ~/.config/skyhand/tls/host.key
