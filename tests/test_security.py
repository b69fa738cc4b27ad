"""Issue 7, first part: secure mode, enforced by Zenoh (authentication and access control).

A hostile process (tests/hostile.py: only zenoh and msgpack) with its own valid credentials
tries to forge beacons and commands for agent 3, to eavesdrop on beacons, telemetry and the
world's state, to claim agent 3's id and to squat id 8 (free, with its own user), while a
7-agent run goes on; others try to connect
without credentials or with a wrong password.  Everything is refused by the router: the run
is the in-process run bit for bit, the world rejects nothing (nothing forged reaches it), the
hostile receives nothing, and the router logs every refusal.  A control run shows the same
attack does change a run without --secure.
"""

from __future__ import annotations

import io
import json
import os
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from procs import ROOT, Procs, env, free_port, wait_for

from engine.runner import run
from protocol import security
from protocol.keys import Keys
from runconfig import scenario

N = 7
STEPS = 2000
HOSTILE = "agent-7"  # a valid user of the run (id 7 would be a late joiner), not agent 3


class SecureWatch:
    """A Zenoh client in the test process, authenticated as ``spawn``: progress and end."""

    def __init__(self, endpoint: str, run_id: str, config_file: Path | None) -> None:
        import zenoh

        from protocol import messages as m
        from protocol.transport import make_config

        self.m = m
        self.step = -1
        self.end: dict[str, Any] | None = None
        keys = Keys(run_id)
        conf = make_config(
            "client", connect=[endpoint], config_file=config_file and str(config_file)
        )
        self.session = zenoh.open(conf)
        self._subs = [
            self.session.declare_subscriber(keys.progress, self._progress),
            self.session.declare_subscriber(keys.end, self._end),
        ]

    def _progress(self, sample: Any) -> None:
        self.step = max(self.step, self.m.decode_progress(sample.payload.to_bytes())["step"])

    def _end(self, sample: Any) -> None:
        self.end = self.m.decode_lifecycle(sample.payload.to_bytes())

    def close(self) -> None:
        self.session.close()


def start_router(procs: Procs, *flags: str, scheme: str = "tcp") -> tuple[str, Any]:
    endpoint = f"{scheme}/127.0.0.1:{free_port()}"
    p = procs.start("router", ["-m", "protocol.router", "--listen", endpoint, *flags])
    wait_for(lambda: "router ready" in p.text() or not p.running(), 15, "the router")
    assert p.running(), p.text()
    return endpoint, p


def flock(procs: Procs, endpoint: str, run_id: str, sec: security.Secure | None):
    """World (with --trace) and N agents, each with its own credentials when ``sec``."""

    def creds(user: str) -> list[str]:
        if sec is None:
            return []
        if user == "agent-0":  # the same, with flags instead of a config file
            pw = procs.tmp / "agent-0.password"
            pw.write_text(sec.password(user) + "\n")
            return ["--user", user, "--password-file", str(pw)]
        return ["--zenoh-config", str(sec.config(user))]

    common = ["--run-id", run_id, "--connect", endpoint, "--steps", str(STEPS)]
    trace = procs.tmp / f"{run_id}.npz"
    w = procs.start("world", ["-m", "world", *common, "--trace", str(trace), *creds("world")])
    agents = {
        i: procs.start(f"agent {i}", ["-m", "agent", *common, "--id", str(i), *creds(f"agent-{i}")])
        for i in range(N)
    }
    return w, agents, trace


def hostile(procs: Procs, name: str, endpoint: str, run_id: str, config: Path | None, *extra: str):
    out = procs.tmp / f"{name}.json"
    args = [str(ROOT / "tests" / "hostile.py"), "--connect", endpoint, "--run-id", run_id, *extra]
    args += ["--steps", str(STEPS), "--victim", "3", "--claim", "3", "--squat", "8"]
    args += ["--out", str(out)]
    if config is not None:
        args += ["--zenoh-config", str(config)]
    return procs.start(name, args), out


def reference() -> np.ndarray:
    cfg = scenario.resolve(scenario.override(scenario.load("heterogeneous"), {"steps": STEPS}))
    return run(cfg).x


def wrong_password(sec: security.Secure, path: Path) -> Path:
    conf = json.loads(sec.config("agent-3").read_text())
    conf["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    path.write_text(json.dumps(conf))
    return path


def other_session(sec: security.Secure, user: str, path: Path) -> Path:
    """``user``'s credentials in a config of another Zenoh id (a second session of it)."""
    conf = json.loads(sec.config(user).read_text())
    del conf["id"]
    path.write_text(json.dumps(conf))
    return path


def test_hostile_process_is_blocked_and_the_run_goes_on(procs: Procs) -> None:
    run_id = "sec"
    # credentials for ids 0..8: the run has agents 0..6, the hostile holds agent-7's, and
    # agent-8's owner has not joined yet (the hostile tries to squat id 8)
    sec = security.init(procs.tmp / "secure", run_id, N + 2)
    endpoint, router = start_router(procs, "--secure", str(sec.dir))
    watch = SecureWatch(endpoint, run_id, sec.config(security.SPAWN))
    try:
        w, agents, trace = flock(procs, endpoint, run_id, sec)
        wait_for(lambda: watch.step >= 50, 60, "step 50")
        bad, bad_out = hostile(procs, "hostile", endpoint, run_id, sec.config(HOSTILE))
        anon, anon_out = hostile(procs, "anonymous", endpoint, run_id, None)
        wrong, wrong_out = hostile(
            procs, "wrong-password", endpoint, run_id, wrong_password(sec, procs.tmp / "w.json5")
        )
        # agent 3's own credentials, twice more while agent 3 is connected: with its
        # session's id (the router refuses a second session of a live id), and with another
        # id (the session opens, but the ACL's subject is username *and* id: no policy)
        twin, twin_out = hostile(procs, "twin", endpoint, run_id, sec.config("agent-3"))
        clone_conf = other_session(sec, "agent-3", procs.tmp / "clone.json5")
        # (it may not see the world's token either: it attacks after 2 s, listens for 8)
        clone_flags = ("--world-wait", "2", "--duration", "8", "--rounds", "1")
        clone, clone_out = hostile(procs, "clone", endpoint, run_id, clone_conf, *clone_flags)
        assert anon.wait(30) == 3, anon.text()
        assert wrong.wait(30) == 3, wrong.text()
        assert twin.wait(30) == 3, twin.text()
        assert w.wait(180) == 0, w.text()[-3000:]
        assert bad.wait(30) == 0, bad.text()[-3000:]
        assert clone.wait(30) == 0, clone.text()[-3000:]
        for a in agents.values():
            assert a.wait(10) == 0, a.text()[-2000:]
        end = watch.end
    finally:
        watch.close()
    got = json.loads(bad_out.read_text())
    assert got["opened"] and got["world_seen"] and got["rounds"] >= 2, got
    # the run went on as if nobody had tried anything: nothing forged reached the world or
    # agent 3 (a forged beacon answered or a forged command taken would change the run)
    assert end is not None and end["reason"] == "done"
    assert end["stats"]["rejected"] == 0 and end["stats"]["missed"] == 0
    assert np.array_equal(np.load(trace)["x"], reference())
    assert "rejected" not in agents[3].text()
    # nothing it asked for arrived: no beacon, telemetry, state or command of anyone
    assert got["received"] == {}, got["received"]
    # its queries for id 3 (live) and id 8 (free) never reached the world: the router
    # refused them (join/<id> is agent <id>'s key only, log below), so nothing was squatted
    assert got["join_replies"] == [] and got["squat_replies"] == [], got
    assert "refused a join" not in w.text()
    # ... as was its presence token for id 3 (log below): the world
    # saw each agent join once, at step 0, and nobody leave before the end
    assert end["stats"]["joined"] == [[i, 0] for i in range(N)]
    assert end["stats"]["left"] == [] and end["stats"]["dropped"] == []
    # no credentials, or a wrong password, or agent 3's session again: no session at all
    for out in (anon_out, wrong_out, twin_out):
        assert json.loads(out.read_text())["opened"] is False
    # agent 3's credentials with another id: nothing of agent 3's (its beacons) arrives,
    # and nothing it put as agent 3 (commands on command/3) changed the run (checked above)
    cloned = json.loads(clone_out.read_text())
    assert cloned["opened"] and cloned["rounds"] >= 1, cloned
    assert cloned["received"] == {} and cloned["join_replies"] == [], cloned
    # every attempt is in the router's log, by user, message and key
    log = router.text()
    root = f"flock/{run_id}"
    for line in (
        f"denied: {HOSTILE} may not put on {root}/beacon/3",
        f"denied: {HOSTILE} may not put on {root}/command/3",
        f"denied: {HOSTILE} may not declare subscriber on {root}/beacon/*",
        f"denied: {HOSTILE} may not declare subscriber on {root}/telemetry/*",
        f"denied: {HOSTILE} may not declare subscriber on {root}/state",
        f"denied: {HOSTILE} may not declare liveliness token on {root}/presence/agent/3",
        f"denied: {HOSTILE} may not query on {root}/join/3",
        f"denied: {HOSTILE} may not query on {root}/join/8",
        "refused a connection: authentication failed (Expected extension",
        "refused a connection: authentication failed (Invalid password",
    ):
        assert line in log, f"{line!r} not in the router's log:\n{log[-3000:]}"
    # and nothing the honest processes did was refused
    assert "denied: agent-3" not in log and "denied: world" not in log


def test_the_same_attack_changes_a_run_without_secure_mode(procs: Procs) -> None:
    """Control: the hostile process is not harmless by itself, the router is what stops it."""
    run_id = "open"
    endpoint, _ = start_router(procs)
    watch = SecureWatch(endpoint, run_id, None)
    try:
        w, agents, trace = flock(procs, endpoint, run_id, None)
        wait_for(lambda: watch.step >= 50, 60, "step 50")
        # one round: every forged message once (a flood would only slow the run down)
        bad, bad_out = hostile(procs, "hostile", endpoint, run_id, None, "--rounds", "1")
        assert w.wait(180) == 0, w.text()[-3000:]
        assert bad.wait(30) == 0, bad.text()[-3000:]
    finally:
        watch.close()
    got = json.loads(bad_out.read_text())
    assert got["received"].get("beacons", 0) > 0 and got["received"].get("telemetry", 0) > 0
    assert got["received"].get("victim_beacons", 0) > 0
    # without the ACL the world cannot tell who asks: a live id is refused, a free one taken
    assert [r["ok"] for r in got["join_replies"]] == [False]
    assert "id 3 is already taken" in got["join_replies"][0]["reason"]
    assert [(r["ok"], r["id"]) for r in got["squat_replies"]] == [(True, 8)]
    assert not np.array_equal(np.load(trace)["x"], reference(), equal_nan=True)


def test_spawn_secure_runs_end_to_end_with_the_recorder(tmp_path: Path) -> None:
    cmd = [sys.executable, str(ROOT / "tools" / "spawn.py"), "--secure", "--quiet"]
    cmd += ["--steps", "300", "--run-id", "sp", "--record-dir", str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env(), cwd=tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "recording:" in p.stdout and "violations" in p.stdout
    assert "n/a" not in p.stdout.split("violations")[1].splitlines()[0]  # the recorder's
    log = (tmp_path / "sp.log").read_text()
    assert "authentication on, access control on" in log
    assert "denied:" not in log and "refused a connection" not in log
    sec = tmp_path / "sp-secure"
    assert stat.S_IMODE(os.stat(sec).st_mode) == 0o700
    for f in ("users.txt", "router.json5", "world.json5", "agent-0.json5"):
        assert stat.S_IMODE(os.stat(sec / f).st_mode) == 0o600


@pytest.mark.skipif(not security.have_cryptography(), reason="needs cryptography")
def test_spawn_tls_runs_end_to_end_and_a_client_without_certificate_is_refused(
    tmp_path: Path, procs: Procs
) -> None:
    cmd = [sys.executable, str(ROOT / "tools" / "spawn.py"), "--tls", "--quiet", "--no-record"]
    cmd += ["--steps", "200", "--run-id", "tl", "--record-dir", str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env(), cwd=tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "router tls/127.0.0.1:" in p.stderr
    # a client with a valid user and password but no certificate of the run's CA
    sec = security.init(tmp_path / "t2", "t2", 2, tls=True)
    endpoint, router = start_router(procs, "--secure", str(sec.dir), scheme="tls")
    conf = json.loads(sec.config("agent-0").read_text())
    del conf["transport"]["link"]["tls"]["connect_certificate"]
    del conf["transport"]["link"]["tls"]["connect_private_key"]
    (tmp_path / "nocert.json5").write_text(json.dumps(conf))
    h, out = hostile(procs, "nocert", endpoint, "t2", tmp_path / "nocert.json5")
    assert h.wait(30) == 3 and json.loads(out.read_text())["opened"] is False
    # and with its certificate, the same client gets in
    h, out = hostile(procs, "withcert", endpoint, "t2", sec.config("agent-0"), "--duration", "1")
    assert h.wait(30) == 0 and json.loads(out.read_text())["opened"] is True


def test_acl_and_configs_load_in_zenoh(tmp_path: Path) -> None:
    import zenoh

    sec = security.init(tmp_path, "r", 3, auto_agents=True)
    users = [line.split(":")[0] for line in (tmp_path / "users.txt").read_text().splitlines()]
    assert users == ["world", "recorder", "spawn", "agent-0", "agent-1", "agent-2", "agent"]
    conf = zenoh.Config.from_file(str(sec.router))
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {p["subjects"][0] for p in acl["policies"]} == set(users)
    rules = {r["id"]: r for r in acl["rules"]}
    a1 = [r for rid, r in rules.items() if rid.startswith("agent-1/")]
    ingress_puts = [
        r["key_exprs"] for r in a1 if r["flows"] == ["ingress"] and "put" in r["messages"]
    ]
    assert ingress_puts == [["flock/r/command/1", "flock/r/telemetry/1"]]
    for user in users:
        c = zenoh.Config.from_file(str(sec.config(user)))
        assert json.loads(c.get_json("transport/auth/usrpwd/user")) == user


def test_router_config_with_listen_is_a_whole_router_config(tmp_path: Path) -> None:
    """init --listen writes a router.json5 that a one-file router (zenohd) can run on."""
    import zenoh

    sec = security.init(tmp_path, "r", 2, listen=["tcp/0.0.0.0:7447"])
    conf = zenoh.Config.from_file(str(sec.router))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("access_control"))["default_permission"] == "deny"
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")).endswith("users.txt")


def test_router_listens_where_its_config_file_says_without_listen(procs: Procs) -> None:
    """``protocol.router --zenoh-config F`` (or ``--secure DIR``) without --listen listens on
    F's endpoints, not on the default one."""
    import zenoh

    from protocol.transport import make_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = procs.tmp / "router.json5"
    conf.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [endpoint]}}))
    p = procs.start("router", ["-m", "protocol.router", "--zenoh-config", str(conf)])
    wait_for(lambda: "router ready" in p.text() or not p.running(), 15, "the router")
    assert p.running(), p.text()
    assert f"listening on {endpoint} " in p.text()
    with zenoh.open(make_config("client", connect=[endpoint])) as s:
        assert s.info.routers_zid(), "no router on the file's endpoint"


def test_denial_log_reports_attempts_not_cache_evaluations() -> None:
    records: list[str] = []

    class Log:
        def warning(self, fmt: str, *a: Any) -> None:
            records.append(fmt % a)

    d = security.DenialLog(Log())
    d.out = io.StringIO()  # the lines passed on: not what this test reads
    zid = "82a73fc96139de6482efc834ed0c0278"
    subj = f"Interface(lo)+Username(agent-5)+Transport(Tcp)+{zid}"
    pre = "2026-01-01T00:00:00Z \x1b[35mTRACE\x1b[0m rx-1 ThreadId(09) "
    pre += "zenoh::net::routing::interceptor::access_control: "
    lines = [
        pre + "ACL (ingress): caching permissions for `flock/r/command/3` ...",
        pre + f"{zid} on {subj} is unauthorized to Put (ingress) on flock/r/command/3",
        pre + f"{zid} on {subj} is unauthorized to Query (ingress) on flock/r/command/3",
        pre + f"Using cached result: {zid} is unauthorized to Put (ingress) on flock/r/command/3",
        pre + f"Using cached result: {zid} is unauthorized to Put (ingress) on flock/r/command/3",
        pre + f"{zid} on {subj} is unauthorized to Put (egress) on flock/r/beacon/5",
        pre + f"{zid} on {subj} is authorized to Put (ingress) on flock/r/command/5",
    ]
    for line in lines:
        d.feed(line + "\n")
    assert records == ["denied: agent-5 may not put on flock/r/command/3 (1 time(s))"]
    assert d.summary().startswith("2 refused message(s) of 1 kind(s)")


def test_the_zenohd_router_file_has_the_network_settings_of_the_projects_router() -> None:
    """router.json5 for zenohd (``ROUTER_NETWORK``) sets what ``make_config`` sets for
    ``python -m protocol.router``, among it the 16 DataLow batches a link may queue (state
    and telemetry, not dropped when a recorder falls behind): clients have them too."""
    from protocol.security.files import ROUTER_NETWORK
    from protocol.transport import DATA_LOW_BATCHES, make_config

    router = make_config("router", listen=["tcp/127.0.0.1:7447"])
    for key, val in ROUTER_NETWORK.items():
        assert json.loads(router.get_json(key)) == val, key
    assert ROUTER_NETWORK["transport/link/tx/queue/size/data_low"] == DATA_LOW_BATCHES == 16
    client = make_config("client", connect=["tcp/127.0.0.1:7447"])
    assert json.loads(client.get_json("transport/link/tx/queue/size/data_low")) == 16


# -- the generated material: never stale, private from its creation ------------------------
def security_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    """``python -m protocol.security ARGV`` in this process: (exit status, stderr)."""
    try:
        code = security.main(list(argv))
    except SystemExit as e:  # argparse's refusals
        code = int(e.code or 0)
    return code, capsys.readouterr().err


def test_init_refuses_an_earlier_runs_folder_and_force_leaves_nothing_stale(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A second init on a folder of a run refuses (its processes may still log in with that
    material); --force replaces it, and nothing of the earlier, larger TLS run is left: no
    agent-5.json5 of a run of 3, no certificates of the old CA."""
    if not security.have_cryptography():
        pytest.skip("needs cryptography")
    out = tmp_path / "sec"
    big = ("init", str(out), "--run-id", "r", "--n", "6", "--tls")
    assert security_cli(capsys, *big)[0] == 0
    (out / "notes.txt").write_text("mine")  # not generated: left alone
    before = {f: f.read_bytes() for f in out.rglob("*") if f.is_file()}
    small = ("init", str(out), "--run-id", "r", "--n", "3")
    code, err = security_cli(capsys, *small)
    assert code == 2 and err.count("\n") == 1, err
    assert f"security: {out} already holds a run's material" in err and "--force" in err
    assert {f: f.read_bytes() for f in out.rglob("*") if f.is_file()} == before
    assert security_cli(capsys, *small, "--force")[0] == 0
    left = sorted(str(f.relative_to(out)) for f in out.rglob("*"))
    users = ["world", "recorder", "spawn", "agent-0", "agent-1", "agent-2"]
    assert left == sorted(
        ["users.txt", "acl.json5", "router.json5", "notes.txt"] + [f"{u}.json5" for u in users]
    )
    assert (out / "users.txt").read_bytes() != before[out / "users.txt"]
    # the certs subcommand alike, on a folder of PEM files
    certs = tmp_path / "certs"
    assert security_cli(capsys, "certs", str(certs), "--agents", "2", "--names", "old")[0] == 0
    code, err = security_cli(capsys, "certs", str(certs), "--agents", "1")
    assert code == 2 and "already holds certificates" in err and "--force" in err, err
    assert security_cli(capsys, "certs", str(certs), "--agents", "1", "--force")[0] == 0
    names = ["ca", "router", "world", "recorder", "spawn", "agent-0"]
    want = {"ca.pem", *(f"{n}.pem" for n in names[1:]), *(f"{n}-key.pem" for n in names[1:])}
    assert {f.name for f in certs.iterdir()} == want


def test_secrets_are_created_private_whatever_the_umask(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every file of init (ACL included) is 0600 and every folder 0700 from its creation: with
    umask 0 and chmod made a no-op (no narrowing after the fact), nothing is readable by
    others.  The CA's private key is not written at all."""
    if not security.have_cryptography():
        pytest.skip("needs cryptography")
    monkeypatch.setattr(os, "chmod", lambda *a, **k: None)
    old = os.umask(0)
    try:
        sec = security.init(tmp_path / "sec", "r", 2, tls=True)
        certs = security.make_certs(tmp_path / "only-certs", ["router", "agent-0"])
    finally:
        os.umask(old)
    for d in (sec.dir, sec.dir / "certs", certs):
        assert stat.S_IMODE(d.stat().st_mode) == 0o700, d
    public = {"ca.pem", "router.pem", "agent-0.pem", "agent-1.pem", "world.pem"}
    public |= {"recorder.pem", "spawn.pem"}
    for f in [*sec.dir.rglob("*"), *certs.iterdir()]:
        if f.is_file() and f.name not in public:  # certificates are public
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    assert (sec.dir / "acl.json5").is_file()
    assert not list(tmp_path.rglob("ca-key*")), "the CA's key was left behind"


@pytest.mark.skipif(not security.have_cryptography(), reason="needs cryptography")
def test_certificates_name_the_router_hosts_and_expire_in_a_week(tmp_path: Path) -> None:
    from cryptography import x509

    sec = security.init(tmp_path, "r", 1, tls=True, router_hosts=["10.1.2.3", "a.example"])
    cert = x509.load_pem_x509_certificate((sec.dir / "certs" / "router.pem").read_bytes())
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "a.example" in sans.get_values_for_type(x509.DNSName)
    assert "10.1.2.3" in {str(ip) for ip in sans.get_values_for_type(x509.IPAddress)}
    life = cert.not_valid_after_utc - cert.not_valid_before_utc
    assert life.total_seconds() == 7 * 86400 + 5 * 60  # 7 days, from 5 minutes before


def test_init_refuses_a_listen_endpoint_its_router_cannot_open(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--tls makes the router TLS-only: a tcp/ endpoint failed only when the router started
    ("Unsupported protocol: tcp"), and a tls/ one without --tls has no certificate."""
    out = tmp_path / "sec"
    base = ("init", str(out), "--run-id", "r", "--n", "2")
    code, err = security_cli(capsys, *base, "--tls", "--listen", "tcp/0.0.0.0:7447")
    assert code == 2, err
    assert "--listen tcp/0.0.0.0:7447: with --tls the router accepts TLS only" in err
    code, err = security_cli(capsys, *base, "--listen", "tls/0.0.0.0:7447")
    assert code == 2 and "a TLS endpoint needs --tls" in err, err
    assert not out.exists()
    with pytest.raises(ValueError, match="TLS only"):
        security.init(out, "r", 2, tls=True, listen=["tcp/127.0.0.1:7447"])


def test_the_pinned_id_is_the_formula_docs_protocol_gives(tmp_path: Path) -> None:
    """docs/protocol.md, section 11: a foreign agent given only its user and password
    computes the id the ACL requires; the shared ``agent`` user has none."""
    import hashlib

    sec = security.init(tmp_path, "r", 4, auto_agents=True)
    pw = sec.password("agent-3").encode()
    want = "a" + hashlib.sha256(b"flock-zid\0agent-3\0" + pw).hexdigest()[:31]
    assert json.loads(sec.config("agent-3").read_text())["id"] == want
    assert "id" not in json.loads(sec.config(security.AUTO_AGENT).read_text())
    acl = json.loads((tmp_path / "acl.json5").read_text())["access_control"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["agent-3"]["zids"] == [want] and "zids" not in subjects["agent"]
