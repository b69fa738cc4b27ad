"""Issue 7, faults: kill -9 of any one process at a random step, and stalled peers.

Each kill happens at a step drawn from a seeded generator (the seed is in the test, so a
failure replays).  The agent's kill -9 with the flock going on is also
``tests/test_processes.py::test_kill_9_of_one_agent_leaves_the_others_flocking`` (n = 7, a
fixed step); here it is a random agent at a random step, with the recorder running.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from procs import Procs, Watch, wait_for

from engine.runner import run
from recorder.process import RecorderProcess
from recorder.process import parse_args as recorder_args
from recorder.readback import load
from runconfig import scenario
from runconfig.outputs import free_path

TS = 0.02  # the heterogeneous scenario's step


def world_args(run_id: str, endpoint: str, *extra: str) -> list[str]:
    return ["-m", "world", "--run-id", run_id, "--connect", endpoint, *extra]


def agent_args(run_id: str, endpoint: str, i: int, *extra: str) -> list[str]:
    return ["-m", "agent", "--run-id", run_id, "--connect", endpoint, "--id", str(i), *extra]


def recorder_cmd(run_id: str, endpoint: str, out: Path, *extra: str) -> list[str]:
    return ["-m", "recorder", "--run-id", run_id, "--connect", endpoint, "--out", str(out)] + [
        "--nice",
        "0",
        *extra,
    ]


def flushed(log: str) -> list[int]:
    """The last step of each flush a recorder logged at DEBUG (recorder.rrd), in order."""
    return [int(k) for k in re.findall(r"flushed: steps up to (\d+) are in", log)]


def reference(n: int, steps: int):
    sc = scenario.override(scenario.load("heterogeneous"), {"n": n, "steps": steps})
    return run(scenario.resolve(sc))


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def no_traceback(*texts: str) -> None:
    for text in texts:
        assert "Traceback" not in text, text[-3000:]


# -- an agent ------------------------------------------------------------------------------


def test_kill_9_of_a_random_agent_at_a_random_step(procs: Procs, router: str) -> None:
    rng = np.random.default_rng(71)
    n, steps = 4, 600
    victim, k_kill = int(rng.integers(n)), int(rng.integers(50, 300))
    scen = ("--n", str(n), "--steps", str(steps))
    trace = procs.tmp / "trace.npz"
    watch = Watch(router, "fa")
    try:
        w = procs.start("world", world_args("fa", router, "--trace", str(trace), *scen))
        agents = [procs.start(f"agent {i}", agent_args("fa", router, i, *scen)) for i in range(n)]
        wait_for(lambda: watch.step >= k_kill or not w.running(), 60, f"step {k_kill}")
        os.kill(agents[victim].pid, signal.SIGKILL)
        assert w.wait(60) == 0, w.text()[-3000:]
        wait_for(lambda: watch.end is not None, 10, "the lifecycle end")
        stats = watch.end["stats"]
    finally:
        watch.close()
    assert [i for i, _ in stats["left"]] == [victim]
    k_left = stats["left"][0][1]
    assert k_kill <= k_left <= k_kill + 60  # by its token, within a few steps, not a timeout
    x = np.load(trace)["x"]
    assert np.isnan(x[k_left:, victim]).all()
    others = [i for i in range(n) if i != victim]
    assert np.isfinite(x[:, others]).all() and watch.states[steps]["ids"] == others
    # until it died the run is the in-process one; the others go on to the end
    assert np.array_equal(x[: k_kill - 1], reference(n, steps).x[: k_kill - 1])
    for i in others:
        assert agents[i].wait(10) == 0, agents[i].text()[-2000:]


# -- the recorder --------------------------------------------------------------------------


def test_the_recorder_keeps_no_telemetry_beyond_the_run_before_its_first_state(
    tmp_path: Path,
) -> None:
    """Before the first state there is no newest step to bound a step by: telemetry of step
    10^9 was kept to the end (the first state purges only the steps below it), so a flood of
    it grew the recorder without bound.  The run's own length bounds it now."""
    from protocol import messages as msg
    from protocol.keys import Keys

    args = recorder_args(["--run-id", "R", "--record-dir", str(tmp_path), "--steps", "300"])
    rec = RecorderProcess(args, logging.getLogger("t"))
    key = Keys("R").telemetry(3)
    for step in (10**9, 301, 300, 1):
        rec.receive("telemetry", (key, msg.telemetry(step, 3, [0], [10.0], [10.0], None)))
    assert rec.rejects.count == 2 and sorted(rec.tel) == [1, 300]


def test_the_recorder_forgets_an_agent_that_left(tmp_path: Path) -> None:
    """An agent's remembered d_ij stayed after it left: another agent that took its id later
    was recorded with the old one's memory until its own telemetry came."""
    from protocol import messages as msg
    from protocol.keys import Keys

    args = recorder_args(["--run-id", "R", "--record-dir", str(tmp_path), "--n", "3",
                          "--steps", "10"])  # fmt: skip
    rec = RecorderProcess(args, logging.getLogger("t"))
    keys = Keys("R")
    pos = {0: [0.0, 0.0], 1: [8.0, 0.0], 2: [0.0, 8.0]}

    def step(k: int, ids: list[int]) -> None:
        for i in ids:
            tel = msg.telemetry(k, i, [j for j in ids if j != i], [9.0] * (len(ids) - 1),
                                [9.5] * (len(ids) - 1), None)  # fmt: skip
            rec.receive("telemetry", (keys.telemetry(i), tel))
        state = msg.state(k, k * TS, ids, [pos[i] for i in ids], [[0.0, 0.0]] * len(ids), [],
                          {})  # fmt: skip
        rec.receive("state", (keys.state, state))
        rec.write_ready()

    step(0, [0, 1, 2])
    step(1, [0, 1, 2])
    assert 2 in rec.memory
    step(2, [0, 1])  # agent 2 left
    assert 2 not in rec.memory and rec.next_k == 3


def test_the_recorder_senses_with_the_range_the_world_senses_with(tmp_path: Path) -> None:
    """An agent that joined giving its own r was sensed by the world with it and by the
    recorder with the configuration's: the state now names such ranges (optional r)."""
    from protocol import messages as msg
    from protocol.keys import Keys

    def edges(own: list[list] | None) -> float:
        args = recorder_args(["--run-id", "R", "--record-dir", str(tmp_path), "--n", "2",
                              "--steps", "5", "--r", "13"])  # fmt: skip
        rec = RecorderProcess(args, logging.getLogger("t"))
        keys, ids = Keys("R"), [0, 1]
        for k in range(4):
            for i in ids:
                tel = msg.telemetry(k, i, [1 - i], [9.0], [9.5], None)
                rec.receive("telemetry", (keys.telemetry(i), tel))
            state = msg.state(k, k * TS, ids, [[0.0, 0.0], [12.0, 0.0]], [[0.0, 0.0]] * 2, [],
                              {}, r=own)  # fmt: skip
            rec.receive("state", (keys.state, state))
            rec.write_ready()
        rec.write_ready(final=True)
        assert rec.rejects.count == 0 and rec.next_k == 4
        return rec.summary("done")["edges"]

    assert edges(None) == 1  # 12 m apart, both sensing 13 m
    assert edges([[0, 5.0], [1, 5.0]]) == 0  # as the world senses them
    with pytest.raises(msg.ProtocolError, match="live ids"):
        msg.decode_state(msg.state(0, 0.0, [0], [[0.0, 0.0]], [[0.0, 0.0]], [], {},
                                   r=[[3, 5.0]]), 2)  # fmt: skip
    with pytest.raises(msg.ProtocolError, match="r must be > 0"):
        msg.decode_state(msg.state(0, 0.0, [0], [[0.0, 0.0]], [[0.0, 0.0]], [], {},
                                   r=[[0, -1.0]]), 2)  # fmt: skip


def test_recording_path_never_clobbers(tmp_path: Path) -> None:
    log = logging.getLogger("t")
    rec = tmp_path / "runs"
    args = recorder_args(["--run-id", "R", "--record-dir", str(rec)])
    assert RecorderProcess(args, log).path == rec / "R.rrd"
    assert rec.is_dir() and not list(rec.iterdir())  # made (and checked) at the start, empty
    (rec / "R.rrd").write_bytes(b"x")
    assert RecorderProcess(args, log).path == rec / "R-2.rrd"
    (rec / "R-2.rrd").write_bytes(b"x")
    assert RecorderProcess(args, log).path == rec / "R-3.rrd"
    out = tmp_path / "given.rrd"
    out.write_bytes(b"x")
    assert free_path(out) == tmp_path / "given-2.rrd"  # --out is not overwritten either


def test_an_in_process_run_never_clobbers_a_recording_either(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``spawn --in-process`` with a run id already recorded overwrote the first file, where
    a run of processes writes ``<id>-2.rrd`` (the README: a recording is never overwritten)."""
    from procs import tool

    spawn = tool("spawn")
    flags = ["--in-process", "--steps", "20", "--run-id", "same", "--record-dir", str(tmp_path)]
    assert spawn.main(flags) == 0
    first = (tmp_path / "same.rrd").read_bytes()
    assert spawn.main([*flags, "--seed", "1"]) == 0
    out = capsys.readouterr()
    assert f"recording: {tmp_path / 'same-2.rrd'}" in out.out
    assert f"run id same was used in {tmp_path}: recording to {tmp_path / 'same-2.rrd'}" in out.err
    assert (tmp_path / "same.rrd").read_bytes() == first
    assert (tmp_path / "same-2.rrd").stat().st_size > 0
    # and a log of that id alone (a run of processes with --no-record) takes it as well: the
    # recording went in beside the other run's log
    (tmp_path / "other.log").write_text("a run of processes\n")
    assert spawn.main([*flags[:-3], "other", "--record-dir", str(tmp_path)]) == 0
    assert f"recording: {tmp_path / 'other-2.rrd'}" in capsys.readouterr().out
    assert not (tmp_path / "other.rrd").exists()


def test_kill_9_of_the_recorder_then_a_second_file_of_the_same_run(
    procs: Procs, router: str
) -> None:
    rng = np.random.default_rng(72)
    n, steps = 3, 450  # realtime: 9 s
    k_kill = int(rng.integers(80, 180))
    scen = ("--n", str(n), "--steps", str(steps))
    out = procs.tmp / "run.rrd"
    trace = procs.tmp / "trace.npz"
    watch = Watch(router, "fr")
    try:
        rec1 = procs.start(
            "recorder 1", recorder_cmd("fr", router, out, "--log-level", "DEBUG", *scen)
        )
        w = procs.start(
            "world",
            world_args("fr", router, "--realtime", "--wait-recorder", "--trace", str(trace), *scen),
        )
        for i in range(n):
            procs.start(f"agent {i}", agent_args("fr", router, i, *scen))
        wait_for(lambda: watch.step >= k_kill or not w.running(), 60, f"step {k_kill}")
        # then the kill just after a flush (the recorder logs each one once it is written)
        before = len(flushed(rec1.text()))
        wait_for(lambda: len(flushed(rec1.text())) > before, 30, f"a flush after {k_kill}")
        os.kill(rec1.pid, signal.SIGKILL)
        rec1.wait(10)
        k_seen, k_flushed = watch.step, flushed(rec1.text())[-1]
        rec2 = procs.start("recorder 2", recorder_cmd("fr", router, out, *scen))
        assert w.wait(60) == 0, w.text()[-3000:]
        assert rec2.wait(30) == 0, rec2.text()[-3000:]
    finally:
        watch.close()
    x = np.load(trace)["x"]
    # the killed recorder's file loads every step of its last flush, and nothing the world
    # had not run (its state's step comes at most 5 steps, 0.1 s, after the file's)
    first = load(out)
    assert first.truncated and first.run_id == "fr"
    assert first.k[0] == 0 and np.array_equal(first.k, np.arange(len(first.k)))
    assert 0 < k_flushed <= first.k[-1] <= k_seen + 5, (k_flushed, k_seen)
    assert np.array_equal(first.x, x[: len(first.k)])
    # the restarted one did not overwrite it: a second file of the same run, from where it
    # joined to the end, complete
    second_path = procs.tmp / "run-2.rrd"
    assert f"{out} exists: recording to {second_path} instead" in rec2.text()
    second = load(second_path)
    assert not second.truncated and second.run_id == "fr"
    k0 = int(second.k[0])
    assert k0 > k_kill and "joined run fr at step" in rec2.text()
    assert np.array_equal(second.k, np.arange(k0, steps + 1))
    assert np.array_equal(second.x[:, :n], x[k0:])
    no_traceback(rec2.text(), w.text())


# -- the world -----------------------------------------------------------------------------


def test_kill_9_of_the_world_agents_leave_cleanly_after_world_timeout(
    procs: Procs, router: str
) -> None:
    rng = np.random.default_rng(73)
    n, timeout = 3, 2.0
    k_kill = int(rng.integers(50, 400))
    scen = ("--n", str(n), "--steps", "1000000")
    out = procs.tmp / "run.rrd"
    watch = Watch(router, "fw")
    try:
        rec = procs.start(
            "recorder", recorder_cmd("fw", router, out, "--world-timeout", "1", *scen)
        )
        w = procs.start("world", world_args("fw", router, "--wait-recorder", *scen))
        agents = [
            procs.start(
                f"agent {i}", agent_args("fw", router, i, "--world-timeout", str(timeout), *scen)
            )
            for i in range(n)
        ]
        wait_for(lambda: watch.step >= k_kill or not w.running(), 60, f"step {k_kill}")
        os.kill(w.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        # every agent notices within a second (the world's liveliness token) ...
        wait_for(
            lambda: all("the world vanished" in a.text() for a in agents),
            1.0,
            "the agents to notice",
        )
        # ... waits --world-timeout, and exits with a message, no traceback, within ~1 s more
        took = []
        for a in agents:
            assert a.wait(timeout + 1.5) == 4
            took.append(time.monotonic() - t_kill)
    finally:
        watch.close()
    assert timeout <= min(took) and max(took) <= timeout + 1.5, took
    for a in agents:
        assert f"the world is gone for {timeout:.1f} s: exiting" in a.text()
    no_traceback(*(a.text() for a in agents))
    # the recorder closes its file too, complete up to where the world died
    assert rec.wait(10) == 0, rec.text()[-3000:]
    assert "(world vanished)" in rec.text()
    got = load(out)
    assert not got.truncated and k_kill <= got.k[-1]


# -- the router ----------------------------------------------------------------------------


def test_kill_9_of_the_router_and_restart_resumes_the_run_bit_for_bit(
    procs: Procs, router: str
) -> None:
    """Lockstep: the world pauses while the router is away and repeats the cut step.

    Zenoh 1.10 clients reconnect by themselves (``connect/retry``) and re-declare their
    subscribers, queryables and liveliness tokens; the world keeps the agents whose tokens
    vanished with the router, so the run ends as the in-process run, bit for bit.
    """
    rng = np.random.default_rng(74)
    n, steps = 3, 2000
    k_kill = int(rng.integers(200, 600))
    scen = ("--n", str(n), "--steps", str(steps))
    trace = procs.tmp / "trace.npz"
    out = procs.tmp / "run.rrd"
    watch = Watch(router, "fo")  # its session reconnects too
    rec = procs.start("recorder", recorder_cmd("fo", router, out, *scen))
    w = procs.start(
        "world", world_args("fo", router, "--wait-recorder", "--trace", str(trace), *scen)
    )
    agents = [procs.start(f"agent {i}", agent_args("fo", router, i, *scen)) for i in range(n)]
    old = procs.all[0]
    assert old.name == "router"
    try:
        wait_for(lambda: watch.step >= k_kill or not w.running(), 60, f"step {k_kill}")
        os.kill(old.pid, signal.SIGKILL)
        old.wait(5)
        wait_for(lambda: "lost the router" in w.text(), 5, "the world to notice")
        again = procs.start("router again", ["-m", "protocol.router", "--listen", router])
        wait_for(lambda: "router ready" in again.text() or not again.running(), 15, "a router")
        assert w.wait(120) == 0, w.text()[-3000:]
        wait_for(lambda: watch.end is not None, 10, "the lifecycle end")
        stats = watch.end["stats"]
    finally:
        watch.close()
    text = w.text()
    assert "router back after" in text, text[-3000:]
    # nobody left, nobody missed a step: the cut step was repeated
    assert stats["left"] == [] and stats["missed"] == 0, text[-3000:]
    for a in agents:
        assert a.wait(10) == 0, a.text()[-2000:]
    assert np.array_equal(np.load(trace)["x"], reference(n, steps).x)
    # the recorder rode it out too: every step written, from the states the world repeated
    assert rec.wait(30) == 0, rec.text()[-3000:]
    got = load(out)
    assert np.array_equal(got.k, np.arange(steps + 1))
    no_traceback(text, rec.text(), *(a.text() for a in agents))


SLOW_FIRST = """
import sys, time
from agent import process as ap
first = [True]
orig = ap.AgentProcess.on_beacon
def on_beacon(self, sample):
    if self.joined and first[0]:
        first[0] = False
        time.sleep(1.5)  # a cold first step, made long (the agent under test, not a wait)
    return orig(self, sample)
ap.AgentProcess.on_beacon = on_beacon
sys.exit(ap.main(sys.argv[1:]))
"""


def test_an_agent_slow_on_its_first_beacon_misses_nothing(procs: Procs, router: str) -> None:
    """Lockstep: the step of an agent's first beacon waits world.process.FIRST_DEADLINE, not
    --deadline (a freshly started process answers its first beacon slowly), so a run whose
    agent takes 1.5 s over its first beacon, with a 0.3 s deadline and a drop at the first
    miss, misses nothing and is the in-process run bit for bit."""
    n, steps = 2, 40
    scen = ("--n", str(n), "--steps", str(steps))
    trace = procs.tmp / "trace.npz"
    watch = Watch(router, "sf")
    try:
        extra = ("--deadline", "0.3", "--max-misses", "1", "--trace", str(trace))
        w = procs.start("world", world_args("sf", router, *extra, *scen))
        slow = procs.start("slow agent", ["-c", SLOW_FIRST, *agent_args("sf", router, 0)[2:]])
        other = procs.start("agent 1", agent_args("sf", router, 1))
        assert w.wait(60) == 0, w.text()[-3000:]
        wait_for(lambda: watch.end is not None, 10, "the lifecycle end")
        stats = watch.end["stats"]
    finally:
        watch.close()
    assert stats["missed"] == 0 and stats["dropped"] == [], w.text()[-3000:]
    assert np.array_equal(np.load(trace)["x"], reference(n, steps).x)
    for a in (slow, other):
        assert a.wait(10) == 0, a.text()[-2000:]
    no_traceback(w.text(), slow.text(), other.text())


# -- backpressure --------------------------------------------------------------------------


@pytest.mark.parametrize("who", ["agent", "recorder"])
def test_a_stalled_peer_never_blocks_the_realtime_world_and_memory_stays_bounded(
    procs: Procs, router: str, who: str
) -> None:
    """SIGSTOP an agent, or the recorder, for 3 s while 64 MiB of junk is sent its way.

    The world keeps its step rate; nobody's memory grows with what the stalled peer does
    not read (Zenoh's queues drop under congestion; the recorder's inbox is bounded).
    """
    # long on purpose: one run with two stalled peers, then what each process shows
    import zenoh

    from protocol.keys import Keys
    from protocol.transport import make_config

    n, steps, stall = 3, 400, 3.0  # 8 s of realtime
    scen = ("--n", str(n), "--steps", str(steps))
    run_id = f"bp-{who}"
    keys = Keys(run_id)
    out = procs.tmp / "run.rrd"
    watch = Watch(router, run_id)
    rec = procs.start("recorder", recorder_cmd(run_id, router, out, "--inbox", "2000", *scen))
    w = procs.start("world", world_args(run_id, router, "--realtime", "--wait-recorder", *scen))
    agents = [procs.start(f"agent {i}", agent_args(run_id, router, i, *scen)) for i in range(n)]
    router_proc = procs.all[0]
    victim = agents[1] if who == "agent" else rec
    junk_key = keys.beacon(1) if who == "agent" else keys.telemetry(1)
    junk = b"\xc1" * (256 << 10)  # not msgpack: refused if it is ever read
    flood = zenoh.open(make_config("client", connect=[router]))
    try:
        wait_for(lambda: watch.step >= 50 or not w.running(), 60, "step 50")
        pids = {"world": w.pid, "router": router_proc.pid, "recorder": rec.pid}
        before = {name: rss_kib(pid) for name, pid in pids.items()}
        k0, t0 = watch.step, time.monotonic()
        os.kill(victim.pid, signal.SIGSTOP)
        try:
            pub = flood.declare_publisher(junk_key)
            for _ in range(256):  # 64 MiB toward the stalled process
                pub.put(junk)
            wait_for(lambda: time.monotonic() - t0 >= stall, stall + 1, "the stall")
            during = {name: rss_kib(pid) for name, pid in pids.items()}
            k1, t1 = watch.step, time.monotonic()
        finally:
            os.kill(victim.pid, signal.SIGCONT)
        t2 = time.monotonic()  # and once it has read what was waiting for it
        wait_for(lambda: time.monotonic() - t2 > 1.5, 3, "the stalled one to catch up")
        after = {name: rss_kib(pid) for name, pid in pids.items() if name != "router"}
        assert w.wait(60) == 0, w.text()[-3000:]
        wait_for(lambda: watch.end is not None, 10, "the lifecycle end")
        stats = watch.end["stats"]
    finally:
        flood.close()
        watch.close()
    # the world kept stepping on the wall clock while the peer was stopped
    assert (k1 - k0) >= 0.8 * (t1 - t0) / TS, (k0, k1, t1 - t0)
    assert stats["steps_per_s"] >= 0.9 / TS
    # no process grew with the 64 MiB the stalled one did not read (MiB of growth)
    growth = {name: (during[name] - before[name]) / 1024 for name in pids}
    print(f"RSS growth while the {who} was stopped (MiB): {growth}")
    assert growth["world"] < 8 and growth["router"] < 24, growth
    if who == "agent":
        assert growth["recorder"] < 24, growth
    assert (after["recorder"] - before["recorder"]) / 1024 < 32, (before, after)
    assert rec.wait(30) == 0, rec.text()[-3000:]
    for a in agents:
        assert a.wait(10) == 0, a.text()[-2000:]


def unit_recorder(tmp_path: Path, *extra: str) -> RecorderProcess:
    """A recorder process object without a session or a file, to drive by hand."""
    args = recorder_args(["--run-id", "u", "--record-dir", str(tmp_path), "--n", "2", *extra])
    proc = RecorderProcess(args, logging.getLogger("unit"))
    proc.rec = None
    return proc


def state(k: int, ids: list[int]) -> dict:
    xs = [[float(i), 0.0] for i in ids]
    return {"step": k, "t": k * TS, "ids": ids, "x": xs, "vel": xs, "pins": [], "stats": {}}


def test_the_recorder_inbox_is_bounded_and_drops_the_newest(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    proc = unit_recorder(tmp_path, "--inbox", "10")
    for k in range(100):
        proc._queue("state", (proc.keys.state, b"%d" % k))
    assert proc.inbox.qsize() == 10 and proc.dropped == 90
    kept = [int(proc.inbox.get_nowait()[1][1]) for _ in range(10)]
    assert kept == list(range(10))  # the oldest are kept: the newest were dropped
    assert proc.summary("done")["dropped"] == 90
    # and by bytes: large messages fill it before its count does
    import recorder.process as rp

    monkeypatch.setattr(rp, "INBOX_BYTES", 3000)
    proc = unit_recorder(tmp_path, "--inbox", "10")
    for _ in range(5):
        proc._queue("telemetry", (proc.keys.telemetry(0), b"x" * 1000))
    assert proc.inbox.qsize() == 3 and proc.dropped == 2 and proc.inbox_bytes == 3000
    assert proc.drain() and proc.inbox_bytes == 0  # read (and refused): the room is back
    proc._queue("telemetry", (proc.keys.telemetry(0), b"x" * 1000))
    assert proc.inbox.qsize() == 1 and proc.dropped == 2


def test_the_recorder_skips_a_lost_state_instead_of_waiting_forever(tmp_path: Path) -> None:
    import recorder.process as rp

    proc = unit_recorder(tmp_path)
    for k in [0, 1, 2, *range(4, 20)]:  # state 3 never comes
        proc.handle("state", state(k, [0, 1]))
    for k in proc.came:
        proc.came[k] -= rp.GRACE  # as if they came a while ago
    proc.write_ready()
    assert proc.next_k >= 20 - rp.LAG and proc.counts["steps_missing"] == 1
    assert proc.totals.steps == proc.next_k - 1  # every step but 3 written
    # and what is written is never buffered again: old states and telemetry are ignored
    proc.handle("state", state(1, [0, 1]))
    proc.handle("telemetry", {"step": 2, "id": 0, "nb": [], "d": [], "dhat": []})
    assert 1 not in proc.states and 2 not in proc.tel
    assert len(proc.states) <= 2 * rp.LAG + 2


def test_time_spent_writing_never_makes_a_step_overdue(tmp_path: Path, monkeypatch) -> None:
    """Step 5 waits for agent 1's telemetry. However long the recorder then takes to write
    (seconds later by the wall clock), step 5 is not overdue before GRACE s have passed
    since its state came, counted up to when the inbox was last found empty: its telemetry
    may be waiting in the inbox, and is in the recording once read."""
    import types

    import recorder.process as rp

    proc = unit_recorder(tmp_path)
    for k in range(20):
        proc.handle("state", state(k, [0, 1]))
        for i in (0, 1):
            if (k, i) != (5, 1):
                proc.handle("telemetry", {"step": k, "id": i, "nb": [], "d": [], "dhat": []})
    proc.clock = max(proc.came.values())  # the inbox was empty just after the last state
    late = types.SimpleNamespace(monotonic=lambda: proc.clock + 10 * rp.GRACE)
    monkeypatch.setattr(rp, "time", late)  # the wall clock, while the steps are written
    proc.write_ready()
    assert proc.next_k == 5 and proc.counts["telemetry_missing"] == 0
    # the telemetry was in the inbox after all: read in the next pass, step 5 is complete
    proc.handle("telemetry", {"step": 5, "id": 1, "nb": [], "d": [], "dhat": []})
    proc.write_ready()
    assert proc.next_k == 20
    assert proc.counts["telemetry_missing"] == 0
    # a step whose telemetry really never comes is written once GRACE s of the inbox passed
    proc.handle("state", state(20, [0, 1]))
    for k in range(21, 30):
        proc.handle("state", state(k, [0, 1]))
        for i in (0, 1):
            proc.handle("telemetry", {"step": k, "id": i, "nb": [], "d": [], "dhat": []})
    proc.clock = proc.came[20] + rp.GRACE
    proc.write_ready()
    assert proc.next_k > 20 and proc.counts["telemetry_missing"] == 2  # step 20: agents 0, 1


def test_a_backlog_is_written_as_it_is_read(tmp_path: Path) -> None:
    """A recorder that fell behind finds thousands of messages in its inbox: it writes the
    steps they complete as it reads them, so their decoded messages never all live at once
    (Python keeps the memory they took), and every step is in the recording."""
    import recorder.process as rp
    from protocol import messages as m

    proc = unit_recorder(tmp_path, "--inbox", "100000")
    steps, ids, batch = 1500, [0, 1], 50
    xs = [[float(i), 0.0] for i in ids]
    for k in range(steps):
        proc.inbox.put_nowait(("state", (proc.keys.state, m.state(k, k * TS, ids, xs, xs, [], {}))))
        if k % batch == batch - 1:  # each agent's telemetry, 50 steps a message, as agents send
            for i in ids:
                steps_in = range(k - batch + 1, k + 1)
                entries = [{"step": j, "nb": [], "d": [], "dhat": []} for j in steps_in]
                msg = m.telemetry_batch(i, entries, None)
                proc.inbox.put_nowait(("telemetry", (proc.keys.telemetry(i), msg)))
    held: list[int] = []
    write_ready = proc.write_ready

    def counting(final: bool = False) -> None:
        held.append(len(proc.states))
        write_ready(final)

    proc.write_ready = counting  # type: ignore[method-assign]
    proc.clock = 0.0  # the inbox was last empty long before any of these came
    proc.read_inbox()
    assert proc.inbox.empty() and proc.counts["telemetry_missing"] == 0
    assert proc.next_k >= steps - rp.LAG - 1  # all written but the last few (they wait for more)
    assert len(held) > steps // rp.DRAIN_MAX  # written in pieces as the inbox was read
    assert max(held) <= 2 * rp.DRAIN_MAX  # states decoded at once: never the whole backlog


def test_a_late_recorder_records_from_the_step_it_joins(tmp_path: Path) -> None:
    proc = unit_recorder(tmp_path)
    proc.handle("telemetry", {"step": 499, "id": 0, "nb": [], "d": [], "dhat": []})
    proc.handle("telemetry", {"step": 501, "id": 0, "nb": [], "d": [], "dhat": []})
    assert sorted(proc.tel) == [499, 501]  # kept until the first state says where we are
    for k in range(500, 510):
        proc.handle("state", state(k, [0, 1]))
    assert sorted(proc.tel) == [501]  # before the first step recorded: forgotten
    proc.write_ready(final=True)
    assert proc.first_k == 500 and proc.totals.first_t == 500 * TS and proc.totals.steps == 10
    assert proc.summary("done")["first_step"] == 500
