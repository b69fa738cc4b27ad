# Override of docker/compose.yaml: the recorder also streams the run live (`--serve`), for a
# Rerun viewer on the host, while it writes runs/${RUN_ID}.rrd as before:
#
#   docker compose -f docker/compose.yaml -f docker/compose.live.yaml up --build --scale agent=7
#   rerun --connect rerun+http://127.0.0.1:9876/proxy    # on the host, any time during the run
#
# (with docker/compose.project-router.yaml too where eclipse/zenoh cannot be pulled: any
# order after compose.yaml).  A viewer that connects late still gets the run from its start.
# The stream listens on every interface of the recorder's container (--serve-host 0.0.0.0)
# and is published on the host's port VIEWER_PORT (9876; choose another where a Rerun viewer
# already listens on 9876).  It has no authentication: Compose publishes it on every
# interface of the host, so use this override only on a host and network you trust, or
# publish it on the loopback only (`127.0.0.1:${VIEWER_PORT:-9876}:9876`).  For late
# viewers the stream keeps the run in the recorder's memory, up to 1 GiB (Rerun's server's
# default; `--serve-memory AMOUNT` after `--serve` changes it): for runs of hours, record to
# the file alone.
#
# The command is compose.yaml's recorder command with the three flags added at the end
# (tests/test_docker.py checks that it stays so).
services:
  recorder:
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
      - --serve
      - --serve-host
      - 0.0.0.0
    ports:
      - "${VIEWER_PORT:-9876}:9876"
