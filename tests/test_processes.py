"""Issue 3: real processes over Zenoh (router, world, agents), as a user runs them."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from procs import (
    ROOT,
    Procs,
    Watch,
    alive,
    cmdline,
    descendants,
    env,
    free_port,
    kill_all,
    open_viewer,
    save_stream,
    tool,
    wait_for,
)

from engine.runner import run
from protocol import messages as m
from runconfig import scenario

N = 7
STOP_LIMIT = 5.0  # s: spawn stops everything in its 2 s budget (0.5-1 s measured at n = 30);
# the test allows for a loaded CI machine (2.7 s seen here with the load average at 20)


def world_args(run_id: str, endpoint: str, *extra: str) -> list[str]:
    return ["-m", "world", "--run-id", run_id, "--connect", endpoint, *extra]


def agent_args(run_id: str, endpoint: str, i: int | str, *extra: str) -> list[str]:
    return ["-m", "agent", "--run-id", run_id, "--connect", endpoint, "--id", str(i), *extra]


def start_flock(
    procs: Procs,
    endpoint: str,
    run_id: str,
    steps: int,
    ids: range,
    world_extra: tuple[str, ...] = (),
    scen: tuple[str, ...] = (),
):
    trace = procs.tmp / f"{run_id}.npz"
    w = procs.start(
        "world",
        world_args(
            run_id, endpoint, "--steps", str(steps), "--trace", str(trace), *world_extra, *scen
        ),
    )
    agents = {
        i: procs.start(f"agent {i}", agent_args(run_id, endpoint, i, "--steps", str(steps), *scen))
        for i in ids
    }
    return w, agents, trace


def test_lockstep_equals_in_process_bit_for_bit(procs: Procs, router: str) -> None:
    steps = 500
    w, agents, trace = start_flock(procs, router, "bits", steps, range(N))
    assert w.wait(120) == 0, w.text()[-3000:]
    for a in agents.values():
        assert a.wait(10) == 0, a.text()[-2000:]
    got = np.load(trace)
    cfg = scenario.resolve(scenario.override(scenario.load("heterogeneous"), {"steps": steps}))
    ref = run(cfg)
    assert got["x"].shape == ref.x.shape == (steps + 1, N, 2)
    assert np.array_equal(got["x"], ref.x)
    assert np.array_equal(got["v"], ref.v)
    assert np.array_equal(got["pins"], ref.pins)


def test_lockstep_of_100_processes_loses_nothing_and_equals_in_process(tmp_path: Path) -> None:
    """n = 100 (the suite's budget; tools/bench.py measures 300 and 1,000): every beacon and
    command arrives (no missed step, docs/protocol.md 1: QoS), so the run is bit for bit."""
    n, steps = 100, 60
    trace = tmp_path / "n100.npz"
    scen = ("--n", str(n), "--steps", str(steps), "--spread", "60")
    flags = (*scen, "--no-record", "--quiet", "--run-id", "n100")
    out = run_spawn(tmp_path, *flags, "--trace", str(trace), timeout=240)
    assert out.returncode == 0, out.stdout + out.stderr
    pairs = [re.split(r"\s{2,}", line.strip(), maxsplit=1) for line in out.stdout.splitlines()]
    table = {p[0]: p[1] for p in pairs if len(p) == 2}
    assert table["missed steps"] == "0", out.stdout
    assert f"trace: {trace}" in out.stdout.splitlines(), out.stdout  # where it went
    got = np.load(trace)
    cfg = scenario.resolve(
        scenario.override(scenario.load("heterogeneous"), {"steps": steps, "n": n, "spread": 60.0})
    )
    ref = run(cfg)
    assert got["x"].shape == ref.x.shape == (steps + 1, n, 2)
    assert np.array_equal(got["x"], ref.x) and np.array_equal(got["v"], ref.v)
    assert np.array_equal(got["pins"], ref.pins)


def test_kill_9_of_one_agent_leaves_the_others_flocking(procs: Procs, router: str) -> None:
    steps = 1500
    watch = Watch(router, "kill9")
    try:
        w, agents, trace = start_flock(procs, router, "kill9", steps, range(N))
        wait_for(lambda: watch.step >= 200, 60, "step 200")
        os.kill(agents[3].pid, signal.SIGKILL)
        k_kill = watch.step  # the world is at this step or past it (states lag, never lead)
        assert w.wait(120) == 0, w.text()[-3000:]
        assert watch.end is not None and watch.end["reason"] == "done"
        left = watch.end["stats"]["left"]
    finally:
        watch.close()
    assert [i for i, _ in left] == [3]
    k_left = left[0][1]
    # removed within a few steps of the kill (counted from the step seen at the kill, not from
    # step 200: a test process scheduled late saw 200 late), not after misses on a timeout
    assert 200 <= k_kill <= k_left <= k_kill + 60, (k_kill, k_left)
    assert watch.end["stats"]["dropped"] == []
    got = np.load(trace)
    assert np.isnan(got["x"][k_left:, 3]).all()  # nobody senses it any more
    others = [i for i in range(N) if i != 3]
    assert np.isfinite(got["x"][:, others]).all()
    final = watch.states[steps]
    assert final["ids"] == others
    assert final["stats"]["components"] == 1  # the six still flock together
    assert "agent 3 vanished" in w.text()


def test_late_agent_joins_with_auto_id(procs: Procs, router: str) -> None:
    steps = 600
    watch = Watch(router, "late")
    try:
        w, agents, trace = start_flock(
            procs, router, "late", steps, range(N - 1), world_extra=("--expect", str(N - 1))
        )
        wait_for(lambda: watch.step >= 100, 60, "step 100")
        late = procs.start("late agent", agent_args("late", router, "auto", "--steps", str(steps)))
        assert w.wait(120) == 0, w.text()[-3000:]
        joined = watch.end["stats"]["joined"]
    finally:
        watch.close()
    assert late.wait(10) == 0, late.text()
    assert "as agent 6" in late.text()
    # its lines say which agent it became, from the join on (they said agent[auto] to the end)
    after = late.text().split("as agent 6", 1)[1].strip().splitlines()
    assert after and all(" agent[6] " in line for line in after if line[:2].isdigit()), after
    k_join = dict((i, k) for i, k in joined)[6]
    assert k_join > 100
    got = np.load(trace)
    assert np.isnan(got["x"][:k_join, 6]).all()
    assert np.isfinite(got["x"][k_join:, 6]).all()
    # it is placed by the scenario's rule: at least 2 m from every agent present
    others = got["x"][k_join, :6]
    assert np.min(np.linalg.norm(others - got["x"][k_join, 6], axis=1)) >= 2.0
    # and it is in the flock from then on: within some agent's range (13 m) at every step,
    # in the world's states, and the seven one component at the end
    gap = np.linalg.norm(got["x"][k_join:, :6] - got["x"][k_join:, 6:7], axis=2).min(axis=1)
    assert (gap < 13.0).all(), gap.max()
    assert all(
        6 in watch.states[k]["ids"] for k in range(k_join + 1, steps + 1) if k in watch.states
    )
    assert watch.states[steps]["stats"]["components"] == 1
    assert watch.end["stats"]["missed"] == 0


def test_second_claim_of_an_id_is_refused(procs: Procs, router: str) -> None:
    watch = Watch(router, "dup")
    try:
        w, agents, _ = start_flock(
            procs, router, "dup", 100000, range(2), world_extra=("--expect", "2"), scen=("--n", "2")
        )
        wait_for(lambda: watch.step >= 10, 60, "step 10")
        dup = procs.start("dup", agent_args("dup", router, 0, "--n", "2"))
        assert dup.wait(30) != 0
        assert "id 0 is already taken" in dup.text()
        assert agents[0].running() and w.running()
        step = watch.step
        wait_for(lambda: watch.step > step + 20, 30, "the run to go on")
    finally:
        watch.close()


def test_malformed_and_wrong_version_messages_are_refused(procs: Procs, router: str) -> None:
    steps = 400
    watch = Watch(router, "bad")
    try:
        w, agents, trace = start_flock(procs, router, "bad", steps, range(N))
        wait_for(lambda: watch.step >= 20, 60, "step 20")
        keys = watch.keys
        good = m.unpack(m.command(watch.step, 3, [0.0, 0.0]), "command")
        wrong_version = m.encode({**good, "v": 99})
        watch.put(keys.command(3), b"\xc1garbage")  # not msgpack
        watch.put(keys.command(6), wrong_version)  # one log line per sender: another key
        watch.put(keys.command(4), m.command(watch.step, 3, [0.0, 0.0]))  # id mismatch
        watch.put(keys.command(5), m.command(watch.step, 5, [float("nan"), 0.0]))
        watch.put(keys.beacon(2), b"\x92\x01\x02")  # an array, not a map
        watch.put(keys.beacon(1), m.encode({"v": 0, "type": "beacon"}))
        assert w.wait(120) == 0, w.text()[-3000:]
        assert watch.end["stats"]["rejected"] >= 4
    finally:
        watch.close()
    text = w.text()
    assert "not msgpack" in text
    assert f"schema version 99, expected {m.VERSION}" in text
    assert "does not match the key's id" in text
    assert "u is not finite" in text
    assert agents[2].wait(10) == 0 and agents[1].wait(10) == 0
    assert "expected a map" in agents[2].text()
    assert "schema version 0" in agents[1].text()
    # refused without harm: the run is still the in-process run bit for bit, because the
    # junk never replaced a real command (commands are matched by key, id and step)
    cfg = scenario.resolve(scenario.override(scenario.load("heterogeneous"), {"steps": steps}))
    assert np.array_equal(np.load(trace)["x"], run(cfg).x)


def run_spawn(tmp_path: Path, *flags: str, timeout: float) -> subprocess.CompletedProcess:
    """``tools/spawn.py FLAGS`` run to its end, recording into ``tmp_path``; output captured."""
    cmd = [sys.executable, str(ROOT / "tools" / "spawn.py"), *flags, "--record-dir", str(tmp_path)]
    return subprocess.run(
        cmd, cwd=tmp_path, env=env(), capture_output=True, text=True, timeout=timeout
    )


@contextlib.contextmanager
def spawn_running(
    tmp_path: Path, *flags: str, ignore_sigint: bool = False
) -> Iterator[subprocess.Popen]:
    """``tools/spawn.py FLAGS`` started in its own session (output in a pipe), recording into
    ``tmp_path`` (with SIGINT ignored, as ``nohup`` starts it, if ``ignore_sigint``); killed
    with every process it started if still running at the end."""
    cmd = [sys.executable, str(ROOT / "tools" / "spawn.py"), *flags, "--record-dir", str(tmp_path)]
    spawn = subprocess.Popen(
        cmd,
        cwd=tmp_path,
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        preexec_fn=(lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        if ignore_sigint
        else None,
    )
    try:
        yield spawn
    finally:
        kill_all(spawn, descendants(spawn.pid), tmp_path)  # (before the kill: then init's)


def test_a_world_that_fails_after_the_run_fails_spawn(tmp_path: Path) -> None:
    """The trace's path taken by a folder during the run: the world cannot write the trace
    at the end and exits 1.  spawn said 0 with the summary, and the trace was lost in
    silence; now it says which process failed and exits 1.  (A folder that cannot be made at
    the start is refused before anything starts: tests/test_refusals.py.)"""
    folder = tmp_path / "traces"
    flags = ("--n", "3", "--steps", "100", "--realtime", "--no-record", "--quiet")
    flags += ("--run-id", "lost", "--trace", str(folder / "t.npz"))
    with spawn_running(tmp_path, *flags) as spawn:
        log = tmp_path / "lost.log"
        # the world checks its --trace at its start too: take the path once it runs
        wait_for(
            lambda: log.exists() and log.read_text().count("joined run") >= 3, 60, "the agents in"
        )
        (folder / "t.npz").mkdir()
        out, _ = spawn.communicate(timeout=120)
    text = out.decode(errors="replace")
    assert spawn.returncode == 1, text
    assert "spawn: the world exited with code 1" in text and "steps/s" in text, text
    log_text = log.read_text()
    assert "the trace of 101 steps could not be written" in log_text, log_text[-3000:]
    assert "Traceback" not in log_text, log_text[-3000:]
    # the steps are kept, and the trace can be written from them once the path is free
    assert sorted(p.name for p in folder.iterdir()) == ["t.npz", "t.npz.part"]
    assert "python -m world.trace" in log_text and "t.npz.part" in log_text, log_text[-3000:]
    (folder / "t.npz").rmdir()
    res = subprocess.run(
        [sys.executable, "-m", "world.trace", str(folder / "t.npz.part")],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert np.load(folder / "t.npz")["x"].shape == (101, 3, 2)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_leaves_no_process(tmp_path: Path, sig: int) -> None:
    flags = ("--n", str(N), "--duration", "600", "--run-id", f"stop{sig}", "--quiet")
    with spawn_running(tmp_path, *flags) as spawn:
        log = tmp_path / f"stop{sig}.log"
        wait_for(
            lambda: (
                log.exists()
                and log.read_text().count("joined run") >= N
                and "started (lockstep)" in log.read_text()
            ),  # the recorder saw the start
            60,
            "every agent to join and the run to start",
        )
        kids = descendants(spawn.pid)
        assert len(kids) >= N + 3  # router, world, recorder and the agents
        t0 = time.monotonic()
        if sig == signal.SIGINT:
            os.killpg(spawn.pid, sig)  # as a terminal does: the whole foreground group
        else:
            spawn.send_signal(sig)
        out, _ = spawn.communicate(timeout=10)
        # the README's 2 s for every process, plus scheduling slack on a loaded machine
        wait_for(lambda: not any(alive(p) for p in kids), STOP_LIMIT, "every child to exit")
        took = time.monotonic() - t0
    assert spawn.returncode != 0
    assert took <= STOP_LIMIT, took
    # and it still says what was done: the steps, and where the recording is
    text = out.decode(errors="replace")
    assert "interrupted" in text and re.search(r"^steps\s+\d+", text, re.M), text
    assert f"recording: {tmp_path / f'stop{sig}.rrd'}" in text, text
    assert (tmp_path / f"stop{sig}.rrd").stat().st_size > 0
    # a stop is no error: agents answering a beacon as their session closed logged a
    # "session closed" traceback (a few at each Ctrl-C of a realtime n = 30 run)
    assert "Traceback" not in log.read_text(), log.read_text()[-3000:]


@pytest.mark.parametrize(
    ("sig", "ignored"), [(signal.SIGINT, False), (signal.SIGINT, True), (signal.SIGTERM, False)]
)
def test_ctrl_c_or_sigterm_of_an_in_process_run_closes_its_recording(
    tmp_path: Path, sig: int, ignored: bool
) -> None:
    """``--in-process`` stopped: it said so with a KeyboardInterrupt traceback and no path
    (and SIGTERM killed it, the recording left unclosed).  Now: how many steps were
    recorded, the recording closed and named, exit code 130.  Also when started with SIGINT
    ignored (``nohup``, ``cmd &`` in a script): ``kill -INT`` did nothing then."""
    from recorder.readback import load

    # what a recording of no step holds (blueprint, properties: ~190 KB): steps come after
    empty = tmp_path / "empty"
    empty.mkdir()
    run_spawn(empty, "--in-process", "--n", "3", "--steps", "0", "--run-id", "e", timeout=120)
    head = (empty / "e.rrd").stat().st_size
    rrd, npz = tmp_path / "ip.rrd", tmp_path / "ip.npz"
    flags = ("--in-process", "--n", "3", "--steps", "1000000", "--run-id", "ip", "--quiet")
    flags += ("--export", str(npz), "--record-every", "3")  # states of steps 0, 3, 6, ...
    with spawn_running(tmp_path, *flags, ignore_sigint=ignored) as spawn:
        wait_for(lambda: rrd.exists() and rrd.stat().st_size > head + 50_000, 120, "steps in it")
        spawn.send_signal(sig)
        out, _ = spawn.communicate(timeout=60)
    text = out.decode(errors="replace")
    assert spawn.returncode == 130, text
    assert "Traceback" not in text, text
    said = re.search(r"spawn: interrupted after step (\d+) \((\d+) states recorded\) in "
                     r"[\d.]+ s; the recording is closed", text)  # fmt: skip
    assert said and f"recording: {rrd}" in text, text
    rec = load(rrd)
    assert not rec.truncated and rec.steps == int(said[2]) > 1
    assert np.array_equal(rec.k, 3 * np.arange(rec.steps)) and rec.k[-1] == int(said[1])
    # the export needs the run's end; it says so, and how to get the steps recorded
    review = f"python tools/review.py {rrd} --export {npz}"
    assert f"--export {npz} was not written (the run did not end); {review} writes" in text, text
    assert not npz.exists()
    if sig == signal.SIGTERM:  # (once is enough: the command is the same)
        cmd = [sys.executable, *review.split()[1:], "--no-figures"]
        done = subprocess.run(cmd, cwd=ROOT, env=env(), capture_output=True, timeout=300)
        assert done.returncode == 0, done.stderr.decode(errors="replace")
        assert np.array_equal(np.load(npz)["x"], rec.x)


def test_no_agents_says_how_agents_join_and_they_do(tmp_path: Path) -> None:
    """``--no-agents``: spawn said "2 agent processes" and nothing of how to start them; it
    now prints the command, and agents started with it (I = their id) make the run."""
    flags = ("--no-agents", "--n", "2", "--steps", "30", "--run-id", "na", "--quiet")
    agents: list[subprocess.Popen] = []
    with spawn_running(tmp_path, *flags) as spawn:
        assert spawn.stdout is not None
        lines = [spawn.stdout.readline().decode() for _ in range(2)]
        assert "waiting for 2 agents (ids 0-1)" in lines[0], lines
        cmd = lines[1].split("each: ", 1)[1].split()
        assert cmd[:3] == ["python", "-m", "agent"] and cmd[-2:] == ["--id", "I"], lines
        try:
            for i in range(2):
                agents.append(
                    subprocess.Popen(
                        [sys.executable, *cmd[1:-1], str(i)],
                        cwd=ROOT,
                        env=env(),
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )  # fmt: skip
                )
            out, _ = spawn.communicate(timeout=120)
            codes = [a.wait(30) for a in agents]
        finally:
            for a in agents:
                if a.poll() is None:
                    a.kill()
                    a.wait()
    text = out.decode(errors="replace")
    assert spawn.returncode == 0 and codes == [0, 0], text
    assert re.search(r"^steps\s+30$", text, re.M) and re.search(
        r"^missed steps\s+0$", text, re.M
    ), text


def test_ctrl_c_before_the_run_starts_is_an_interrupt(tmp_path: Path) -> None:
    """A terminal's Ctrl-C while the world waits for its agents reaches the world and spawn
    at once: the world exits before spawn has seen its own signal, and spawn said "the world
    exited early" (exit 1).  It is an interrupt: exit 130, with the table of nothing done."""
    flags = ("--no-agents", "--n", "2", "--steps", "30", "--run-id", "early", "--quiet")
    log = tmp_path / "early.log"
    with spawn_running(tmp_path, *flags) as spawn:
        wait_for(lambda: log.exists() and "agents expected" in log.read_text(), 60, "the world")
        os.killpg(spawn.pid, signal.SIGINT)
        out, _ = spawn.communicate(timeout=30)
    text = out.decode(errors="replace")
    assert spawn.returncode == 130, text
    assert "spawn: interrupted" in text and "exited early" not in text, text


STUCK = """
import sys, time
from protocol.transport import Stopper
stop = Stopper().install(watchdog=0.5)
print("ready", flush=True)
if sys.argv[1] == "stuck":
    while True:  # ignores its stop, as a process stuck in a call would
        time.sleep(0.05)
while not stop.wait(0.05):
    pass
"""


@pytest.mark.parametrize("how", ["stuck", "stops"])
def test_a_process_stuck_after_sigterm_exits_and_says_where(procs: Procs, how: str) -> None:
    """protocol.transport.STOP_WATCHDOG: the first stop signal arms a forced exit with every
    thread's traceback; a process that stops in time exits as it would without it."""
    p = procs.start(how, ["-c", STUCK, how])
    wait_for(lambda: "ready" in p.text() or not p.running(), 30, "the process to be ready")
    p.popen.send_signal(signal.SIGTERM)
    code, text = p.wait(30), p.text()
    if how == "stuck":
        assert code == 1, text
        # where it was: the loop that ignores the stop (line 8 of STUCK)
        assert "most recent call first" in text and 'File "<string>", line 8' in text, text
    else:
        assert code == 0 and text == "ready\n", text


BUSY = """
import threading
from protocol.transport import Stopper
stop, ev = Stopper(), threading.Event()
stop.also(ev)
stop.install()
print("ready", flush=True)
while not stop.is_set():  # as the world's lockstep loop does with all_in, without the rest
    ev.clear()
    ev.wait(0)
"""


def test_a_stop_signal_never_deadlocks_a_loop_on_the_stoppers_events(procs: Procs) -> None:
    """The handler takes no lock: interrupting the main thread inside ``ev.clear()`` or
    ``ev.wait()`` and setting ``ev`` there deadlocked 18 of 40 such processes before."""
    ps = [procs.start(f"busy {i}", ["-c", BUSY]) for i in range(16)]
    wait_for(lambda: all("ready" in p.text() for p in ps), 60, "every process to be ready")
    for p in ps:
        p.popen.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 20
    codes = [p.wait(max(0.1, deadline - time.monotonic())) for p in ps]
    assert codes == [0] * len(ps)


def test_spawn_serves_the_live_stream_where_it_is_told(tmp_path: Path) -> None:
    """``spawn --serve --serve-host 0.0.0.0 --grpc-port P``: the recorder's stream listens on
    every interface at P while the run goes, and spawn says what to connect to; a viewer
    (Rerun's CLI saving what it gets) connected mid-run receives the run from its start, the
    file's steps; an address that is not one is refused before anything starts."""
    import socket

    from recorder.readback import load

    bad = run_spawn(tmp_path, "--n", "3", "--serve", "--serve-host", "far", timeout=60)
    assert bad.returncode == 2 and "--serve-host must be an IP address" in bad.stderr
    port = free_port()
    flags = ("--n", "3", "--duration", "600", "--serve", "--serve-host", "0.0.0.0")
    flags += ("--grpc-port", str(port), "--quiet", "--run-id", "live")
    viewer = None
    try:
        with spawn_running(tmp_path, *flags) as spawn:
            listening = f"00000000:{port:04X} 00000000:0000 0A"  # 0.0.0.0:port, LISTEN
            tcp = Path("/proc/net/tcp")
            wait_for(lambda: listening in tcp.read_text(), 60, "the stream to listen")
            live = tmp_path / "viewer.rrd"
            viewer = save_stream(f"rerun+http://127.0.0.1:{port}/proxy", live)
            rrd = tmp_path / "live.rrd"
            wait_for(
                lambda: rrd.exists() and rrd.stat().st_size > 100_000, 60, "some steps in the file"
            )
            spawn.send_signal(signal.SIGTERM)
            out, _ = spawn.communicate(timeout=30)
        said, _ = viewer.communicate(timeout=30)  # the stream closed: it saved and exited
    finally:
        if viewer is not None and viewer.poll() is None:
            viewer.kill()
            viewer.wait()
    text = out.decode(errors="replace")
    url = f"rerun+http://{socket.gethostname()}:{port}/proxy"
    assert f"live stream: rerun --connect {url}" in text, text
    assert viewer.returncode == 0, said.decode(errors="replace")
    got, file = load(live), load(rrd)
    assert got.k[0] == 0 and len(got.k) == len(file.k) > 10, (got.k, file.k)
    assert np.array_equal(got.x, file.x) and got.config == file.config


def test_spawn_streams_to_a_viewer_already_open(tmp_path: Path) -> None:
    """``spawn --connect-viewer URL`` with a viewer open (Rerun's CLI, saving what it gets):
    the viewer receives every step of the run, the file's; spawn says where it streams.  No
    viewer at the URL, a URL that is not a viewer's, or ``--no-record``: refused with why,
    before anything starts (Rerun's client would hold each log call for seconds, then fail
    the recorder's flush)."""
    from recorder.readback import load

    nobody = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    out = run_spawn(tmp_path, "--n", "3", "--connect-viewer", nobody, timeout=60)
    assert out.returncode == 2 and f"no Rerun viewer answers at {nobody}" in out.stderr
    for url in (
        "http://127.0.0.1:9876/proxy",
        "rerun+http://127.0.0.1/proxy",
        "rerun+http://h:1/x",
    ):
        out = run_spawn(tmp_path, "--n", "3", "--connect-viewer", url, timeout=60)
        assert out.returncode == 2 and "takes a viewer's URL with its port" in out.stderr, url
    out = run_spawn(tmp_path, "--n", "3", "--connect-viewer", "--no-record", timeout=60)
    assert out.returncode == 2 and "--connect-viewer streams the recording" in out.stderr
    rec = [sys.executable, "-m", "recorder", "--run-id", "p", "--connect-viewer", nobody]
    res = subprocess.run(
        [*rec, "--record-dir", str(tmp_path)], cwd=ROOT, env=env(), capture_output=True,
        text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2 and f"no Rerun viewer answers at {nobody}" in res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    assert not list(tmp_path.glob("*.log")) and not list(tmp_path.glob("*.rrd"))

    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    seen = tmp_path / "seen" / "viewer.rrd"
    seen.parent.mkdir()
    with open_viewer(seen, port) as viewer:
        flags = ("--n", "3", "--steps", "300", "--quiet", "--run-id", "view")
        out = run_spawn(tmp_path, *flags, "--connect-viewer", url, timeout=240)
        assert out.returncode == 0, out.stdout + out.stderr
        file = load(tmp_path / "view.rrd")

        def viewer_has_all() -> Any:  # Rerun's CLI writes what it gets as it comes
            with contextlib.suppress(Exception):
                got = load(seen)
                return got if len(got.k) >= len(file.k) else None

        got = wait_for(viewer_has_all, 30, "the viewer to have every step")
    assert viewer.returncode is not None, viewer.said
    assert f"streaming to the viewer at {url}" in out.stderr, out.stderr
    assert got.k[0] == 0 and len(got.k) == len(file.k) == 301, (got.k, file.k)
    assert np.array_equal(got.x, file.x) and np.array_equal(got.v, file.v)
    assert got.config == file.config


def test_a_live_stream_port_in_use_is_refused_before_anything_starts(tmp_path: Path) -> None:
    """The port of ``--serve`` taken (a Rerun viewer listens on 9876 itself): spawn and the
    recorder say so and exit 2 before starting anything.  Rerun's server would only fail in
    its own thread: the recorder stopped at its first flush and the world waited for it."""
    import socket

    with socket.socket() as taken:
        taken.bind(("0.0.0.0", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        out = run_spawn(tmp_path, "--n", "3", "--serve", "--grpc-port", port, timeout=60)
        assert out.returncode == 2, out.stdout + out.stderr
        assert f"cannot listen on 127.0.0.1:{port} (Address already in use)" in out.stderr
        assert "--grpc-port" in out.stderr and not list(tmp_path.glob("*.log"))
        rec = [sys.executable, "-m", "recorder", "--run-id", "p", "--serve", "--grpc-port", port]
        res = subprocess.run(
            [*rec, "--record-dir", str(tmp_path)], cwd=ROOT, env=env(), capture_output=True,
            text=True, timeout=60,
        )  # fmt: skip
    assert res.returncode == 2, res.stdout + res.stderr
    assert "cannot listen on 127.0.0.1" in res.stderr and "Traceback" not in res.stderr
    assert not list(tmp_path.glob("*.rrd"))


def spawn_losing(
    tmp_path: Path,
    flags: tuple[str, ...],
    role: str,
    ready: Callable[[], bool],
    what: str,
    timeout: float = 30,
) -> tuple[int, str, set[int]]:
    """spawn FLAGS, and once ``ready()``, kill -9 the one ``python -m ROLE`` process it
    started: spawn's exit code (within ``timeout`` s), its output, and every process it had
    started."""
    with spawn_running(tmp_path, *flags) as spawn:
        wait_for(ready, 60, what)
        kids = descendants(spawn.pid)
        found = [k for k in kids if f"-m\0{role}\0".encode() in cmdline(k)]
        assert len(found) == 1, kids
        os.kill(found[0], signal.SIGKILL)
        out, _ = spawn.communicate(timeout=timeout)
    return spawn.returncode, out.decode(errors="replace"), kids


def test_spawn_stops_when_its_recorder_exits_early(tmp_path: Path) -> None:
    """A recorder gone before the run's end (kill -9 here) ends spawn at once, with exit code
    1 and why, and every process it started gone: the world would run on unrecorded (or
    wait for the recorder, with --wait-recorder, for its --start-timeout of 120 s and then
    run unrecorded, had it died before step 0)."""
    flags = ("--n", "3", "--duration", "600", "--realtime", "--quiet", "--run-id", "norec")
    log = tmp_path / "norec.log"
    code, text, kids = spawn_losing(
        tmp_path, flags, "recorder",
        lambda: log.is_file() and "recording run norec" in log.read_text(), "the recorder",
    )  # fmt: skip
    assert code == 1, text
    assert f"spawn: the recorder exited early; see {log}" in text, text
    wait_for(lambda: not any(alive(k) for k in kids), 10, "every process spawn started to go")


def test_a_world_killed_mid_run_leaves_a_whole_recording_and_says_where_its_trace_is(
    tmp_path: Path,
) -> None:
    """kill -9 of the world: spawn said only "the world exited early" and exit 1, though the
    recorder held the steps the world had sent and the trace's part file could be written.  It
    now closes the recording (whole, its steps from 0 on), prints the table of the steps seen
    with the recording's path, and names the part file and the command that writes it."""
    from recorder.readback import load

    trace = tmp_path / "t.npz"
    flags = ("--n", "3", "--duration", "600", "--realtime", "--quiet", "--run-id", "noworld")
    log = tmp_path / "noworld.log"
    part = tmp_path / "t.npz.part"
    code, text, kids = spawn_losing(
        tmp_path, (*flags, "--trace", str(trace)), "world",
        lambda: part.is_file() and part.stat().st_size > 0, "the trace's first part",
    )  # fmt: skip
    assert code == 1, text
    assert f"spawn: the world exited early; see {log}" in text, text
    assert f"recording: {tmp_path / 'noworld.rrd'}" in text.splitlines(), text  # its summary came
    assert f"{part}: python -m world.trace {part} writes it" in text, text
    rec = load(tmp_path / "noworld.rrd")
    assert not rec.truncated and len(rec.k) > 0
    assert np.array_equal(rec.k, np.arange(len(rec.k)))
    wait_for(lambda: not any(alive(k) for k in kids), 10, "every process spawn started to go")


def test_a_world_killed_before_step_0_names_no_steps_and_no_earlier_trace(tmp_path: Path) -> None:
    """The same before the run starts: the recording has no step, and a part file an earlier
    run left at the trace's path is not this run's (the world opens its own at step 0)."""
    trace = tmp_path / "t.npz"
    stale = tmp_path / "t.npz.part"
    stale.write_text("an earlier run's")
    os.utime(stale, (time.time() - 3600, time.time() - 3600))
    flags = ("--n", "3", "--no-agents", "--quiet", "--run-id", "early", "--trace", str(trace))
    log = tmp_path / "early.log"
    code, text, kids = spawn_losing(
        tmp_path, flags, "world",
        lambda: log.is_file() and "recording run early" in log.read_text(), "the recorder", 60,
    )  # fmt: skip
    assert code == 1, text
    assert f"recording: {tmp_path / 'early.rrd'} (no step in it)" in text.splitlines(), text
    assert "world.trace" not in text, text
    wait_for(lambda: not any(alive(k) for k in kids), 10, "every process spawn started to go")


def test_the_tables_adversaries_row_stays_one_short_line() -> None:
    spawn = tool("spawn")
    assert spawn.id_ranges([5]) == "id 5" and spawn.id_ranges([5, 6]) == "ids 5, 6"
    assert spawn.id_ranges([1, 2, 3, 7, 9, 10, 11, 12]) == "ids 1-3, 7, 9-12"
    assert spawn.id_ranges(list(range(3500, 5000))) == "ids 3500-4999"  # not 1,500 ids


@pytest.mark.parametrize("engine", ["reference", "batch"])
def test_an_in_process_run_shows_its_progress_unless_quiet(tmp_path: Path, engine: str) -> None:
    """The batch engine's progress line, and the reference engine's (it showed none)."""
    flags = ("--in-process", "--engine", engine, "--no-record", "--steps", "60")
    out = run_spawn(tmp_path, *flags, timeout=120)
    assert out.returncode == 0, out.stderr
    assert re.search(r"^step 60/60  [\d,]+ steps/s", out.stderr, re.M), out.stderr
    quiet = run_spawn(tmp_path, *flags, "--quiet", timeout=120)
    assert quiet.returncode == 0 and "step " not in quiet.stderr, quiet.stderr


def test_spawn_runs_a_whole_run_and_prints_the_table(tmp_path: Path) -> None:
    flags = ("--n", "7", "--steps", "300", "--run-id", "whole", "--adversaries", "2")
    out = run_spawn(tmp_path, *flags, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    for label in ("settled time", "edges", "components", "violations", "wall time"):
        assert label in out.stdout
    assert re.search(r"^adversaries +2 close \(ids 5, 6\)$", out.stdout, re.M), out.stdout
    assert f"recording: {tmp_path / 'whole.rrd'}" in out.stdout
    assert (tmp_path / "whole.rrd").stat().st_size > 0


def test_realtime_steps_on_the_wall_clock_and_reports_command_age(tmp_path: Path) -> None:
    steps = 150  # 3 s of simulated time at ts = 0.02 s
    out = run_spawn(
        tmp_path,
        "--n",
        "7",
        "--steps",
        str(steps),
        "--realtime",
        "--no-record",
        "--run-id",
        "rt",
        timeout=120,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    # the table is "label  value" lines: label and value two or more spaces apart
    pairs = [re.split(r"\s{2,}", line.strip(), maxsplit=1) for line in out.stdout.splitlines()]
    table = {p[0]: p[1] for p in pairs if len(p) == 2}
    wall = float(table["wall time"].split()[0])
    assert wall >= 0.9 * steps * 0.02  # it waited for the clock, not for the agents
    assert "command age median" in table and "command age p99" in table
    assert float(table["command age median"].split()[0]) <= 1.0  # steps


def test_floor_tool_measures_echo_round_trips_and_leaves_no_process(tmp_path: Path) -> None:
    cmd = [sys.executable, str(ROOT / "tools" / "floor.py"), "--n", "3", "--rounds", "200"]
    p = subprocess.Popen(
        cmd, cwd=tmp_path, env=env(), stdout=subprocess.PIPE, text=True, start_new_session=True
    )
    kids: set[int] = set()
    try:
        wait_for(lambda: len(descendants(p.pid)) >= 4 or p.poll() is not None, 30, "children")
        kids = descendants(p.pid)  # the router and the three echo processes
        out, _ = p.communicate(timeout=60)
        assert p.returncode == 0
        assert len(kids) >= 4
        wait_for(lambda: not any(alive(k) for k in kids), 5, "the children to be gone")
    finally:  # on a failure: the tool and whatever it left
        kill_all(p, kids, tmp_path)
    word, rate = out.split()
    assert word == "rounds/s" and float(rate) > 0


def test_agents_without_scenario_flags_fly_the_run_bit_for_bit(procs: Procs, router: str) -> None:
    """The join reply gives each agent everything it runs with (docs/protocol.md, 5): four
    agents started with no scenario flag at all, three with the world's, two of them erratic
    adversaries, make the in-process run bit for bit; an agent whose flags disagree exits."""
    steps = 300
    scen = ("--seed", "3", "--adversaries", "2", "--adversary-kind", "erratic")
    trace = procs.tmp / "noflags.npz"
    w = procs.start(
        "world",
        world_args("noflags", router, "--steps", str(steps), "--trace", str(trace), *scen),
    )
    # (an id the run does not need: a refused process's claim holds its id for JOIN_GRACE)
    wrong = procs.start("wrong agent", agent_args("noflags", router, 9, "--seed", "4"))
    assert wrong.wait(60) == 2  # refused, as the recorder is in this case
    assert "disagree with the world's run for agent 9" in wrong.text()
    assert "d_min" in wrong.text()  # the differences are listed
    agents = [procs.start(f"agent {i}", agent_args("noflags", router, i)) for i in range(4)]
    agents += [
        procs.start(f"agent {i}", agent_args("noflags", router, i, "--steps", str(steps), *scen))
        for i in range(4, N)
    ]
    assert w.wait(120) == 0, w.text()[-3000:]
    for a in agents:
        assert a.wait(10) == 0, a.text()[-2000:]
    sc = scenario.override(
        scenario.load("heterogeneous"),
        {"steps": steps, "seed": 3, "adversaries": {"count": 2, "kind": "erratic"}},
    )
    ref = run(scenario.resolve(sc))
    got = np.load(trace)
    assert np.array_equal(got["x"], ref.x) and np.array_equal(got["v"], ref.v)
    assert np.array_equal(got["pins"], ref.pins)


def test_the_join_reply_carries_each_ids_parameters(procs: Procs, router: str) -> None:
    """What the world sends equals what an agent resolves from the same flags, for every id:
    the scenario's n, late joiners beyond it, roles and an auto id included."""
    import zenoh

    from agent.process import Spec, parse_args
    from protocol.keys import Keys
    from protocol.transport import make_config
    from runconfig import cli

    scen = ["--n", "5", "--seed", "6", "--adversaries", "1", "--adversary-kind", "drift"]
    w = procs.start(
        "world", world_args("params", router, "--expect", "99", "--start-timeout", "60", *scen)
    )
    wait_for(lambda: "agents expected" in w.text() or not w.running(), 30, "the world")
    sc, cfg = cli.resolve_args(parse_args(["--run-id", "params", *scen]))
    keys = Keys("params")
    with zenoh.open(make_config("client", connect=[router])) as session:

        def ask(want: int | None, nonce: str, r: float | None = None) -> dict:
            for reply in session.get(keys.join(want), payload=m.join(want, r, nonce), timeout=5.0):
                if reply.ok is not None:
                    msg = m.decode_join_reply(reply.ok.payload.to_bytes())
                    if msg["nonce"] == nonce:
                        return msg
            raise AssertionError(f"no join reply for {want}")

        for i in [*range(5), 5, 6, 11]:  # ids < n, and late joiners beyond n
            msg = ask(i, f"n{i}")
            assert msg["ok"] and msg["id"] == i
            assert Spec.of_reply(msg) == Spec.of_run(sc, cfg, i), i
        assert Spec.of_reply(ask(4, "n4")).role == "drift"  # the last id is the adversary
        auto = ask(None, "auto")
        assert auto["id"] == 7 and Spec.of_reply(auto) == Spec.of_run(sc, cfg, 7)
        ranged = Spec.of_reply(ask(8, "r8", 9.5))  # an agent's own range is the one sensed
        assert ranged.params.r == 9.5
        assert ranged.params.d_min == Spec.of_run(sc, cfg, 8).params.d_min


def test_a_recorder_given_another_scenario_refuses_the_run(procs: Procs, router: str) -> None:
    """The world's ``lifecycle/start`` carries the run's configuration: a recorder whose own
    flags resolve another one (here the homogeneous scenario's 30 agents for the world's
    heterogeneous 7) would have written a file of 30 agents, with the wrong bounds and
    violations, without a word.  It says how they differ, records nothing and exits 2."""
    out = procs.tmp / "other.rrd"
    rec = procs.start(
        "recorder",
        ["-m", "recorder", "--run-id", "other", "--connect", router, "--out", str(out),
         "--scenario", "homogeneous"],
    )  # fmt: skip
    wait_for(lambda: "recording run other" in rec.text() or not rec.running(), 60, "recorder")
    w, agents, _ = start_flock(procs, router, "other", 100, range(N), ("--wait-recorder",))
    assert rec.wait(60) == 2, rec.text()[-2000:]
    text = rec.text()
    assert "scenario flags disagree with the world's run" in text, text[-2000:]
    assert "n: 30 here, 7 in the world's" in text and "name: 'homogeneous' here" in text, text
    assert "Traceback" not in text, text[-2000:]
    assert not out.exists()
    assert w.wait(60) == 0, w.text()[-2000:]  # the run itself goes on, unrecorded


def test_a_run_id_used_again_gets_its_own_log_and_recording(tmp_path: Path) -> None:
    """The recording of a second run with the same id went to ``<id>-2.rrd`` but its log was
    appended to the first run's ``<id>.log``: both now take the next free name."""
    flags = ("--n", "3", "--steps", "20", "--run-id", "dup", "--quiet")
    for _ in range(2):
        out = run_spawn(tmp_path, *flags, timeout=120)
        assert out.returncode == 0, out.stdout + out.stderr
    assert f"recording: {tmp_path / 'dup-2.rrd'}" in out.stdout, out.stdout
    assert f"log {tmp_path / 'dup-2.log'}" in out.stdout + out.stderr, out.stdout + out.stderr
    first, second = (tmp_path / "dup.log").read_text(), (tmp_path / "dup-2.log").read_text()
    assert first.count("router ready") == second.count("router ready") == 1
    assert "dup-2.rrd" in second and "dup-2.rrd" not in first
