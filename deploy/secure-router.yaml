# The router of a LAN deployment that admits only known users, and lets each put only on its role's keys
# (docs/safety.md, "Who may publish"). The users file and the passwords stay on the hosts, never in the repository.
#
#   edge host:   skyhand router --profile deploy/secure-router.yaml
#   other hosts: SKYHAND_ZENOH_USER=<user> SKYHAND_ZENOH_PASSWORD=<password> \
#                skyhand run <service> --profile deploy/secure.yaml --connect tcp/EDGE_IP:7447
drone: sky1
bus:
  mode: router
  listen: ["tcp/0.0.0.0:7447"]
  multicast_scouting: false
  users_file: ~/.config/skyhand/zenoh/users   # lines of user:password, readable by the router's owner only
  roles:                                      # user -> what it may publish as
    companion: [drone-agent]
    commander: [commander]
    safety: [safety-monitor]
    edge-1: [vision-worker]
    edge-2: [vision-worker]
    operator: [operator, observer]            # skyhand model push, skyhand status
