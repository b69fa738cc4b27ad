# Override of docker/compose.yaml for where the official eclipse/zenoh image cannot be pulled
# (no registry reachable): the router service runs the project's own router, `python -m
# protocol.router`, from the project image, on the same generated configuration and the same
# two mounted files (/secure/router.json5: the router's network settings, the users and the
# run's ACL; /secure/users.txt).  It also logs the refusals (`denied: ...`, `refused a
# connection: ...`; README, "Security", says which).
#
#   docker compose -f docker/compose.yaml -f docker/compose.project-router.yaml up --scale agent=7
#
# (or docker-compose, or COMPOSE_FILE=docker/compose.yaml:docker/compose.project-router.yaml
# once, then plain commands).  Everything else is as in compose.yaml.
services:
  router:
    image: disagree:latest
    init: true
    user: "${FLOCK_UID:-10001}:${FLOCK_GID:-10001}" # it reads the 0600 files of the secrets step
    # --listen as well: the router's flags override the file's endpoints (default loopback)
    command:
      - python
      - -m
      - protocol.router
      - --zenoh-config
      - /secure/router.json5
      - --listen
      - tcp/0.0.0.0:7447
    environment:
      RERUN_ANALYTICS: "false"
    healthcheck:
      # no nc in the project image: the same check with Python
      test:
        - CMD
        - python
        - -c
        - import socket; socket.create_connection(('127.0.0.1', 7447), timeout=2).close()
