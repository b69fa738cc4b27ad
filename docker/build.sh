#!/usr/bin/env bash
# Build the project's image (docker/Dockerfile), online or offline.
#
#   docker/build.sh                          # online: python:3.11-slim-bookworm and PyPI
#   docker/build.sh --offline --bootstrap    # offline: no registry and no network in the build
#   docker/build.sh --offline --base IMAGE   # offline, on a base image you already have
#
# Offline, in three steps:
#   1. --bootstrap: if the base image (--base, default disagree-base:bookworm) is not there yet,
#      make it from Debian packages (root and debootstrap needed):
#        debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
#            bookworm ROOTFS MIRROR
#        tar -C ROOTFS -c . | docker import - disagree-base:bookworm
#      MIRROR is read at run time from this machine's own apt sources (or --mirror URL, or
#      DEBIAN_MIRROR); it is written nowhere in the repository.  An existing base is kept
#      (`docker rmi disagree-base:bookworm` to make it again).
#   2. the wheels, on the host: `pip wheel` of pyproject.toml's dependencies and build backend
#      into docker/wheelhouse/ (binary wheels only), with the host's python3 (--python PY),
#      which must be the base's minor version (3.11: cp311 wheels);
#   3. the image: docker build --network none --build-arg PYTHON_IMAGE=BASE --build-arg OFFLINE=1,
#      which installs with `pip install --no-index --find-links` from the wheelhouse.
#
# Options: --tag NAME (default disagree:latest, the image docker/compose.yaml runs; the build
# stage is tagged NAME-build:latest, the cache of the next build), --quiet (only errors and
# the summary), and after `--` anything for `docker build` itself.  DOCKER names the docker
# client (default: docker on PATH).  Images that earlier builds left untagged are pruned.
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
DOCKER=${DOCKER:-docker}
TAG=disagree:latest
DEFAULT_BASE=disagree-base:bookworm
BASE=
OFFLINE=
BOOTSTRAP=
QUIET=
MIRROR=${DEBIAN_MIRROR:-}
SUITE=bookworm
PYTHON=${PYTHON:-python3}
WHEELHOUSE=$ROOT/docker/wheelhouse

usage() { sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; }
die() { echo "build.sh: $*" >&2; exit 2; }
say() { [ -n "$QUIET" ] || echo "build.sh: $*"; }
run() { if [ -n "$QUIET" ]; then "$@" > /dev/null; else "$@"; fi; }

while [ $# -gt 0 ]; do
  case $1 in
    --offline) OFFLINE=1 ;;
    --bootstrap) BOOTSTRAP=1 OFFLINE=1 ;;
    --base) BASE=${2:?--base needs an image}; shift ;;
    --tag) TAG=${2:?--tag needs a name}; shift ;;
    --mirror) MIRROR=${2:?--mirror needs a URL}; shift ;;
    --python) PYTHON=${2:?--python needs an interpreter}; shift ;;
    --quiet) QUIET=1 ;;
    -h | --help) usage; exit 0 ;;
    --) shift; break ;;
    *) die "unknown option $1 (see --help)" ;;
  esac
  shift
done
if [ -n "$OFFLINE" ]; then BASE=${BASE:-$DEFAULT_BASE}; fi
command -v "$DOCKER" > /dev/null || die "no docker client ($DOCKER)"
"$DOCKER" info > /dev/null 2>&1 || die "the Docker engine does not answer (docker info)"

# The first Debian mirror of this machine's apt sources (one-line and deb822 formats) that
# serves the suite, else the first of the main archive; printed, never stored.
apt_mirror() {
  "$PYTHON" - "$SUITE" << 'EOF'
import glob, re, sys
suite = sys.argv[1]
entries = []  # (uri, suites)
files = ["/etc/apt/sources.list", *sorted(glob.glob("/etc/apt/sources.list.d/*"))]
for path in files:
    try:
        text = open(path).read()
    except OSError:
        continue
    if path.endswith(".sources"):
        for stanza in re.split(r"\n\s*\n", text):
            f = {}
            for line in stanza.splitlines():
                if line.startswith("#") or ":" not in line or line[0].isspace():
                    continue
                k, v = line.split(":", 1)
                f[k.strip().lower()] = v.split()
            if "deb" in f.get("types", []) and f.get("enabled", ["yes"]) != ["no"]:
                entries += [(u, f.get("suites", [])) for u in f.get("uris", [])]
    elif path.endswith(".list") or path == files[0]:
        for line in text.splitlines():
            line = re.sub(r"\[[^]]*\]", "", line.split("#", 1)[0]).split()
            if len(line) >= 3 and line[0] == "deb":
                entries.append((line[1], [line[2]]))
main = [(u, s) for u, s in entries if "security" not in u and u.startswith(("http", "file"))]
for uri, suites in main:
    if suite in suites:
        print(uri)
        sys.exit(0)
for uri, suites in main:
    if any("-" not in s and "/" not in s for s in suites):
        print(uri)
        sys.exit(0)
sys.exit(1)
EOF
}

bootstrap_base() {
  if "$DOCKER" image inspect "$BASE" > /dev/null 2>&1; then
    say "base $BASE is there already (docker rmi $BASE to make it again)"
    return
  fi
  [ "$(id -u)" = 0 ] || die "--bootstrap needs root (debootstrap)"
  command -v debootstrap > /dev/null || die "--bootstrap needs debootstrap (apt-get install debootstrap)"
  if [ -z "$MIRROR" ]; then
    MIRROR=$(apt_mirror) || die "no Debian mirror in /etc/apt/sources*: give --mirror URL"
  fi
  local rootfs t0=$SECONDS
  rootfs=$(mktemp -d /tmp/disagree-rootfs.XXXXXX)
  chmod 755 "$rootfs" # it becomes the image's /: mktemp's 0700 would lock out every user
  # shellcheck disable=SC2064
  trap "rm -rf '$rootfs'" EXIT
  say "bootstrapping $BASE: Debian $SUITE (minbase + python3) from this machine's apt mirror"
  run debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
    "$SUITE" "$rootfs" "$MIRROR" || die "debootstrap failed"
  # the packages' archives and lists are not needed in the image
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
    "$rootfs"/var/log/* "$rootfs"/tmp/* "$rootfs"/root/.cache
  tar -C "$rootfs" -c . | run "$DOCKER" import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["python3"]' \
    --message "debootstrap --variant=minbase $SUITE + python3" - "$BASE"
  rm -rf "$rootfs"
  trap - EXIT
  say "base $BASE made in $((SECONDS - t0)) s"
}

build_wheels() {
  local have want t0=$SECONDS
  "$DOCKER" image inspect "$BASE" > /dev/null 2>&1 \
    || die "no base image $BASE: make it with --bootstrap, or give one with --base"
  want=$("$DOCKER" run --rm --network none "$BASE" python3 -c \
    'import sys, platform; print("%d.%d %s" % (*sys.version_info[:2], platform.machine()))') \
    || die "$BASE has no python3"
  have=$("$PYTHON" -c \
    'import sys, platform; print("%d.%d %s" % (*sys.version_info[:2], platform.machine()))')
  [ "$have" = "$want" ] \
    || die "the base's Python is $want, the host's ($PYTHON) $have: give --python python${want% *}"
  say "wheels: pyproject.toml's dependencies for CPython $want, into docker/wheelhouse/"
  local reqs
  reqs=$(mktemp /tmp/disagree-reqs.XXXXXX)
  "$PYTHON" -c "import tomllib; d = tomllib.load(open('$ROOT/pyproject.toml', 'rb')); \
print('\n'.join(d['project']['dependencies'] + d['build-system']['requires']))" > "$reqs"
  find "$WHEELHOUSE" -maxdepth 1 -name '*.whl' -delete
  run "$PYTHON" -m pip wheel --quiet --only-binary=:all: --wheel-dir "$WHEELHOUSE" -r "$reqs" \
    || { rm -f "$reqs"; die "pip wheel failed"; }
  rm -f "$reqs"
  say "wheels: $(find "$WHEELHOUSE" -name '*.whl' | wc -l) in $((SECONDS - t0)) s"
}

t_start=$SECONDS
args=(-f "$ROOT/docker/Dockerfile")
if [ -n "$OFFLINE" ]; then
  [ -z "$BOOTSTRAP" ] || bootstrap_base
  build_wheels
  args+=(--network none --build-arg "PYTHON_IMAGE=$BASE" --build-arg OFFLINE=1)
elif [ -n "$BASE" ]; then
  args+=(--build-arg "PYTHON_IMAGE=$BASE")
fi
t_image=$SECONDS
say "image: $DOCKER build ${args[*]} -t $TAG $* $ROOT"
# the build stages first, tagged, so that their layers (the installed dependencies and
# project: the cache of the next build) survive the pruning below
run "$DOCKER" build "${args[@]}" --target project -t "${TAG%%:*}-build:latest" "$@" "$ROOT" \
  || die "docker build failed"
run "$DOCKER" build "${args[@]}" -t "$TAG" "$@" "$ROOT" || die "docker build failed"
# what earlier builds of this image left untagged (with the vfs storage driver, gigabytes)
for title in disagree disagree-build; do
  "$DOCKER" image prune --force --filter "label=org.opencontainers.image.title=$title" \
    > /dev/null || true
done
size=$("$DOCKER" image inspect --format '{{.Size}}' "$TAG")
echo "build.sh: $TAG built in $((SECONDS - t_image)) s ($((SECONDS - t_start)) s in all)," \
  "$((size / 1000000)) MB${BASE:+, on $BASE}"
