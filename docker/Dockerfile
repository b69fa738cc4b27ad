# One image for every role of a run: agent, world, recorder, the secrets step and (where the
# official eclipse/zenoh image cannot be had) the project's own router.  Build from the
# repository root, either way:
#
#   docker build -f docker/Dockerfile -t disagree .       # online: python:3.11-slim + PyPI
#   docker/build.sh --offline --bootstrap                 # offline (see docker/build.sh):
#       a Debian base made with debootstrap, wheels built on the host, no network in the build
#
# which is, for the offline build, the same Dockerfile with two build arguments:
#
#   docker build -f docker/Dockerfile -t disagree \
#       --build-arg PYTHON_IMAGE=disagree-base:bookworm --build-arg OFFLINE=1 .
#
# PYTHON_IMAGE is any Debian-like image with python3 (3.11, with venv) and useradd; OFFLINE=1
# installs only from docker/wheelhouse/ (`pip install --no-index --find-links`), which
# docker/build.sh fills with `pip wheel` on the host.  The image is laid out the same either
# way: a virtual environment in /opt/venv on PATH (the project in /opt/app, on its path), the
# non-root user `flock` (10001), no ENTRYPOINT.  The role is the command, exactly as on a host:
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
# Three stages: `build` installs the dependencies (binary wheels only) into a virtual
# environment, `project` installs the project from the whole build context (the packages
# pyproject.toml lists; .dockerignore keeps tests, docs, tools and outputs out), and the
# runtime copies only those two onto a clean base, so no pip, build backend, source tree or
# wheel reaches the final image.  Only classic-builder instructions: Debian's docker.io 20.10
# builds it as is.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# Instructions are ordered for the vfs storage driver too (Debian's docker.io where overlayfs
# is not an option): there every step, even ENV or LABEL, copies the whole filesystem so far,
# so the metadata comes first, while it is small, and the big layers last and few.

FROM ${PYTHON_IMAGE} AS build
# (docker/build.sh tags the project stage below, and prunes what earlier builds left, by this)
LABEL org.opencontainers.image.title="disagree-build"
# empty: from the package index; anything else: only from docker/wheelhouse/, no network
ARG OFFLINE=
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    PIP_NO_INPUT=1 \
    PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
WORKDIR /src
# The dependencies, in /opt/venv: from pyproject.toml alone, so a code change does not
# reinstall (nor copy again) numpy, scipy, zenoh and rerun.  The project goes to /opt/app,
# which the environment finds through a .pth file.  Left out: the installers and the Rerun
# viewer binary (rerun_cli, ~280 MB: containers write recordings, a viewer opens them
# elsewhere).
COPY pyproject.toml README.md ./
COPY docker/wheelhouse/ /wheels/
RUN if [ -n "$OFFLINE" ]; then echo "--no-index --find-links /wheels"; fi > /tmp/pip-from \
 && python3 -m venv /opt/venv \
 && python -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb')); \
print('\n'.join(d['project']['dependencies']))" > /tmp/requirements.txt \
 && pip install $(cat /tmp/pip-from) --only-binary=:all: -r /tmp/requirements.txt \
 && python -m pip uninstall -y pip setuptools \
 && rm -rf /opt/venv/lib/python3*/site-packages/rerun_cli /opt/venv/bin/rerun \
 && echo /opt/app > "$(python -c 'import sysconfig; print(sysconfig.get_path("purelib"))')/disagree.pth"

FROM build AS project
# the project from the whole context: whatever packages pyproject.toml lists, a regular (not
# editable) install with its data, by a throwaway pip; then every role must start (its
# --help imports all it needs)
COPY . ./
RUN python3 -m venv /tmp/installer \
 && /tmp/installer/bin/pip install $(cat /tmp/pip-from) --no-deps --target /opt/app . \
 && for role in agent world recorder protocol.router protocol.security; do \
        python -m $role --help > /dev/null || exit 1; done

FROM ${PYTHON_IMAGE} AS runtime
LABEL org.opencontainers.image.title="disagree" \
      org.opencontainers.image.description="Consensus-free flocking, every agent its own process over Zenoh"
# the PATH in full: an imported base (docker import) has none to extend
ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    RERUN_ANALYTICS=false \
    HOME=/home/flock
RUN groupadd --system --gid 10001 flock \
 && useradd --uid 10001 --gid flock --no-log-init --home-dir /home/flock --create-home \
        --shell /usr/sbin/nologin flock \
 && mkdir -p /runs /work \
 && chown flock:flock /runs /work \
 && chmod 1777 /home/flock
WORKDIR /work
EXPOSE 7447/tcp
USER 10001:10001
STOPSIGNAL SIGTERM
CMD ["python", "-m", "agent", "--help"]
# last, the two big layers: the dependencies (cached while pyproject.toml and the wheels stay
# the same), then the project (all a code change rebuilds)
COPY --from=build /opt/venv /opt/venv
COPY --from=project /opt/app /opt/app
