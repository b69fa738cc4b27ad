"""Issue 6: the Docker files, checked without a Docker engine (none runs on these machines).

What can be checked here: docker/compose.yaml parses and uses only keys we know Compose has;
every command in it is a valid invocation of the project's CLIs, all for one and the same run;
the files it mounts exist and the router's is a Zenoh config a router really opens with; the
Dockerfile copies paths that exist and that .dockerignore keeps, and runs as a non-root user;
and the compose file's own commands, run as host processes against a router using its config,
complete a run of the heterogeneous scenario with 7 agents and a recording.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import tomllib
from fnmatch import fnmatch
from pathlib import Path
from typing import Any

import pytest
from procs import ROOT, Procs, free_port, wait_for

from runconfig import cli, scenario

DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
DOCKERFILE = DOCKER / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
ROUTER_ENDPOINT = "tcp/router:7447"
N = 7

# Service keys of the Compose specification this file may use (a typo fails the test).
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
def interpolate(text: str, variables: dict[str, str] | None = None) -> str:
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
            raise AssertionError(f"${{{name}}} has no default in {COMPOSE.name}")
        return val or ""

    pattern = r"\$\$|\$\{(?P<braced>\w+)(?:(?P<op>:?-)(?P<default>[^}]*))?\}|\$(?P<plain>\w+)"
    return re.sub(pattern, sub, text)


def load_compose(variables: dict[str, str] | None = None) -> dict[str, Any]:
    """compose.yaml parsed, then its strings interpolated (as Compose does: comments aside)."""
    yaml = pytest.importorskip("yaml", reason="PyYAML is needed to read compose.yaml")

    def walk(node: Any) -> Any:
        if isinstance(node, str):
            return interpolate(node, variables)
        if isinstance(node, list):
            return [walk(x) for x in node]
        if isinstance(node, dict):
            return {k: walk(v) for k, v in node.items()}
        return node

    return walk(yaml.safe_load(COMPOSE.read_text()))


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return load_compose()


def services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return compose["services"]


PARSERS = {
    "world": lambda argv: __import__("world.process", fromlist=["x"]).parse_args(argv),
    "agent": lambda argv: __import__("agent.process", fromlist=["x"]).parse_args(argv),
    "recorder": lambda argv: __import__("recorder.process", fromlist=["x"]).parse_args(argv),
}
SECURE = "/secure"  # where every project service finds the run's credentials


def module_of(cmd: list[str]) -> tuple[str, list[str]]:
    assert cmd[:2] == ["python", "-m"], f"not a `python -m MODULE` command: {cmd}"
    return cmd[2], cmd[3:]


def parsed(svc: dict[str, Any]) -> tuple[str, Any]:
    mod, argv = module_of([str(a) for a in svc["command"]])
    assert mod in PARSERS, f"unknown module {mod}"
    try:
        return mod, PARSERS[mod](argv)
    except SystemExit as e:  # argparse refused it
        raise AssertionError(f"`python -m {mod} {' '.join(argv)}` is refused ({e})") from None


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


# -- compose.yaml -----------------------------------------------------------------------------
def test_compose_has_the_services_and_only_known_keys(compose: dict[str, Any]) -> None:
    svcs = services(compose)
    assert set(svcs) == {"secrets", "router", "world", "recorder", "agent"}
    for name, svc in svcs.items():
        assert set(svc) <= SERVICE_KEYS, f"{name}: unknown keys {set(svc) - SERVICE_KEYS}"
        assert set(svc["healthcheck"]) <= HEALTH_KEYS, name
        for dep in svc.get("depends_on", {}):
            assert dep in svcs, f"{name} depends on unknown {dep}"


def test_docker_compose_config_accepts_the_file() -> None:
    """`docker compose config` validates the file fully and needs no engine, where it exists."""
    if shutil.which("docker") is None:
        pytest.skip("no docker client")
    version = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
    if version.returncode != 0:
        pytest.skip("the docker client has no compose plugin here")
    res = subprocess.run(
        ["docker", "compose", "-f", str(COMPOSE), "config", "--quiet"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr


def test_docker_compose_v1_validates_the_file(tmp_path: Path) -> None:
    """Debian's docker-compose 1.29 (Python) checks the schema offline too; it predates the
    top-level `name`, so it reads a copy without that line."""
    if shutil.which("docker-compose") is None:
        pytest.skip("no docker-compose (apt-get install docker-compose) here")
    copy = tmp_path / "compose.yaml"
    lines = COMPOSE.read_text().splitlines(keepends=True)
    copy.write_text("".join(ln for ln in lines if not ln.startswith("name:")))
    res = subprocess.run(
        ["docker-compose", "--project-directory", str(DOCKER), "-f", str(copy), "config", "-q"],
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
    # its config is the one the secrets service writes: the settings of zenoh-router.json5,
    # the users and the run's ACL (see test_secrets_service_writes_the_runs_credentials)
    assert cmd[1] == f"{SECURE}/router.json5"
    assert (DOCKER / "secure", SECURE, "ro") in bind_mounts(router)
    dep = router["depends_on"]["secrets"]["condition"]
    assert dep == "service_completed_successfully"
    assert "7447" in " ".join(router["healthcheck"]["test"])


def test_secrets_service_writes_the_runs_credentials(
    compose: dict[str, Any], tmp_path: Path
) -> None:
    """The secrets service's command, run here, writes what the router and every process
    mount: a router config with the settings of docker/zenoh-router.json5, users and the ACL
    of the same run id and agent count as the processes."""
    import zenoh

    from protocol import security

    svcs = services(compose)
    sec = svcs["secrets"]
    assert (DOCKER / "secure", SECURE, "rw") in bind_mounts(sec)
    assert sec["restart"] == "no" and sec["healthcheck"] == {"disable": True}
    mod, argv = module_of([str(a) for a in sec["command"]])
    assert mod == "protocol.security"
    argv = [str(tmp_path) if a == SECURE else a for a in argv]
    assert security.main(argv) == 0
    conf = zenoh.Config.from_file(str(tmp_path / "router.json5"))
    base = zenoh.Config.from_file(str(DOCKER / "zenoh-router.json5"))
    for key in (
        "mode",
        "listen/endpoints",
        "scouting/multicast/enabled",
        "scouting/gossip/enabled",
        "transport/shared_memory/enabled",
    ):
        assert conf.get_json(key) == base.get_json(key), key
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    world = parsed(svcs["world"])[1]
    keys = {k for r in acl["rules"] for k in r["key_exprs"]}
    assert f"flock/{world.run_id}/beacon/*" in keys
    users = [ln.split(":")[0] for ln in (tmp_path / "users.txt").read_text().splitlines()]
    assert {"world", "recorder", "agent"} <= set(users)
    assert f"agent-{world.n - 1}" in users and f"agent-{world.n}" not in users


def test_router_config_is_a_zenoh_router_config_that_opens() -> None:
    import zenoh

    from protocol.transport import make_config

    conf = zenoh.Config.from_file(str(DOCKER / "zenoh-router.json5"))
    get = lambda key: json.loads(conf.get_json(key))  # noqa: E731
    assert get("mode") == "router"
    assert get("listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert get("scouting/multicast/enabled") is False
    assert get("scouting/gossip/enabled") is False
    assert get("transport/shared_memory/enabled") is False
    assert get("transport/unicast/max_sessions") >= 1000
    # a router really opens with it (on a free loopback port instead of 0.0.0.0:7447) and a
    # client of the project's own config joins it
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router = zenoh.open(conf)
    try:
        client = zenoh.open(make_config("client", connect=[endpoint]))
        try:
            routers = wait_for(lambda: list(client.info.routers_zid()), 10, "the router's zid")
            assert str(routers[0]) == str(router.info.zid())
        finally:
            client.close()
    finally:
        router.close()


def test_every_command_is_a_valid_invocation_of_one_run(compose: dict[str, Any]) -> None:
    svcs = services(compose)
    args = {}
    for name in ("world", "recorder", "agent"):
        mod, a = parsed(svcs[name])
        assert mod == name
        assert a.connect == [ROUTER_ENDPOINT], name
        # secure by default: each logs in with its own credentials from the secrets volume
        user = "agent" if name == "agent" else name
        assert a.zenoh_config == f"{SECURE}/{user}.json5", name
        assert (DOCKER / "secure", SECURE, "ro") in bind_mounts(svcs[name]), name
        args[name] = a
    assert len({a.run_id for a in args.values()}) == 1
    assert args["agent"].id == "auto"
    assert args["world"].wait_recorder
    assert not args["world"].realtime  # lockstep
    # the three resolve one and the same run: the heterogeneous scenario with 7 agents
    runs = [scenario.resolve(cli.scenario_from_args(a)) for a in args.values()]
    assert runs[0].to_dict() == runs[1].to_dict() == runs[2].to_dict()
    assert runs[0].name == "heterogeneous" and runs[0].n == N
    assert args["world"].expect == N == svcs["agent"]["deploy"]["replicas"]


def test_variables_reach_every_command() -> None:
    """RUN_ID, SEED and AGENTS change every process alike."""
    compose = load_compose({"RUN_ID": "r2", "SEED": "4", "AGENTS": "9"})
    got = {name: parsed(services(compose)[name])[1] for name in ("world", "recorder", "agent")}
    assert {a.run_id for a in got.values()} == {"r2"}
    assert {a.seed for a in got.values()} == {4}
    assert {a.n for a in got.values()} == {9}
    assert got["world"].expect == 9


def test_recorder_writes_to_the_mounted_runs_folder(compose: dict[str, Any]) -> None:
    rec = services(compose)["recorder"]
    _, a = parsed(rec)
    mounts = {dst: src for src, dst, mode in bind_mounts(rec) if mode == "rw"}
    target = a.record_dir if a.out is None else str(Path(a.out).parent)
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


# -- Dockerfile and .dockerignore -------------------------------------------------------------
def test_dockerfile_is_multi_stage_slim_and_non_root() -> None:
    lines = dockerfile_lines()
    args = dict(
        ln.split(None, 1)[1].split("=", 1) for ln in lines if ln.startswith("ARG ") and "=" in ln
    )
    froms = [interpolate(ln.split()[1], args) for ln in lines if ln.startswith("FROM ")]
    assert len(froms) >= 2, "one build stage and one runtime stage"
    assert all(re.fullmatch(r"python:3\.11-slim(-\w+)?", f) for f in froms), froms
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


def test_dockerfile_copies_what_exists_and_what_is_not_ignored() -> None:
    copies = [ln.split()[1:] for ln in dockerfile_lines() if ln.startswith("COPY ")]
    sources = [s for c in copies if not c[0].startswith("--") for s in c[:-1]]
    assert sources
    for src in sources:
        assert (ROOT / src).exists(), f"COPY {src}: no such path"
        assert not ignored(src), f"COPY {src}: excluded by .dockerignore"
    # every package the project installs is copied, and what pip needs to build it
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert set(packages["packages"]) <= set(sources)
    assert {"pyproject.toml", "README.md"} <= set(sources)
    for pkg in packages["packages"]:
        for f in (ROOT / pkg).rglob("*"):
            rel = f.relative_to(ROOT).as_posix()
            if f.is_file() and "__pycache__" not in rel:
                assert not ignored(rel), f"{rel} is part of the image but ignored"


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
    for path in outputs:
        assert ignored(path), f"{path} would be sent to the build"
    for path in ("pyproject.toml", "README.md", "runconfig/scenarios/heterogeneous.toml"):
        assert not ignored(path), path


# -- the compose file's commands, run as host processes ---------------------------------------
def test_compose_commands_run_a_whole_recorded_run_on_the_host(
    compose: dict[str, Any], procs: Procs, tmp_path: Path
) -> None:
    """Each service's command verbatim (shortened to 300 steps), the router address and the
    runs/ volume swapped for host ones, the agent command started `replicas` times, and a router
    started with the mounted config file (through the project's router: no zenohd here)."""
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
    run_id = parsed(svcs["world"])[1].run_id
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
    router.popen.send_signal(signal.SIGTERM)
    assert router.wait(10) == 0
