# A whole run in containers: a Zenoh router (the official image), the world, the recorder and
# 7 agents, each its own container, the heterogeneous scenario end to end.  From the
# repository's root (`docker compose`, or Debian's `docker-compose` 1.29: the same arguments):
#
#   mkdir -p runs docker/secure
#   docker compose -f docker/compose.yaml up --build --scale agent=7
#   docker compose -f docker/compose.yaml down
#
# Where eclipse/zenoh cannot be pulled, add `-f docker/compose.project-router.yaml` (the
# project's own router from the project image, on the same generated config) and build the
# image with docker/build.sh first (--offline --bootstrap without a registry; then no --build).
# To watch the run live in a Rerun viewer on the host, add `-f docker/compose.live.yaml`.
#
# Secure by default: the `secrets` service first writes fresh credentials, the run's access
# control list and one Zenoh config per process into docker/secure/ (python -m
# protocol.security init --force: it replaces the previous up's); the router authenticates
# every process and applies the ACL, and every process logs in with its own file
# (--zenoh-config /secure/<user>.json5).  Each container gets only the files it reads, each
# bind-mounted on its own (all containers run as the same FLOCK_UID, so a mounted file is a
# readable file): the router router.json5 and users.txt, the world world.json5, the recorder
# recorder.json5, the agents agent.json5 (replicated agents, --id auto, share the user
# `agent`).  See the README's Security section.
#
# The world waits for AGENTS agents (--expect) and for the recorder (--wait-recorder), runs
# the scenario in lockstep and exits; the agents and the recorder exit after it, the recording
# is runs/${RUN_ID}.rrd on the host.  The router keeps running: `docker compose down` (or
# Ctrl-C) stops it; run `down` before the next `up`, which runs the secrets step again (a
# router still running would not know the new credentials).  `down` while a run is going
# stops the world first (it depends on the agents and the recorder, so it is stopped before
# them): on SIGTERM it ends the run and tells the agents, and the recorder, stopped after it
# with a long grace period, closes a complete file.
#
# Variables (environment, or docker/.env, which also names the project `disagree`): RUN_ID
# (compose), SEED (0), AGENTS (7: also pass --scale agent=$AGENTS), FLOCK_UID/FLOCK_GID
# (10001: the user of every project process; set them to `id -u`/`id -g` so they can write to
# the runs/ and docker/secure/ folders you own, and read their credentials there; as root,
# chown those folders to 10001 instead), ROUTER_PORT (7447: the router's port on the host),
# ZENOH_VERSION (the router image tag: keep it the Zenoh version of the eclipse-zenoh package
# the image installs).

x-process: &process
  image: disagree:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true # tini as PID 1 forwards SIGTERM to the process and reaps it
  user: "${FLOCK_UID:-10001}:${FLOCK_GID:-10001}"
  restart: "no"
  stop_signal: SIGTERM
  stop_grace_period: 15s
  environment:
    RERUN_ANALYTICS: "false"
  healthcheck:
    # The container runs exactly as long as its process, so "running" already means the
    # process is alive; this adds that the router is reachable from it over the network.
    test:
      - CMD
      - python
      - -c
      - import socket; socket.create_connection(('router', 7447), timeout=2).close()
    interval: 10s
    timeout: 5s
    retries: 3
    start_period: 5s

services:
  secrets:
    <<: *process
    command:
      - python
      - -m
      - protocol.security
      - init
      - /secure
      - --run-id
      - ${RUN_ID:-compose}
      - --n
      - ${AGENTS:-7}
      - --auto-agents
      - --listen
      - tcp/0.0.0.0:7447
      - --force
    volumes:
      - ./secure:/secure # the only container that sees the whole folder
    healthcheck:
      disable: true

  router:
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    # router.json5, written by the secrets service: the router's network settings (those of
    # python -m protocol.router, listening on tcp/0.0.0.0:7447), the users and the run's ACL
    command: ["-c", "/secure/router.json5"]
    volumes:
      - ./secure/router.json5:/secure/router.json5:ro
      - ./secure/users.txt:/secure/users.txt:ro # router.json5's dictionary_file
    depends_on:
      secrets:
        condition: service_completed_successfully
    ports:
      # agents on other hosts join with --connect tcp/THIS_HOST:7447 (ROUTER_PORT: the host's)
      - "${ROUTER_PORT:-7447}:7447"
    restart: "no"
    stop_signal: SIGTERM
    stop_grace_period: 5s
    healthcheck:
      test: ["CMD", "nc", "-z", "127.0.0.1", "7447"] # busybox nc in the Alpine image
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 2s

  recorder:
    <<: *process
    command:
      - python
      - -m
      - recorder
      - --run-id
      - ${RUN_ID:-compose}
      - --connect
      - tcp/router:7447
      - --zenoh-config
      - /secure/recorder.json5
      - --record-dir
      - /runs
      - --n
      - ${AGENTS:-7}
      - --seed
      - ${SEED:-0}
    volumes:
      - ../runs:/runs
      - ./secure/recorder.json5:/secure/recorder.json5:ro
    stop_grace_period: 60s # let it write the last steps and close the file
    depends_on:
      router:
        condition: service_healthy

  agent:
    <<: *process
    command:
      - python
      - -m
      - agent
      - --run-id
      - ${RUN_ID:-compose}
      - --id
      - auto
      # the world starts after every agent (depends_on below): with vfs, creating the 7
      # containers took over the agents' default 30 s once; they wait as long as the world
      # waits for them (its --start-timeout), as spawn's agents do
      - --join-timeout
      - "120"
      - --connect
      - tcp/router:7447
      - --zenoh-config
      - /secure/agent.json5
      - --n
      - ${AGENTS:-7}
      - --seed
      - ${SEED:-0}
    volumes:
      - ./secure/agent.json5:/secure/agent.json5:ro
    deploy:
      replicas: 7 # so a plain `up` runs the scenario's 7; --scale agent=N overrides
    depends_on:
      router:
        condition: service_healthy

  world:
    <<: *process
    command:
      - python
      - -m
      - world
      - --run-id
      - ${RUN_ID:-compose}
      - --connect
      - tcp/router:7447
      - --zenoh-config
      - /secure/world.json5
      - --expect
      - ${AGENTS:-7}
      - --wait-recorder
      - --n
      - ${AGENTS:-7}
      - --seed
      - ${SEED:-0}
    volumes:
      - ./secure/world.json5:/secure/world.json5:ro
    depends_on:
      router:
        condition: service_healthy
      recorder:
        condition: service_started
      agent:
        condition: service_started
