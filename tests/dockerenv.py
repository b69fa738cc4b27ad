"""A Docker engine for the tests: find one, build the image once, run compose projects that
are always torn down.

Everything goes through command lines (``docker``, ``docker compose`` or ``docker-compose``,
``docker/build.sh``), never through an SDK, so the tests use the engine as a user does.  Each
compose project gets a name of its own and its own folders (``--project-directory``: the
secrets and the recordings land in the test's temporary folder, not in the repository), and
:meth:`Project.down` removes whatever the project made, by its compose labels, even when
compose itself fails; containers made beside a project with :meth:`Project.create` go with
it.  Waiting is on conditions with deadlines, never on sleeps.
"""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import procs

ROOT = Path(__file__).resolve().parent.parent
DOCKER_DIR = ROOT / "docker"
COMPOSE = DOCKER_DIR / "compose.yaml"
PROJECT_ROUTER = DOCKER_DIR / "compose.project-router.yaml"
BUILD = DOCKER_DIR / "build.sh"
IMAGE = "disagree:latest"  # the image compose.yaml runs
DEFAULT_BASE = "python:3.11-slim-bookworm"  # the Dockerfile's default PYTHON_IMAGE
OFFLINE_BASE = "disagree-base:bookworm"  # what build.sh --bootstrap makes
FLOCK_UID = 10001  # the image's user, used for the containers when the tests run as root
PROJECT_LABEL = "com.docker.compose.project"
SERVICE_LABEL = "com.docker.compose.service"


def sh(
    cmd: Sequence[str],
    timeout: float = 120,
    check: bool = False,
    env: dict[str, str] | None = None,
    **kw: Any,
) -> subprocess.CompletedProcess[str]:
    """Run ``cmd`` (text output captured); ``check`` fails the test with its output."""
    try:
        res = subprocess.run(
            list(cmd),
            capture_output=True,
            text=True,
            timeout=timeout,
            env=env,
            stdin=subprocess.DEVNULL,
            **kw,
        )
    except subprocess.TimeoutExpired as e:
        raise AssertionError(f"`{' '.join(cmd)}` did not finish within {timeout} s") from e
    if check and res.returncode != 0:
        raise AssertionError(
            f"`{' '.join(cmd)}` exited {res.returncode}:\n{res.stdout[-3000:]}{res.stderr[-3000:]}"
        )
    return res


def wait_for(cond: Callable[[], Any], timeout: float, what: str, poll: float = 0.2) -> Any:
    """:func:`procs.wait_for`, polling less often (containers are slow to change)."""
    return procs.wait_for(cond, timeout, what, poll)


# -- the engine -------------------------------------------------------------------------------
@dataclass
class Engine:
    docker: str  # the client
    compose: list[str]  # ["docker", "compose"] or ["docker-compose"]

    def __call__(self, *args: str, timeout: float = 120, check: bool = False) -> Any:
        return sh([self.docker, *args], timeout=timeout, check=check)

    def has_image(self, name: str) -> bool:
        return self("image", "inspect", name, timeout=30).returncode == 0

    def can_pull(self, name: str) -> bool:
        """Whether ``name`` is here or a registry gives it (fails fast without a registry)."""
        if self.has_image(name):
            return True
        return self("pull", "--quiet", name, timeout=300).returncode == 0


@functools.cache
def engine() -> Engine | str:
    """A usable engine and compose, or the one-line reason why there is none."""
    docker = shutil.which("docker")
    if docker is None:
        return "no docker client"
    try:
        info = subprocess.run(
            [docker, "info", "--format", "{{.ServerVersion}}"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except subprocess.TimeoutExpired:
        return "the Docker engine does not answer (docker info timed out)"
    if info.returncode != 0 or not info.stdout.strip():
        why = (info.stderr.strip().splitlines() or ["no answer"])[-1]
        return f"no Docker engine ({why[:120]})"
    compose = None
    if sh([docker, "compose", "version"], timeout=30).returncode == 0:
        compose = [docker, "compose"]
    elif shutil.which("docker-compose"):
        compose = [shutil.which("docker-compose") or "docker-compose"]
    if compose is None:
        return "no docker compose plugin and no docker-compose"
    return Engine(docker, compose)


def offline_problem(eng: Engine) -> str | None:
    """Why the offline build cannot make its base here (None: it can)."""
    if eng.has_image(OFFLINE_BASE):
        return None
    if os.geteuid() != 0:
        return f"no registry, no {OFFLINE_BASE} and not root: cannot bootstrap a base"
    if shutil.which("debootstrap") is None:
        return "no registry and no debootstrap (apt-get install debootstrap) for a base"
    return None


@dataclass
class Built:
    mode: str  # "online" or "offline"
    seconds: float
    output: str


def build_image(eng: Engine) -> Built:
    """Build the image with docker/build.sh: online where the Dockerfile's default base can be
    had, else offline (bootstrapping the base if needed).  DISAGREE_DOCKER_BUILD=online or
    offline forces the choice."""
    mode = os.environ.get("DISAGREE_DOCKER_BUILD") or (
        "online" if eng.can_pull(DEFAULT_BASE) else "offline"
    )
    cmd = ["bash", str(BUILD)] + (["--offline", "--bootstrap"] if mode == "offline" else [])
    t0 = time.monotonic()
    res = sh([*cmd, "--quiet"], timeout=1800, env={**os.environ, "DOCKER": eng.docker})
    if res.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed:\n{res.stdout[-4000:]}{res.stderr[-4000:]}")
    return Built(mode, time.monotonic() - t0, res.stdout + res.stderr)


def owner() -> tuple[int, int]:
    """The uid:gid the project's containers run as: the tests' own, or the image's as root."""
    if os.geteuid() == 0:
        return FLOCK_UID, FLOCK_UID
    return os.getuid(), os.getgid()


free_port = procs.free_port  # one definition, in tests/procs.py


# -- compose projects -------------------------------------------------------------------------
_count = 0


@dataclass
class Project:
    """One compose project of docker/compose.yaml (and overrides) in a folder of its own."""

    eng: Engine
    tmp: Path
    files: list[Path]
    variables: dict[str, str]
    name: str = ""
    extra: list[str] = field(default_factory=list)  # containers started beside it
    followers: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def __post_init__(self) -> None:
        global _count
        _count += 1
        self.name = self.name or f"disagreetest{os.getpid()}x{_count}"
        # compose.yaml's relative paths resolve against the project directory: ./secure and
        # ../runs are then these, owned by the containers' user
        self.dir = self.tmp / "docker"
        self.secure = self.dir / "secure"
        self.runs = self.tmp / "runs"
        uid, gid = owner()
        for d in (self.dir, self.secure, self.runs, self.tmp / "out"):
            d.mkdir(parents=True, exist_ok=True)
            os.chown(d, uid, gid)
        # the user's COMPOSE_FILE or COMPOSE_PROJECT_NAME must not redirect the tests
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("COMPOSE_")}
        self.env.update(FLOCK_UID=str(uid), FLOCK_GID=str(gid), **self.variables)
        # vfs copies a whole image per container: creating nine can take longer than
        # docker-compose's default 60 s read timeout on a busy machine
        self.env["COMPOSE_HTTP_TIMEOUT"] = "600"
        self.env.setdefault("ROUTER_PORT", str(free_port()))

    @property
    def network(self) -> str:
        return f"{self.name}_default"

    def compose(self, *args: str, timeout: float = 300, check: bool = True) -> Any:
        cmd = [*self.eng.compose, "-p", self.name, "--project-directory", str(self.dir)]
        for f in self.files:
            cmd += ["-f", str(f)]
        return sh([*cmd, *args], timeout=timeout, check=check, env=self.env)

    def containers(self, service: str | None = None) -> list[str]:
        """Ids of the project's containers (of one service), running or not."""
        flt = ["--filter", f"label={PROJECT_LABEL}={self.name}"]
        if service:
            flt += ["--filter", f"label={SERVICE_LABEL}={service}"]
        res = self.eng("ps", "-aq", "--no-trunc", *flt, timeout=60, check=True)
        return res.stdout.split()

    def container(self, service: str) -> str:
        ids = self.containers(service)
        assert len(ids) == 1, f"{service}: {len(ids)} containers"
        return ids[0]

    def logs(self, cid: str, timestamps: bool = False) -> str:
        res = self.eng("logs", *(["--timestamps"] if timestamps else []), cid, timeout=60)
        return res.stdout + res.stderr

    def exit_code(self, cid: str, timeout: float) -> int:
        """Wait for a container to exit; its exit code."""
        res = self.eng("wait", cid, timeout=timeout, check=True)
        return int(res.stdout.strip())

    def state(self, cid: str) -> dict[str, Any]:
        res = self.eng("inspect", "--format", "{{json .State}}", cid, timeout=60, check=True)
        return json.loads(res.stdout)

    def create(self, name: str, image: str, cmd: list[str], *opts: str) -> str:
        """A container on the project's network (created now, so starting it later is quick:
        with the vfs storage driver creating one copies the whole image)."""
        full = f"{self.name}-{name}"
        self.extra.append(full)
        uid, gid = owner()
        self.eng(
            "create",
            "--name",
            full,
            "--network",
            self.network,
            "--user",
            f"{uid}:{gid}",
            "--label",
            f"{PROJECT_LABEL}-extra={self.name}",
            *opts,
            image,
            *cmd,
            timeout=300,
            check=True,
        )
        return full

    def follow_logs(self, cid: str, path: Path) -> None:
        """Keep a container's log in ``path`` from now on (it outlives the container)."""
        with open(path, "wb") as out:
            self.followers.append(
                subprocess.Popen(
                    [self.eng.docker, "logs", "--follow", "--timestamps", cid],
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                )
            )

    def wait_followers(self, timeout: float = 30) -> None:
        """Wait for the log followers to end (their containers are gone); kill the rest."""
        for p in self.followers:
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        self.followers.clear()

    def down(self) -> None:
        """Stop and remove everything of this project, whatever state it is in."""
        try:
            self.compose("down", "--volumes", "--remove-orphans", timeout=600, check=False)
        finally:
            self.wait_followers()
            left = self.containers() + self.extra
            if left:
                self.eng("rm", "-f", "--volumes", *left, timeout=600)
            nets = self.networks()
            if nets:
                self.eng("network", "rm", *nets, timeout=120)

    def networks(self) -> list[str]:
        """Ids of the networks this project made."""
        flt = f"label={PROJECT_LABEL}={self.name}"
        return self.eng("network", "ls", "-q", "--filter", flt, timeout=60).stdout.split()


def log_times(text: str, pattern: str) -> list[float]:
    """Times (s since the epoch) of the lines of a `--timestamps` log that match ``pattern``."""
    import datetime as dt

    out = []
    for line in text.splitlines():
        mo = re.match(r"(?:\S+\s+\|\s+)?(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d)(\.\d+)?Z?\s", line)
        if mo and re.search(pattern, line):
            frac = float("0" + mo.group(2)) if mo.group(2) else 0.0
            t = dt.datetime.fromisoformat(mo.group(1)).replace(tzinfo=dt.UTC).timestamp()
            out.append(t + frac)
    return out
