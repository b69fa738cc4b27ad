"""Issue 6: the flock across hosts, with Linux network namespaces standing in for hosts.

Three namespaces: ``hub`` (the router and the world), ``b`` (agents 0-3) and ``c`` (agents
4-6 and the recorder), each of the two linked to ``hub`` by its own veth pair, with addresses in
10.231.0.0/16 and no route between ``b`` and ``c``: an agent reaches nothing but the router.
The run must complete and be bit for bit the single-host in-process lockstep run.

Needs root and ``ip`` (iproute2); skips, saying why, only where namespaces cannot be created.
Every process is started in its own process group and the group is killed at teardown, then
whatever is still inside the namespaces (``ip netns pids``), then the namespaces themselves.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from procs import env, wait_for

from engine.runner import run
from runconfig import scenario

N = 7
STEPS = 300
SEED = 5
PORT = 7447
# (peer namespace suffix, subnet): the hub is .1 on each subnet, the peer .2
LINKS = (("b", "10.231.1"), ("c", "10.231.2"))
AGENTS_IN = {"b": range(0, 4), "c": range(4, N)}


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and res.returncode != 0:
        raise AssertionError(f"`ip {' '.join(args)}` failed: {res.stderr.strip()}")
    return res


@dataclass
class Hosts:
    """Namespaces standing for hosts, and the processes started in them."""

    tmp: Path
    prefix: str
    made: list[str] = field(default_factory=list)
    popens: list[tuple[str, subprocess.Popen[bytes], Path]] = field(default_factory=list)

    def ns(self, name: str) -> str:
        return f"{self.prefix}-{name}"

    def add(self, name: str) -> None:
        ns = self.ns(name)
        _ip("netns", "add", ns)
        self.made.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")

    def link(self, a: str, b: str, subnet: str) -> None:
        """A veth pair between namespaces a (subnet.1) and b (subnet.2)."""
        ea, eb = f"v{os.getpid() % 100000}{b}a", f"v{os.getpid() % 100000}{b}b"
        _ip("link", "add", ea, "netns", self.ns(a), "type", "veth", "peer", eb, "netns", self.ns(b))
        for ns, dev, host in ((a, ea, 1), (b, eb, 2)):
            _ip("-n", self.ns(ns), "addr", "add", f"{subnet}.{host}/24", "dev", dev)
            _ip("-n", self.ns(ns), "link", "set", dev, "up")

    def start(self, host: str, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        log = self.tmp / f"{name.replace(' ', '_')}.log"
        with open(log, "ab") as f:
            p = subprocess.Popen(
                ["ip", "netns", "exec", self.ns(host), sys.executable, *args],
                stdout=f,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env(),
                cwd=str(self.tmp),
                start_new_session=True,  # its own process group, killed whole at teardown
            )
        self.popens.append((name, p, log))
        return p

    def text(self, name: str) -> str:
        log = self.tmp / f"{name.replace(' ', '_')}.log"
        return log.read_text(errors="replace") if log.exists() else ""

    def cleanup(self) -> None:
        for _, p, _ in self.popens:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except OSError:
                    pass
        for _, p, _ in self.popens:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                pass
        for ns in self.made:
            # anything still inside our own namespace was started by this test
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (OSError, ValueError):
                    pass
            _ip("netns", "del", ns, check=False)


def _can_make_namespaces() -> str | None:
    """Why network namespaces cannot be created here, or None if they can."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no `ip` command (install iproute2)"
    probe = f"disagree-probe-{os.getpid()}"
    try:
        res = _ip("netns", "add", probe, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"`ip netns add` failed: {e}"
    if res.returncode != 0:
        return f"`ip netns add` failed: {res.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


@pytest.fixture
def hosts(tmp_path: Path) -> Iterator[Hosts]:
    why = _can_make_namespaces()
    if why:
        pytest.skip(why)
    h = Hosts(tmp_path, f"disagree{os.getpid()}")
    try:
        h.add("hub")
        for peer, subnet in LINKS:
            h.add(peer)
            h.link("hub", peer, subnet)
        yield h
    finally:
        h.cleanup()
        left = set(_ip("netns", "list", check=False).stdout.split()) & set(h.made)
        assert not left, f"namespaces left behind: {left}"


def test_hosts_are_isolated(hosts: Hosts) -> None:
    """The topology itself: b and c each reach the hub on their own link, never each other."""
    for peer, subnet in LINKS:
        ok = _ip("-n", hosts.ns(peer), "route", "get", f"{subnet}.1", check=False)
        assert ok.returncode == 0, ok.stderr
    for src, dst in (("b", "10.231.2.2"), ("c", "10.231.1.2")):
        route = _ip("-n", hosts.ns(src), "route", "get", dst, check=False)
        assert route.returncode != 0, route.stdout


def test_flock_across_three_hosts_equals_in_process_run(hosts: Hosts) -> None:
    # long on purpose: three hosts set up, one run, then its trace against the in-process run
    run_id = f"netns{os.getpid()}"
    scen = ["--seed", str(SEED), "--steps", str(STEPS)]
    listen = [a for peer, subnet in LINKS for a in ("--listen", f"tcp/{subnet}.1:{PORT}")]
    router = hosts.start("hub", "router", ["-m", "protocol.router", *listen])
    wait_for(
        lambda: "router ready" in hosts.text("router") or router.poll() is not None,
        30,
        "the router in the hub namespace",
    )
    assert router.poll() is None, hosts.text("router")

    trace = hosts.tmp / "trace.npz"
    hub_ep = f"tcp/{LINKS[0][1]}.1:{PORT}"
    world = hosts.start(
        "hub",
        "world",
        ["-m", "world", "--run-id", run_id, "--connect", hub_ep, "--expect", str(N)]
        + ["--wait-recorder", "--trace", str(trace), *scen],
    )
    rrd = hosts.tmp / "run.rrd"
    recorder = hosts.start(
        "c",
        "recorder",
        ["-m", "recorder", "--run-id", run_id, "--connect", f"tcp/{LINKS[1][1]}.1:{PORT}"]
        + ["--out", str(rrd), *scen],
    )
    agents = {}
    for peer, subnet in LINKS:
        endpoint = f"tcp/{subnet}.1:{PORT}"  # the router's address on this host's link
        for i in AGENTS_IN[peer]:
            agents[i] = hosts.start(
                peer,
                f"agent {i}",
                ["-m", "agent", "--run-id", run_id, "--connect", endpoint, "--id", str(i), *scen],
            )
    try:
        rc = world.wait(180)
    except subprocess.TimeoutExpired:
        rc = None
    assert rc == 0, f"world exit {rc}:\n{hosts.text('world')[-3000:]}"
    for i, a in agents.items():
        try:
            arc = a.wait(15)
        except subprocess.TimeoutExpired:
            arc = None
        assert arc == 0, f"agent {i} exit {arc}:\n{hosts.text(f'agent {i}')[-2000:]}"
    try:
        rrc = recorder.wait(30)
    except subprocess.TimeoutExpired:
        rrc = None
    assert rrc == 0, f"recorder exit {rrc}:\n{hosts.text('recorder')[-2000:]}"
    assert rrd.stat().st_size > 0
    wlog = hosts.text("world")
    assert re.search(r"ended \(done\).*, 0 missed", wlog), wlog[-3000:]

    got = np.load(trace)
    cfg = scenario.resolve(
        scenario.override(scenario.load("heterogeneous"), {"steps": STEPS, "seed": SEED})
    )
    ref = run(cfg)
    assert got["x"].shape == ref.x.shape == (STEPS + 1, N, 2)
    assert np.array_equal(got["t"], np.arange(STEPS + 1) * cfg.world.ts)
    assert np.array_equal(got["x"], ref.x)
    assert np.array_equal(got["v"], ref.v)
    assert np.array_equal(got["pins"], ref.pins)
