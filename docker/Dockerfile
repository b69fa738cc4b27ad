# One image for every role of a run: agent, world, recorder (and, if wanted, the project's own
# router).  Build from the repository root:
#
#   docker build -f docker/Dockerfile -t disagree .
#
# The role is the command, exactly as on a host (there is no ENTRYPOINT):
#
#   docker run --rm disagree python -m agent    --run-id R --id auto --connect tcp/ROUTER:7447
#   docker run --rm disagree python -m world    --run-id R --expect 7 --connect tcp/ROUTER:7447
#   docker run --rm -v "$PWD/runs:/runs" disagree \
#       python -m recorder --run-id R --record-dir /runs --connect tcp/ROUTER:7447
#   docker run --rm -p 7447:7447 disagree python -m protocol.router --listen tcp/0.0.0.0:7447
#
# With no command it prints the agent's help.  Every process handles SIGTERM (docker stop)
# itself: the world ends the run, the recorder closes its file, agents leave.
#
# Two stages: the first installs the project and its dependencies (all binary wheels) into a
# virtual environment; the second copies only that environment onto a clean slim base, so no
# pip cache, build backend, source tree or compiler reaches the final image.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# dependencies first, so editing the code does not reinstall numpy, zenoh and rerun
COPY pyproject.toml README.md ./
RUN python -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb')); \
print('\n'.join(d['project']['dependencies']))" > /tmp/requirements.txt \
 && pip install --only-binary=:all: -r /tmp/requirements.txt
COPY agent ./agent
COPY world ./world
COPY protocol ./protocol
COPY recorder ./recorder
# a regular (not editable) install: the packages and world/scenarios/*.toml go to site-packages
RUN pip install --no-deps . \
 && python -c "import agent.process, world.process, recorder.process, protocol.router"
# the installers are not needed to run: leave them out of the copied environment
RUN python -m pip uninstall -y pip setuptools

FROM ${PYTHON_IMAGE} AS runtime
LABEL org.opencontainers.image.title="disagree" \
      org.opencontainers.image.description="Consensus-free flocking, every agent its own process over Zenoh"
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    RERUN_ANALYTICS=false \
    HOME=/home/flock
RUN groupadd --system --gid 10001 flock \
 && useradd --system --uid 10001 --gid flock --home-dir /home/flock --create-home \
        --shell /usr/sbin/nologin flock \
 && mkdir -p /runs /work \
 && chown flock:flock /runs /work \
 && chmod 1777 /home/flock
COPY --from=build /opt/venv /opt/venv
WORKDIR /work
EXPOSE 7447/tcp
USER 10001:10001
STOPSIGNAL SIGTERM
CMD ["python", "-m", "agent", "--help"]
