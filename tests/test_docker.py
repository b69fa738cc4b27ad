"""The Docker files: checked without an engine, then built and run for real (issues 6 and 14).

Without an engine: docker/compose.yaml (and the override that runs the project's own router)
parses and uses only keys we know Compose has; every command in it is an invocation of the
project's CLIs for one and the same run; the router's config is one a Zenoh router opens with;
the Dockerfile installs the whole build context, which .dockerignore trims to what the image
needs, and runs as a non-root user; and the compose file's own commands, run as host
processes against a router using its config, complete a recorded 7-agent run.

With an engine (skipped, with the reason, where none is usable; `.ci/run` starts one where it
can): docker/build.sh builds the image (online where the Dockerfile's default base can be
pulled, else offline from a bootstrapped Debian base and host-built wheels); compose runs
secrets, router, recorder, world and 7 agents in containers, and the recording, read back on
the host by tools/review.py, is the in-process run of the same scenario and seed bit for bit,
while a container without credentials gets no session and one with agent 3's credentials
tries to command agent 5 for every step, and a viewer on the host reading the recorder's live
stream (docker/compose.live.yaml) gets the same recording; and `compose down` in the middle
of a run leaves a complete recording of the steps run so far.  Where the official
eclipse/zenoh image cannot be pulled, the router is the project's own
(docker/compose.project-router.yaml).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from fnmatch import fnmatch
from pathlib import Path
from typing import Any

import dockerenv as de
import numpy as np
import pytest
from procs import ROOT, Procs, env, free_port, save_stream, wait_for

from recorder.readback import load

DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
PROJECT_ROUTER = DOCKER / "compose.project-router.yaml"
LIVE = DOCKER / "compose.live.yaml"
DOCKERFILE = DOCKER / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
ROUTER_ENDPOINT = "tcp/router:7447"
SECURE = "/secure"  # where every project service finds the run's credentials
N = 7
RUN_ID = "ctest"  # of the compose runs in a Docker engine
RUN_SERVICES = ("recorder", "agent", "world")  # a run's services, after secrets and router
STEPS = 3000  # the heterogeneous scenario: 60 s at ts = 0.02 s
# attack rounds of the intruder with agent 3's credentials, each a forged command for agent 5
# for every step (and as many forged beacons): a few, as in test_security's control run.  A
# flood for the whole run (--rounds 0) slows the router down in containers on 2 cores until
# the world misses a step: a denial of service the ACL does not claim to stop.
ROUNDS = 3
# flags of a process that do not shape the run (everything else must be the same everywhere)
PROCESS_FLAGS = {"--connect", "--zenoh-config", "--id", "--expect", "--wait-recorder"}
PROCESS_FLAGS |= {"--join-timeout"}
PROCESS_FLAGS |= {"--record-dir", "--out", "--log-level"}

# Service keys of the Compose specification these files may use (a typo fails the test).
SERVICE_KEYS = {
    "image",
    "build",
    "command",
    "entrypoint",
    "environment",
    "volumes",
    "ports",
    "user",
    "init",
    "restart",
    "stop_signal",
    "stop_grace_period",
    "healthcheck",
    "depends_on",
    "deploy",
    "working_dir",
    "networks",
    "labels",
    "attach",
}
HEALTH_KEYS = {"test", "interval", "timeout", "retries", "start_period", "disable"}


# -- reading the files ------------------------------------------------------------------------
def interpolate(text: str, variables: dict[str, str] | None = None, where: str = "") -> str:
    """Compose's variable syntax: ${VAR}, ${VAR:-default}, ${VAR-default}, $VAR and $$."""
    variables = variables or {}

    def sub(mo: re.Match[str]) -> str:
        if mo.group(0) == "$$":
            return "$"
        name = mo.group("braced") or mo.group("plain")
        op, default = mo.group("op"), mo.group("default") or ""
        val = variables.get(name)
        if op == ":-" and not val:
            return default
        if op == "-" and val is None:
            return default
        if op is None and val is None:
            raise AssertionError(f"${{{name}}} has no default in {where or COMPOSE.name}")
        return val or ""

    pattern = r"\$\$|\$\{(?P<braced>\w+)(?:(?P<op>:?-)(?P<default>[^}]*))?\}|\$(?P<plain>\w+)"
    return re.sub(pattern, sub, text)


def load_yaml(path: Path, variables: dict[str, str] | None = None) -> dict[str, Any]:
    """A compose file parsed, then its strings interpolated (as Compose does: comments aside)."""
    yaml = pytest.importorskip("yaml", reason="PyYAML is needed to read compose files")

    def walk(node: Any) -> Any:
        if isinstance(node, str):
            return interpolate(node, variables, path.name)
        if isinstance(node, list):
            return [walk(x) for x in node]
        if isinstance(node, dict):
            return {k: walk(v) for k, v in node.items()}
        return node

    return walk(yaml.safe_load(path.read_text()))


def load_compose(variables: dict[str, str] | None = None) -> dict[str, Any]:
    return load_yaml(COMPOSE, variables)


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return load_compose()


def services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return compose["services"]


def module_of(cmd: list[str]) -> tuple[str, list[str]]:
    assert cmd[:2] == ["python", "-m"], f"not a `python -m MODULE` command: {cmd}"
    return cmd[2], cmd[3:]


def flags(argv: list[str]) -> dict[str, str | bool]:
    """``--name value`` and bare ``--switch`` flags of a command line (each at most once),
    after its leading positional arguments (``init DIR``)."""
    out: dict[str, str | bool] = {}
    for i, a in enumerate(argv):
        if a.startswith("--"):
            assert a not in out, f"{a} given twice in {argv}"
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            out[a] = nxt if nxt is not None and not nxt.startswith("--") else True
        elif out:
            assert argv[i - 1].startswith("--"), f"stray argument {a!r} in {argv}"
    return out


def command(svc: dict[str, Any]) -> tuple[str, dict[str, str | bool]]:
    """The module a service runs and its flags."""
    mod, argv = module_of([str(a) for a in svc["command"]])
    return mod, flags(argv)


def seconds(duration: str | int | float) -> float:
    if isinstance(duration, int | float):
        return float(duration)
    units = {"h": 3600, "m": 60, "s": 1, "ms": 1e-3, "us": 1e-6}
    parts = re.findall(r"(\d+(?:\.\d+)?)(ms|us|h|m|s)", duration)
    assert parts and "".join(a + u for a, u in parts) == duration, f"bad duration {duration!r}"
    return sum(float(a) * units[u] for a, u in parts)


def bind_mounts(svc: dict[str, Any]) -> list[tuple[Path, str, str]]:
    """(host path resolved against docker/, container path, mode) of each bind mount."""
    out = []
    for vol in svc.get("volumes", []):
        assert isinstance(vol, str), "use the short volume syntax"
        src, dst, *mode = vol.split(":")
        assert src.startswith((".", "/")), f"{vol}: only bind mounts of files in the repository"
        out.append(((DOCKER / src).resolve(), dst, mode[0] if mode else "rw"))
    return out


def secure_mounts(svc: dict[str, Any]) -> dict[str, str]:
    """The service's bind mounts of the secrets folder: container path -> mode.  Each must be
    the file of the same name in docker/secure/ (or the whole folder, at /secure)."""
    out = {}
    for src, dst, mode in bind_mounts(svc):
        if dst == SECURE or dst.startswith(SECURE + "/"):
            assert src == DOCKER / "secure" / dst[len(SECURE) + 1 :], (src, dst)
            out[dst] = mode
    return out


def run_secrets(svc: dict[str, Any], out: Path) -> subprocess.CompletedProcess[str]:
    """The secrets service's command, here, writing into ``out`` instead of /secure."""
    mod, argv = module_of([str(a) for a in svc["command"]])
    argv = [str(out) if a == SECURE else a for a in argv]
    return subprocess.run(
        [sys.executable, "-m", mod, *argv], capture_output=True, text=True, timeout=60, env=env()
    )


def dockerfile_lines() -> list[str]:
    """Instructions of the Dockerfile, continuation lines joined, comments dropped."""
    out, cur = [], ""
    for line in DOCKERFILE.read_text().splitlines():
        if not cur and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.rstrip().endswith("\\"):
            cur += line.rstrip()[:-1] + " "
            continue
        out.append((cur + line).strip())
        cur = ""
    return out


def dockerfile_args() -> dict[str, str]:
    lines = dockerfile_lines()
    return dict(
        ln.split(None, 1)[1].split("=", 1) for ln in lines if ln.startswith("ARG ") and "=" in ln
    )


def dockerignore_patterns() -> list[str]:
    lines = DOCKERIGNORE.read_text().splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]


def ignored(path: str) -> bool:
    """Whether Docker leaves ``path`` (relative to the context) out, by .dockerignore."""
    out = False
    for pat in dockerignore_patterns():
        neg = pat.startswith("!")
        pat = pat.lstrip("!").strip("/")
        parts = path.split("/")
        # a pattern matches the path itself or any of its parent folders
        prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
        hit = any(
            fnmatch(p, pat) or (pat.startswith("**/") and fnmatch(p.split("/")[-1], pat[3:]))
            for p in prefixes
        )
        if hit:
            out = not neg
    return out


def project_packages() -> list[str]:
    """The packages pyproject.toml installs, as folders (``protocol/security``)."""
    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    return [p.replace(".", "/") for p in setup["packages"]]


# -- compose.yaml -----------------------------------------------------------------------------
def test_compose_has_the_services_and_only_known_keys(compose: dict[str, Any]) -> None:
    svcs = services(compose)
    assert set(svcs) == {"secrets", "router", "world", "recorder", "agent"}
    for name, svc in svcs.items():
        assert set(svc) <= SERVICE_KEYS, f"{name}: unknown keys {set(svc) - SERVICE_KEYS}"
        assert set(svc["healthcheck"]) <= HEALTH_KEYS, name
        for dep in svc.get("depends_on", {}):
            assert dep in svcs, f"{name} depends on unknown {dep}"
    # Debian's docker-compose 1.29 refuses a top-level `name`: the project's name is in
    # docker/.env (COMPOSE_PROJECT_NAME), which both Compose versions read
    assert set(compose) == {"services"} | {k for k in compose if k.startswith("x-")}
    env_file = (DOCKER / ".env").read_text().splitlines()
    assert "COMPOSE_PROJECT_NAME=disagree" in env_file


# every combination of the files a user may run
OVERRIDES = ([COMPOSE], [COMPOSE, PROJECT_ROUTER], [COMPOSE, LIVE], [COMPOSE, PROJECT_ROUTER, LIVE])


def test_docker_compose_config_accepts_the_file() -> None:
    """`docker compose config` validates the files fully and needs no engine, where it exists."""
    if shutil.which("docker") is None:
        pytest.skip("no docker client")
    version = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
    if version.returncode != 0:
        pytest.skip("the docker client has no compose plugin here")
    for files in OVERRIDES:
        args = [a for f in files for a in ("-f", str(f))]
        res = subprocess.run(
            ["docker", "compose", *args, "config", "--quiet"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert res.returncode == 0, res.stderr


def test_docker_compose_v1_validates_the_files() -> None:
    """Debian's docker-compose 1.29 (Python) checks the schema offline too, with the overrides."""
    if shutil.which("docker-compose") is None:
        pytest.skip("no docker-compose (apt-get install docker-compose) here")
    for files in OVERRIDES:
        args = [a for f in files for a in ("-f", str(f))]
        res = subprocess.run(
            ["docker-compose", *args, "config", "-q"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert res.returncode == 0, res.stderr + res.stdout


def test_router_service_uses_the_official_image_and_the_mounted_config(
    compose: dict[str, Any],
) -> None:
    router = services(compose)["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    cmd = [str(a) for a in router["command"]]
    assert cmd[0] == "-c"  # the image's entrypoint runs `zenohd "$@"`
    # its config is the one the secrets service writes: the router's network settings, the
    # users and the run's ACL (see test_secrets_service_writes_the_runs_credentials); it gets
    # that file and the dictionary it names, nothing else of the folder
    assert cmd[1] == f"{SECURE}/router.json5"
    assert secure_mounts(router) == {f"{SECURE}/router.json5": "ro", f"{SECURE}/users.txt": "ro"}
    dep = router["depends_on"]["secrets"]["condition"]
    assert dep == "service_completed_successfully"
    assert "7447" in " ".join(router["healthcheck"]["test"])
    assert any(str(p).endswith(":7447") for p in router["ports"])


def test_override_runs_the_projects_router_on_the_same_config(compose: dict[str, Any]) -> None:
    """docker/compose.project-router.yaml: where eclipse/zenoh cannot be pulled, the router
    service runs `python -m protocol.router` from the project image on the same generated
    file, listening where the secrets step made the file listen, as the project's user."""
    over = load_yaml(PROJECT_ROUTER)["services"]
    assert set(over) == {"router"}
    router = over["router"]
    assert set(router) <= SERVICE_KEYS
    assert router["image"] == services(compose)["world"]["image"]
    assert router["user"] == services(compose)["world"]["user"]  # it reads the 0600 files
    assert router["init"] is True
    mod, got = command(router)
    assert mod == "protocol.router"
    official = [str(a) for a in services(compose)["router"]["command"]]
    assert got["--zenoh-config"] == official[1]
    _, sec = command(services(compose)["secrets"])
    assert got["--listen"] == sec["--listen"] == "tcp/0.0.0.0:7447"
    test = router["healthcheck"]["test"]
    assert test[1:3] == ["python", "-c"] and "7447" in test[3]
    compile(test[3], "router healthcheck", "exec")


def test_live_override_is_the_recorder_command_with_the_stream(compose: dict[str, Any]) -> None:
    """docker/compose.live.yaml: the recorder's command of compose.yaml, unchanged, with the
    live stream on every interface of its container, published on the host's VIEWER_PORT."""
    from recorder.process import parse_args
    from runconfig.stream import GRPC_PORT, LiveStream

    over = load_yaml(LIVE)["services"]
    assert set(over) == {"recorder"} and set(over["recorder"]) == {"command", "ports"}
    base = [str(a) for a in services(compose)["recorder"]["command"]]
    got = [str(a) for a in over["recorder"]["command"]]
    assert got == [*base, "--serve", "--serve-host", "0.0.0.0"]
    args = parse_args(module_of(got)[1])
    live = LiveStream.from_args(args)
    assert live.serve and live.host == "0.0.0.0" and live.port == GRPC_PORT
    assert over["recorder"]["ports"] == [f"9876:{GRPC_PORT}"]
    assert load_yaml(LIVE, {"VIEWER_PORT": "9999"})["services"]["recorder"]["ports"] == [
        f"9999:{GRPC_PORT}"
    ]


def test_secrets_service_writes_the_runs_credentials(
    compose: dict[str, Any], tmp_path: Path
) -> None:
    """The secrets service's command, run here, writes what the router and every process
    mount: a router config with the network settings of ``python -m protocol.router``
    (listening on every interface), users and the ACL of the same run id and agent count as
    the processes; and it runs again on its own output (every `up` runs it)."""
    import zenoh

    from protocol.transport import make_config

    svcs = services(compose)
    sec = svcs["secrets"]
    assert secure_mounts(sec) == {SECURE: "rw"}
    assert sec["restart"] == "no" and sec["healthcheck"] == {"disable": True}
    assert module_of([str(a) for a in sec["command"]])[0] == "protocol.security"
    res = run_secrets(sec, tmp_path)
    assert res.returncode == 0, res.stderr
    conf = zenoh.Config.from_file(str(tmp_path / "router.json5"))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    ours = make_config("router", listen=["tcp/0.0.0.0:7447"])
    for key in (
        "mode",
        "scouting/multicast/enabled",
        "scouting/gossip/enabled",
        "transport/shared_memory/enabled",
        "transport/unicast/max_sessions",
        "transport/link/tx/queue/size/data_low",
    ):
        assert conf.get_json(key) == ours.get_json(key), key
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    _, world = command(svcs["world"])
    keys = {k for r in acl["rules"] for k in r["key_exprs"]}
    assert f"flock/{world['--run-id']}/beacon/*" in keys
    users = [ln.split(":")[0] for ln in (tmp_path / "users.txt").read_text().splitlines()]
    n = int(str(world["--n"]))
    assert {"world", "recorder", "agent"} <= set(users)
    assert f"agent-{n - 1}" in users and f"agent-{n}" not in users
    # the next `up` runs it on this folder again: it replaces the material (--force)
    (tmp_path / "agent-99.json5").write_text("{}")  # an earlier, larger run's
    old = (tmp_path / "users.txt").read_text()
    res = run_secrets(sec, tmp_path)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "users.txt").read_text() != old
    assert not (tmp_path / "agent-99.json5").exists()


def test_each_container_gets_only_the_secure_files_it_reads(
    compose: dict[str, Any], tmp_path: Path
) -> None:
    """Every project container runs as the same FLOCK_UID, so whatever of docker/secure/ is
    mounted in it, it can read: the world, the recorder and the agents get their own Zenoh
    config only, the router its config and the dictionary that config names (every file a
    config names is mounted with it), and no container but the secrets step sees users.txt's
    passwords or another process's credentials."""
    svcs = services(compose)
    assert run_secrets(svcs["secrets"], tmp_path).returncode == 0

    def named_files(config: str) -> set[str]:
        """The files a generated config names, as the container sees them."""
        found: set[str] = set()

        def walk(node: Any) -> None:
            if isinstance(node, dict):
                [walk(v) for v in node.values()]
            elif isinstance(node, list):
                [walk(v) for v in node]
            elif isinstance(node, str) and node.startswith(str(tmp_path) + "/"):
                found.add(SECURE + node[len(str(tmp_path)) :])

        walk(json.loads((tmp_path / Path(config).name).read_text()))
        return found

    want = {
        "world": {f"{SECURE}/world.json5"},
        "recorder": {f"{SECURE}/recorder.json5"},
        "agent": {f"{SECURE}/agent.json5"},
        "router": {f"{SECURE}/router.json5", f"{SECURE}/users.txt"},
    }
    for name, files in want.items():
        svc = svcs[name]
        config = (
            str(svc["command"][1]) if name == "router" else str(command(svc)[1]["--zenoh-config"])
        )
        assert secure_mounts(svc) == dict.fromkeys(files, "ro"), name
        assert {config, *named_files(config)} == files, name
    with_users = [n for n, svc in svcs.items() if f"{SECURE}/users.txt" in secure_mounts(svc)]
    assert with_users == ["router"]
    whole = [n for n, svc in svcs.items() if SECURE in secure_mounts(svc)]
    assert whole == ["secrets"]


def test_router_config_is_a_zenoh_router_config_that_opens(
    compose: dict[str, Any], tmp_path: Path
) -> None:
    """The router.json5 the secrets step writes opens a router (on a free loopback port
    instead of 0.0.0.0:7447), which an agent of the compose file joins with its config."""
    import zenoh

    from protocol.transport import make_config

    assert run_secrets(services(compose)["secrets"], tmp_path).returncode == 0
    conf = zenoh.Config.from_file(str(tmp_path / "router.json5"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router = zenoh.open(conf)
    try:
        agent_conf = str(tmp_path / "agent.json5")
        client = zenoh.open(make_config("client", connect=[endpoint], config_file=agent_conf))
        try:
            routers = wait_for(lambda: list(client.info.routers_zid()), 10, "the router's zid")
            assert str(routers[0]) == str(router.info.zid())
        finally:
            client.close()
    finally:
        router.close()


def test_every_command_is_an_invocation_of_one_run(compose: dict[str, Any]) -> None:
    """Each process runs its own module, logs in with its own credentials, and they all get
    the same run flags (run id, agent count, seed: so they resolve the same scenario; the
    real runs below and on the host show they do)."""
    svcs = services(compose)
    got = {}
    for name in ("world", "recorder", "agent"):
        mod, f = command(svcs[name])
        assert mod == name
        assert f["--connect"] == ROUTER_ENDPOINT, name
        # secure by default: each logs in with its own credentials, mounted from the secrets
        # folder (test_each_container_gets_only_the_secure_files_it_reads)
        user = "agent" if name == "agent" else name
        assert f["--zenoh-config"] == f"{SECURE}/{user}.json5", name
        assert f["--zenoh-config"] in secure_mounts(svcs[name]), name
        got[name] = f
    run = [{k: v for k, v in f.items() if k not in PROCESS_FLAGS} for f in got.values()]
    assert run[0] == run[1] == run[2], run
    assert set(run[0]) == {"--run-id", "--n", "--seed"}  # the default scenario, heterogeneous
    assert got["agent"]["--id"] == "auto"
    # started before the world (depends_on), the agents wait for it as long as it waits for
    # them: with the default 30 s, one gave up once while vfs created the containers
    assert float(str(got["agent"]["--join-timeout"])) >= 120.0
    assert got["world"]["--wait-recorder"] is True
    assert "--realtime" not in got["world"]  # lockstep
    assert int(str(got["world"]["--expect"])) == N == svcs["agent"]["deploy"]["replicas"]
    assert int(str(got["world"]["--n"])) == N
    _, sec = command(svcs["secrets"])
    assert sec["--run-id"] == got["world"]["--run-id"] and sec["--n"] == got["world"]["--n"]
    assert sec["--auto-agents"] is True


def test_variables_reach_every_command() -> None:
    """RUN_ID, SEED and AGENTS change every process alike."""
    compose = load_compose({"RUN_ID": "r2", "SEED": "4", "AGENTS": "9"})
    got = {name: command(services(compose)[name])[1] for name in ("world", "recorder", "agent")}
    assert {f["--run-id"] for f in got.values()} == {"r2"}
    assert {f["--seed"] for f in got.values()} == {"4"}
    assert {f["--n"] for f in got.values()} == {"9"}
    assert got["world"]["--expect"] == "9"
    _, sec = command(services(compose)["secrets"])
    assert sec["--run-id"] == "r2" and sec["--n"] == "9"
    ports = load_compose({"ROUTER_PORT": "17447"})["services"]["router"]["ports"]
    assert ports == ["17447:7447"]


def test_recorder_writes_to_the_mounted_runs_folder(compose: dict[str, Any]) -> None:
    rec = services(compose)["recorder"]
    _, f = command(rec)
    mounts = {dst: src for src, dst, mode in bind_mounts(rec) if mode == "rw"}
    target = f["--record-dir"] if "--out" not in f else str(Path(str(f["--out"])).parent)
    assert target in mounts, f"the recording goes to {target}, which is not a mounted volume"
    assert mounts[target] == ROOT / "runs"
    assert ignored("runs/x.rrd")


def test_stop_and_health(compose: dict[str, Any]) -> None:
    svcs = services(compose)
    for name, svc in svcs.items():
        assert svc["stop_signal"] == "SIGTERM", name
        assert seconds(svc["stop_grace_period"]) >= 5, name
        if name == "secrets":
            continue  # a one-shot step before the router (tested on its own)
        assert svc["healthcheck"]["test"][0] in ("CMD", "CMD-SHELL"), name
        if name != "router":
            assert svc["init"] is True, name  # signals reach the process, zombies are reaped
            assert svc["restart"] == "no", name  # a finished run stays finished
            assert svc["depends_on"]["router"]["condition"] == "service_healthy", name
            test = svc["healthcheck"]["test"]
            assert test[1:3] == ["python", "-c"], name
            compile(test[3], f"{name} healthcheck", "exec")
            assert "'router', 7447" in test[3]
    # `down` stops dependents first: the world (ends the run, tells the agents) before the
    # agents and the recorder, and the recorder gets the longest grace to close its file
    assert {"agent", "recorder"} <= set(svcs["world"]["depends_on"])
    grace = {name: seconds(svc["stop_grace_period"]) for name, svc in svcs.items()}
    assert grace["recorder"] >= 30 and grace["recorder"] == max(grace.values())


def test_the_image_is_built_from_the_repository(compose: dict[str, Any]) -> None:
    for name in ("world", "recorder", "agent"):
        build = services(compose)[name]["build"]
        assert (DOCKER / build["context"]).resolve() == ROOT
        assert (ROOT / build["dockerfile"]).resolve() == DOCKERFILE
        assert services(compose)[name]["image"] == services(compose)["world"]["image"]
    assert services(compose)["world"]["image"] == de.IMAGE


# -- Dockerfile, .dockerignore, build.sh ------------------------------------------------------
def test_dockerfile_is_multi_stage_slim_and_non_root() -> None:
    lines = dockerfile_lines()
    args = dockerfile_args()
    stages = [ln.split() for ln in lines if ln.startswith("FROM ")]
    assert len(stages) >= 2, "build stages and one runtime stage"
    names = [st[3] for st in stages if len(st) == 4 and st[2].upper() == "AS"]
    assert len(names) == len(stages), "every stage is named"
    # every stage on the one base given by the build argument (the offline build's), or on
    # an earlier stage
    for i, st in enumerate(stages):
        assert st[1] == "${PYTHON_IMAGE}" or st[1] in names[:i], st
    assert stages[-1][1] == "${PYTHON_IMAGE}", "the runtime starts clean"
    base = interpolate("${PYTHON_IMAGE}", args)
    assert base == de.DEFAULT_BASE and re.fullmatch(r"python:3\.11-slim(-\w+)?", base)
    final = lines[max(i for i, ln in enumerate(lines) if ln.startswith("FROM ")) :]
    users = [ln.split()[1] for ln in final if ln.startswith("USER ")]
    assert users and users[-1].split(":")[0] not in ("root", "0"), "runs as a non-root user"
    runs = " ".join(ln for ln in final if ln.startswith("RUN "))
    assert not re.search(r"apt-get|apk add|gcc|build-essential|pip install", runs)
    assert any(ln.startswith("COPY --from=") for ln in final)
    assert not any(ln.startswith("ENTRYPOINT") for ln in lines), "the role is the command"
    cmd = [ln for ln in lines if ln.startswith("CMD ")][-1]
    exec_form = json.loads(cmd[4:])
    assert exec_form[:2] == ["python", "-m"]
    assert any(ln.startswith("STOPSIGNAL SIGTERM") for ln in final)
    # the PATH is spelled out: an imported base image (docker import) has no PATH to extend
    for ln in lines:
        if ln.startswith("ENV ") and "PATH=" in ln:
            assert "$PATH" not in ln and "/usr/bin" in ln, ln


def test_dockerfile_offline_installs_only_from_the_wheelhouse() -> None:
    """OFFLINE=1: every pip install gets --no-index --find-links on the copied wheelhouse."""
    lines = dockerfile_lines()
    assert "OFFLINE" in dockerfile_args() and dockerfile_args()["OFFLINE"] == ""
    copies = {ln.split()[-2]: ln.split()[-1] for ln in lines if ln.startswith("COPY docker/")}
    assert copies == {"docker/wheelhouse/": "/wheels/"}
    step = next(ln for ln in lines if "/tmp/pip-from" in ln and ln.startswith("RUN if"))
    assert '[ -n "$OFFLINE" ]' in step and '"--no-index --find-links /wheels"' in step
    installs = [ln for ln in lines if "pip install" in ln]
    assert len(installs) == 2
    for ln in installs:
        assert all(
            "pip install $(cat /tmp/pip-from)" in part
            for part in ln.split("&&")
            if "pip install" in part
        ), ln
    assert (DOCKER / "wheelhouse" / ".gitignore").read_text().splitlines()[1] == "*"


def test_dockerfile_installs_the_whole_context_which_dockerignore_trims() -> None:
    """The project is installed from the whole build context (any package pyproject.toml
    lists, whatever it is called), and .dockerignore keeps what the image does not need out."""
    copies = [ln.split()[1:] for ln in dockerfile_lines() if ln.startswith("COPY ")]
    sources = [s for c in copies if not c[0].startswith("--") for s in c[:-1]]
    assert "." in sources, "the project is installed from the whole context"
    for src in sources:
        assert (ROOT / src).exists(), f"COPY {src}: no such path"
        assert src == "." or not ignored(src.rstrip("/")), f"COPY {src}: excluded by .dockerignore"
    assert {"pyproject.toml", "README.md"} <= set(sources)  # before the code: cached deps
    for pkg in project_packages():
        assert (ROOT / pkg).is_dir(), f"pyproject.toml lists {pkg}, which does not exist"
        for f in (ROOT / pkg).rglob("*"):
            rel = f.relative_to(ROOT).as_posix()
            if f.is_file() and "__pycache__" not in rel:
                assert not ignored(rel), f"{rel} is part of the image but ignored"
    for path in ("tests", "docs", "tools", "runs", "tools/review.py", ".ci/run", ".git"):
        assert ignored(path), f"{path} would be sent to the build"
    for path in ("docker/compose.yaml", "docker/secure/users.txt", "docker/build.sh"):
        assert ignored(path), path
    assert not ignored("docker/wheelhouse/numpy-2-cp311-cp311-manylinux_2_28_x86_64.whl")


def test_dockerfile_requirements_step_lists_the_dependencies(tmp_path: Path) -> None:
    """The build stage's one-liner that turns pyproject.toml into a requirements list."""
    step = next(ln for ln in dockerfile_lines() if "tomllib" in ln)
    code = re.search(r'python -c "(.*?)" >', step).group(1)
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 0, out.stderr
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert out.stdout.split("\n")[: len(deps)] == deps


def test_dockerignore_keeps_outputs_and_history_out() -> None:
    outputs = ["runs", "runs/a.rrd", ".git", ".git/HEAD", "trials/close/results.csv"]
    outputs += ["world/__pycache__/x.pyc", ".pytest_cache", "x.npz", "world/trace.npz"]
    outputs += ["disagree.egg-info/PKG-INFO"]
    for path in outputs:
        assert ignored(path), f"{path} would be sent to the build"
    for path in ("pyproject.toml", "README.md", "runconfig/scenarios/heterogeneous.toml"):
        assert not ignored(path), path


def test_build_script_and_ci_parse() -> None:
    for script in (DOCKER / "build.sh", ROOT / ".ci" / "run"):
        res = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
        assert res.returncode == 0, f"{script}: {res.stderr}"
    res = subprocess.run(
        ["bash", str(DOCKER / "build.sh"), "--help"], capture_output=True, text=True, timeout=30
    )
    assert res.returncode == 0 and "--offline" in res.stdout and "--bootstrap" in res.stdout
    # the mirror is read from the machine at run time, never written in the repository
    text = (DOCKER / "build.sh").read_text()
    assert not re.search(r"https?://(?!docs\.)[\w.-]+\.(org|net|com)", text), "a mirror in it"


# -- the compose file's commands, run as host processes ---------------------------------------
def test_compose_commands_run_a_whole_recorded_run_on_the_host(
    compose: dict[str, Any], procs: Procs, tmp_path: Path
) -> None:
    """Each service's command verbatim (shortened to 300 steps), the router address and the
    runs/ volume swapped for host ones, the agent command started `replicas` times, and a router
    started with the mounted config file (through the project's router, as in the override)."""
    svcs = services(compose)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    secure = tmp_path / "secure"

    def swap(a: str) -> str:
        return str(secure) + a[len(SECURE) :] if a.startswith(SECURE) else a

    init = procs.start("secrets", [swap(str(a)) for a in svcs["secrets"]["command"][1:]])
    assert init.wait(60) == 0, init.text()
    router_conf = swap(str(svcs["router"]["command"][1]))
    router = procs.start(
        "router",
        ["-m", "protocol.router", "--zenoh-config", router_conf, "--listen", endpoint],
    )
    wait_for(lambda: "router ready" in router.text() or not router.running(), 30, "router")
    assert router.running(), router.text()
    runs = tmp_path / "runs"
    runs.mkdir()

    def host_cmd(svc: dict[str, Any]) -> list[str]:
        cmd = [str(a) for a in svc["command"]]
        vols = {dst: src for src, dst, _ in bind_mounts(svc)}
        out = []
        for a in cmd[1:]:  # without "python": Procs runs this interpreter
            a = endpoint if a == ROUTER_ENDPOINT else swap(a)
            out.append(str(runs) if a in vols and vols[a] == ROOT / "runs" else a)
        return [*out, "--steps", "300"]

    rec = procs.start("recorder", host_cmd(svcs["recorder"]))
    agents = [
        procs.start(f"agent {k}", host_cmd(svcs["agent"]))
        for k in range(svcs["agent"]["deploy"]["replicas"])
    ]
    world = procs.start("world", host_cmd(svcs["world"]))
    assert world.wait(180) == 0, world.text()[-3000:]
    assert re.search(r"ended \(done\): 300 steps .*, 0 missed", world.text()), world.text()
    for a in agents:
        assert a.wait(20) == 0, a.text()[-2000:]
    assert rec.wait(60) == 0, rec.text()[-2000:]
    run_id = command(svcs["world"])[1]["--run-id"]
    rrd = runs / f"{run_id}.rrd"
    assert rrd.is_file() and rrd.stat().st_size > 0, rec.text()
    ids = sorted(int(m) for a in agents for m in re.findall(r"as agent (\d+)", a.text()))
    assert ids == list(range(N))  # --id auto gave each replica its own id
    # and the router really is the secure one: a client without credentials gets no session
    import zenoh

    from protocol.transport import make_config

    anon = make_config("client", connect=[endpoint], extra={"connect/timeout_ms": 2000})
    with pytest.raises(Exception):  # noqa: B017 (zenoh raises its own ZError)
        zenoh.open(anon).close()
    router.popen.terminate()
    assert router.wait(10) == 0


# -- for real: the image and the compose file in a Docker engine ------------------------------
@pytest.fixture(scope="module")
def engine() -> de.Engine:
    eng = de.engine()
    if isinstance(eng, str):
        pytest.skip(f"no usable Docker engine: {eng}")
    return eng


@pytest.fixture(scope="module")
def image(engine: de.Engine) -> de.Built:
    """docker/build.sh, once per module: online if the default base can be had, else offline."""
    online = os.environ.get("DISAGREE_DOCKER_BUILD") == "online" or engine.can_pull(de.DEFAULT_BASE)
    if not online and (why := de.offline_problem(engine)):
        pytest.skip(why)
    return de.build_image(engine)


@pytest.fixture(scope="module")
def compose_files(engine: de.Engine, image: de.Built) -> list[Path]:
    """compose.yaml, with the project-router override where eclipse/zenoh cannot be pulled."""
    router_image = load_compose()["services"]["router"]["image"]
    if engine.can_pull(router_image):
        return [COMPOSE]
    return [COMPOSE, PROJECT_ROUTER]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, np.ndarray]:
    """The in-process run of the compose file's scenario and seed (its world's run flags)."""
    _, world = command(load_compose()["services"]["world"])
    run = [a for k, v in world.items() if k not in PROCESS_FLAGS | {"--run-id"} for a in (k, v)]
    out = tmp_path_factory.mktemp("reference") / "ref.npz"
    cmd = [sys.executable, str(ROOT / "tools" / "spawn.py"), "--in-process", "--no-record"]
    cmd += [*map(str, run), "--export", str(out), "--quiet"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env())
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return dict(np.load(out))


@pytest.fixture(scope="module")
def flock(
    engine: de.Engine, compose_files: list[Path], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[de.Project]:
    """One compose project for the runs below (with the live stream's override), its secrets
    step done and its router up; taken down at the end, whatever happened (with the vfs
    storage driver, creating and removing a container copies or deletes the whole image: the
    two runs share their containers)."""
    files = [*compose_files, LIVE]  # the live stream too: the first run's viewer reads it
    variables = {"RUN_ID": RUN_ID, "VIEWER_PORT": str(free_port())}
    proj = de.Project(engine, tmp_path_factory.mktemp("compose"), files, variables)
    try:
        proj.compose("up", "-d", "--no-build", "secrets", "router")
        yield proj
    finally:
        proj.down()
    assert proj.containers() == [], f"{proj.name}: containers left"
    assert proj.networks() == [], f"{proj.name}: networks left"


def up_the_run(proj: de.Project) -> None:
    """Recorder, agents and world (created, or started again): --no-deps, since running the
    secrets step again would give every process credentials the running router does not
    know.  Compose starts them in order, the world last."""
    proj.compose("up", "-d", "--no-deps", "--no-build", "--scale", f"agent={N}", *RUN_SERVICES)


def recording_of(proj: de.Project, rec: str) -> Path:
    """The host path of the file the recorder container writes now (the last it named)."""
    names = re.findall(rf"recording run {RUN_ID} to /runs/(\S+\.rrd)", proj.logs(rec))
    assert names, proj.logs(rec)[-2000:]
    return proj.runs / names[-1]


def review(rrd: Path, out: Path) -> tuple[str, dict[str, np.ndarray]]:
    """tools/review.py on the host: its table and its export."""
    cmd = [sys.executable, str(ROOT / "tools" / "review.py"), str(rrd), "--no-figures"]
    res = subprocess.run(
        [*cmd, "--export", str(out)], capture_output=True, text=True, timeout=300, env=env()
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return res.stdout, dict(np.load(out))


def assert_same_run(got: dict[str, np.ndarray], ref: dict[str, np.ndarray], k: int) -> None:
    """Steps 0..k-1 of ``got`` are those of the in-process run, bit for bit: time,
    positions, velocities, pins and both separations; per-agent parameters, roles and the
    resolved configuration too."""
    for name in ("x", "v", "pins", "d", "dhat"):
        assert got[name].shape == ref[name][:k].shape, name
        nan = got[name].dtype.kind == "f"  # NaN where a pair is not neighbours
        same = np.array_equal(got[name], ref[name][:k], equal_nan=nan)
        assert same, f"{name} differs from the in-process run"
    for name in ("r", "d0", "d_min", "d_max", "k_d", "role"):
        assert np.array_equal(got[name], ref[name]), name
    assert np.array_equal(got["t"], ref["t"][:k]), "t differs from the in-process run"
    assert json.loads(str(got["config"])) == json.loads(str(ref["config"]))


def test_the_image_builds_and_is_laid_out(engine: de.Engine, image: de.Built) -> None:
    """One image for every role, built by docker/build.sh: non-root, no ENTRYPOINT, every
    role starts, the project's packages are installed and no installer is left."""
    res = engine("image", "inspect", de.IMAGE, check=True)
    cfg = json.loads(res.stdout)[0]["Config"]
    assert cfg["User"] == "10001:10001"
    assert not cfg.get("Entrypoint")
    assert cfg["Cmd"] == ["python", "-m", "agent", "--help"]
    assert "/opt/venv/bin" in next(e for e in cfg["Env"] if e.startswith("PATH="))
    check = (
        "import importlib.metadata as md, importlib.util as u, json, os, sys; "
        "print(json.dumps(dict(uid=os.getuid(), python=sys.version_info[:2], "
        "packages=sorted({f.parts[0] for f in md.files('disagree') if f.suffix == '.py'}), "
        "pip=u.find_spec('pip') is not None, viewer=u.find_spec('rerun_cli') is not None)))"
    )
    roles = "agent world recorder protocol.router protocol.security"
    script = f"for m in {roles}; do python -m $m --help > /dev/null || exit 1; done; "
    res = engine(
        "run", "--rm", "--network", "none", de.IMAGE, "sh", "-c", script + f'python -c "{check}"'
    )
    assert res.returncode == 0, res.stdout + res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got == {
        "uid": 10001,
        "python": [3, 11],
        "packages": sorted({p.split("/")[0] for p in project_packages()}),
        "pip": False,
        "viewer": False,
    }, got
    size = int(engine("image", "inspect", "--format", "{{.Size}}", de.IMAGE).stdout)
    print(f"\nimage {de.IMAGE}: {image.mode} build, {size / 1e6:.0f} MB, {image.seconds:.0f} s")


def test_compose_runs_the_in_process_run_and_keeps_intruders_out(
    engine: de.Engine,
    compose_files: list[Path],
    flock: de.Project,
    reference: dict[str, np.ndarray],
) -> None:
    """`compose up --scale agent=7`: the recording lands on the host and, read back with
    tools/review.py, is the in-process run bit for bit (lockstep).  During the run a container
    on the compose network without credentials gets no session, and one with agent 3's
    credentials (tests/hostile.py) forges commands for agent 5 for every step, and beacons,
    eavesdrops and claims id 5: the router refuses it all, so the run is unchanged.  A viewer
    on the host (Rerun's CLI, saving what it gets) that connects to the recorder's live stream
    once the run has started, through the port compose.live.yaml publishes, gets the whole
    recording, as the file has it."""
    proj = flock
    # the intruders are created first (with vfs that takes seconds), so they can start within
    # a second once the run is going
    hostile = ["-v", f"{ROOT / 'tests' / 'hostile.py'}:/opt/hostile.py:ro"]
    hostile += ["-v", f"{proj.secure}:/secure:ro", "-v", f"{proj.tmp / 'out'}:/out"]
    base = ["python", "/opt/hostile.py", "--connect", ROUTER_ENDPOINT, "--run-id", RUN_ID]
    anon = proj.create("anonymous", de.IMAGE, [*base, "--out", "/out/anon.json"], *hostile)
    agent3 = proj.create(
        "agent3",
        de.IMAGE,
        [*base, "--zenoh-config", f"{SECURE}/agent-3.json5", "--out", "/out/agent3.json"]
        + ["--victim", "5", "--claim", "5", "--steps", str(STEPS), "--rounds", str(ROUNDS)]
        + ["--duration", "300"],
        *hostile,
    )
    up_the_run(proj)
    rec, world = proj.container("recorder"), proj.container("world")
    router = proj.container("router")
    agents = proj.containers("agent")
    assert len(agents) == N
    de.wait_for(lambda: f"run {RUN_ID} started" in proj.logs(rec), 180, "the run's start")
    engine("start", anon, check=True)
    engine("start", agent3, check=True)
    live = proj.tmp / "viewer.rrd"
    viewer = save_stream(f"rerun+http://127.0.0.1:{proj.env['VIEWER_PORT']}/proxy", live)
    try:
        assert proj.exit_code(anon, 120) == 3, proj.logs(anon)  # no session at all
        assert proj.exit_code(world, 600) == 0, proj.logs(world)[-3000:]
        for a in agents:
            assert proj.exit_code(a, 60) == 0, proj.logs(a)[-2000:]
        assert proj.exit_code(rec, 120) == 0, proj.logs(rec)[-2000:]
        said, _ = viewer.communicate(timeout=60)  # the stream closed: it saved and exited
    finally:
        if viewer.poll() is None:
            viewer.kill()
            viewer.wait()
    assert viewer.returncode == 0, said.decode(errors="replace")[-2000:]
    assert proj.exit_code(agent3, 120) == 0, proj.logs(agent3)[-3000:]
    assert proj.state(router)["Running"], "the router keeps running after the run"
    wlog, rlog = proj.logs(world, timestamps=True), proj.logs(rec)
    assert re.search(rf"run {RUN_ID} ended \(done\): {STEPS} steps .*, 0 missed", wlog), wlog
    assert "rejected" not in wlog
    rrd = recording_of(proj, rec)
    assert rrd.name == f"{RUN_ID}.rrd" and rrd.is_file()
    assert re.search(rf"wrote {STEPS + 1} steps to /runs/{rrd.name} \(done\); 0 refused", rlog)
    ids = sorted(int(m) for a in agents for m in re.findall(r"as agent (\d+)", proj.logs(a)))
    assert ids == list(range(N)), ids  # --id auto gave each replica its own id
    # the recording, on the host, read back there: the in-process run bit for bit
    table, got = review(rrd, proj.tmp / "compose.npz")
    assert "truncated" not in table
    assert_same_run(got, reference, STEPS + 1)
    streamed = load(live)  # what the viewer got live: the whole run, as the file has it
    assert np.array_equal(streamed.k, np.arange(STEPS + 1))
    assert np.array_equal(streamed.x, got["x"]) and np.array_equal(streamed.v, got["v"])
    # the intruders: no credentials, no session; agent 3's got one and nothing it sent to
    # agent 5 mattered (the run above); its claim of id 5 (a query on join/5) was refused by
    # the router's ACL, so no reply ever came (docs/protocol.md: per-id join keys)
    out = json.loads((proj.tmp / "out" / "anon.json").read_text())
    assert out["opened"] is False, out
    out = json.loads((proj.tmp / "out" / "agent3.json").read_text())
    assert out["opened"] and out["world_seen"] and out["rounds"] == ROUNDS, out
    assert out["join_replies"] == [], out
    assert set(out["received"]) <= {"beacons"}, out["received"]  # at most agent 3's own
    assert "refused a join" not in wlog  # the claim never reached the world
    if PROJECT_ROUTER in compose_files:
        # the project's router logs each refusal (zenohd only traces them): forged commands
        # for agent 5 reached it while the world ran, and were dropped there
        rtlog = proj.logs(router, timestamps=True)
        denied = de.log_times(rtlog, rf"denied: agent-3 may not put on flock/{RUN_ID}/command/5")
        start = de.log_times(proj.logs(rec, timestamps=True), rf"run {RUN_ID} started")
        end = de.log_times(wlog, rf"run {RUN_ID} ended")
        assert denied and start and end, rtlog[-3000:]
        assert start[-1] < denied[0] < end[-1], (start, denied, end)
        assert f"denied: agent-3 may not query on flock/{RUN_ID}/join/5" in rtlog
        assert "refused a connection" in rtlog


def test_compose_down_mid_run_leaves_a_complete_recording(
    flock: de.Project, reference: dict[str, np.ndarray]
) -> None:
    """`compose down` while the world runs (the same project, the run started again): it
    stops the world first, which ends the run and tells the agents, then the rest; the
    recorder closes a complete file (Rerun's footer included) of the steps run so far, which
    are those of the in-process run."""
    proj = flock
    started, recording = f"run {RUN_ID} started", f"recording run {RUN_ID} to"
    before = proj.containers("recorder")  # the first run's recorder, if that test ran
    seen = proj.logs(before[0]) if before else ""
    up_the_run(proj)
    rec, world = proj.container("recorder"), proj.container("world")
    logs = {"world": proj.tmp / "world.log", "recorder": proj.tmp / "recorder.log"}
    proj.follow_logs(world, logs["world"])  # the logs outlive the containers
    proj.follow_logs(rec, logs["recorder"])
    for what in (recording, started):
        n = seen.count(what)
        de.wait_for(lambda w=what, n=n: proj.logs(rec).count(w) > n, 180, what)
    rrd = recording_of(proj, rec)  # the second run's file: ctest-2.rrd
    # some hundreds of steps in (the recorder flushes every second): about a quarter
    de.wait_for(lambda: rrd.is_file() and rrd.stat().st_size > 1_000_000, 120, "some flushes")
    proj.compose("down", timeout=600)
    assert proj.containers() == []
    proj.wait_followers()
    table, got = review(rrd, proj.tmp / "down.npz")
    assert "truncated" not in table, table  # the file ends as Rerun ends a clean recording
    k = len(got["x"])
    assert 10 < k < STEPS + 1, f"down did not stop the run midway ({k} steps)"
    assert_same_run(got, reference, k)
    wlog, rlog = logs["world"].read_text(), logs["recorder"].read_text()
    world_end = re.findall(rf"run {RUN_ID} ended \((\w+)\): (\d+) steps", wlog)
    assert world_end and world_end[-1][0] != "done", wlog[-3000:]
    wrote = re.findall(rf"wrote (\d+) steps to /runs/{rrd.name} \((\w+)\)", rlog)
    assert wrote and int(wrote[-1][0]) == k, rlog[-3000:]
