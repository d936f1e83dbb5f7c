# The router of a LAN deployment that admits only known users, and lets each put only on its role's keys
# (docs/safety.md, "Who may publish"). The users file and the passwords stay on the hosts, never in the repository.
#
#   edge host:   skyhand router --profile deploy/secure-router.yaml
#   other hosts: SKYHAND_ZENOH_USER=<user> SKYHAND_ZENOH_PASSWORD=<password> \
#                skyhand run <service> --profile deploy/secure.yaml --connect tls/EDGE_NAME:7447
# Mutual TLS: every host has a certificate signed by the deployment's CA (docs/safety.md says how to make them).
drone: sky1
bus:
  mode: router
  listen: ["tls/0.0.0.0:7447"]
  multicast_scouting: false
  users_file: ~/.config/skyhand/zenoh/users   # lines of user:password, readable by the router's owner only
  roles:                                      # user -> what it may publish as
    companion: [drone-agent]
    commander: [commander]
    safety: [safety-monitor]
    edge-1: [vision-worker]
    edge-2: [vision-worker]
    operator: [operator, observer]            # skyhand model push, skyhand status
  tls:
    root_ca: ~/.config/skyhand/tls/ca.pem
    certificate: ~/.config/skyhand/tls/host.pem   # this host's, for the name the others connect to
    private_key: ~/.config/skyhand/tls/host.key
