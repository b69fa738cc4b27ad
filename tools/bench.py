#!/usr/bin/env python
"""Benchmarks: in-process and multi-process steps per second, with the issues' targets.

Each benchmark is a function returning rows; add one to BENCHMARKS to get a new table section.
``--only NAME`` runs one benchmark, ``--quick`` runs fewer steps and repeats (a smoke test).
``soak`` (30 agents, 10 minutes of realtime) runs only with ``--only soak``, ``memory`` (30
agents, 30,000 lockstep steps, recorded: RSS of every process at 20 %, 50 % and 90 % of the
run) only with ``--only memory``, ``profile`` (where a lockstep step's CPU goes, by process
and by part of an agent's step: ``tools/cpu_share.py``) only with ``--only profile``;
``--large`` adds n = 1,000 to the lockstep benchmark (and n = 300 to the profile).
"""

from __future__ import annotations

import math
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from engine.runner import run  # noqa: E402
from protocol.interrupt import exit_with  # noqa: E402
from protocol.parser import Parser  # noqa: E402
from runconfig import scenario  # noqa: E402
from runconfig.run import RunConfig  # noqa: E402
from tools.cpu_share import descendants, spawn_table, tied  # noqa: E402


@dataclass
class Row:
    """One line of the table: what was measured, the figure, and its target (None: no target)."""

    bench: str
    case: str
    steps: int
    value: float  # steps per second
    target: float | None = None
    at_most: bool = False  # the target is a ceiling (missed steps, growth), not a floor

    @property
    def mark(self) -> str:
        if self.target is None:
            return "-"
        ok = self.value <= self.target if self.at_most else self.value >= self.target
        return "pass" if ok else "FAIL"

    @property
    def target_text(self) -> str:
        if self.target is None:
            return "-"
        return f"{'<=' if self.at_most else '>='} {_num(self.target)}"


@dataclass(frozen=True)
class Options:
    quick: bool = False
    repeats: int = 3
    large: bool = False  # lockstep at n = 1,000 too
    minutes: float | None = None  # the soak's length (default 10, a minute with --quick)


def config_for(name: str, n: int, steps: int, seed: int = 0) -> RunConfig:
    """Scenario ``name`` resolved with n agents and a fixed number of steps.

    The spread grows as sqrt(n / n_scenario) so the initial density (and so the number of
    neighbours per agent) stays the scenario's; 100 agents do not fit in the 20 m box of n = 7.
    """
    base = scenario.load(name)
    spread = base.spread * math.sqrt(n / base.n) if n > base.n else base.spread
    sc = scenario.override(base, {"n": n, "steps": steps, "seed": seed, "spread": spread})
    return scenario.resolve(sc)


def best_rate(config: RunConfig, repeats: int) -> float:
    """Best steps per second over ``repeats`` in-process runs (record=False: metrics only)."""
    best = 0.0
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        run(config, record=False)
        wall = time.perf_counter() - t0
        best = max(best, config.steps / wall)
    return best


def bench_in_process(opts: Options) -> list[Row]:
    """The issue's figure: steps/s of engine.runner.run, heterogeneous draws, n = 7, 30, 100."""
    # (n, steps, target): targets from the issue, for this 2-core machine
    cases = [(7, 1000, 2000.0), (30, 1000, 500.0), (100, 300, None)]
    rows = []
    for n, steps, target in cases:
        if opts.quick:
            steps = max(20, steps // 10)
        cfg = config_for("heterogeneous", n, steps)
        case = f"n={n} (spread {cfg.spread:.0f} m)"
        rows.append(Row("in-process", case, steps, best_rate(cfg, opts.repeats), target))
    return rows


def spawn_rate(config: RunConfig, record: bool, extra: list[str] | None = None) -> float:
    """Lockstep steps/s of one multi-process run (``tools/spawn.py``), as the world measured it.

    The world's own clock, after its warm-up steps (``steps/s after warm-up``: from step 20
    on, as ``tools/floor.py`` times its rounds after 20), so neither process start-up nor the
    agents' first beacons are counted.
    """
    return spawn_run(config, record, extra)[0]


def spawn_run(
    config: RunConfig, record: bool, extra: list[str] | None = None
) -> tuple[float, float, int, int]:
    """(steps/s after warm-up, missed agent-steps, agents dropped or lost, the recorder's
    messages dropped and states missing) of one multi-process run, from spawn's table.  A
    run that lost an agent ran fewer agents than its label says, and a recorder that dropped
    messages did less work: the callers report both (target 0)."""
    import os
    import subprocess
    import tempfile

    spawn = Path(__file__).resolve().parent / "spawn.py"
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            str(spawn),
            "--scenario",
            "heterogeneous",
            "--n",
            str(config.n),
            "--steps",
            str(config.steps),
            "--spread",
            repr(config.spread),
            "--quiet",
            "--record-dir",
            tmp,
            "--run-id",
            f"bench-{config.n}-{os.getpid()}",
        ]
        if not record:
            cmd.append("--no-record")
        out = subprocess.run(
            cmd + (extra or []), capture_output=True, text=True, timeout=900, preexec_fn=tied
        )
    if out.returncode != 0:
        raise RuntimeError(f"spawn failed ({out.returncode}):\n{out.stdout}\n{out.stderr}")
    vals = spawn_table(out.stdout)
    rate = vals.get("steps/s after warm-up", vals.get("steps/s"))
    if rate is None or "missed steps" not in vals:
        raise RuntimeError(f"no steps/s or missed steps in spawn's table:\n{out.stdout}")
    lost = int(vals.get("dropped agents", "0")) + int(vals.get("agents lost", "0"))
    rec_lost = sum(
        int(vals.get(f"recorder: {what}", "0")) for what in ("messages dropped", "states missing")
    )
    return float(rate), float(vals["missed steps"]), lost, rec_lost


def sandwiched(runs: list[float], around: list[float]) -> list[float]:
    """Each run's rate over the mean of the two measured just before and after it
    (``around`` has one more: before the first run, between each two, after the last)."""
    return [r / ((a + b) / 2) for r, a, b in zip(runs, around[:-1], around[1:], strict=True)]


def floor_rate(n: int, rounds: int) -> float:
    """Rounds/s of ``tools/floor.py`` (n echo processes), in a fresh process each time: a
    process that has opened a Zenoh session cannot fork working Zenoh children any more."""
    import subprocess

    script = Path(__file__).resolve().parent / "floor.py"
    cmd = [sys.executable, str(script), "--n", str(n), "--rounds", str(rounds)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, preexec_fn=tied)
    if out.returncode != 0 or not out.stdout.startswith("rounds/s"):
        raise RuntimeError(f"floor.py failed ({out.returncode}):\n{out.stdout}\n{out.stderr}")
    return float(out.stdout.split()[1])


def bench_lockstep(opts: Options) -> list[Row]:
    """Lockstep steps/s with n agent processes over Zenoh (no recorder), n = 7, 30, 100, 300
    (and 1,000 with --large), and the missed agent-steps of every run (target: none).

    Beside each, alternated with it in the same run, the transport's floor (``tools/floor.py``:
    the same round trips with echo processes that run no law): how much of the time is Zenoh
    and the processes themselves, and how much is the project's Python.  Each lockstep run is
    sandwiched between two floor runs (floor, run, floor, run, ..., floor) and its share is its
    rate over the mean of those two: the machine's speed drifts by 10-15 % between runs, which
    a best run over a best floor would count in.  The share reported is the median.  Target
    (issue 15): lockstep at least 60 % of the floor measured here.
    """
    import statistics

    cases = [(7, 2000), (30, 1000), (100, 300), (300, 200)]
    if opts.large:
        cases.append((1000, 20))
    rows = []
    for n, steps in cases:
        if opts.quick:
            steps = max(20 if n >= 300 else 50, steps // 10)
        cfg = config_for("heterogeneous", n, steps)
        runs, missed, lost = [], 0.0, 0
        repeats = 1 if n >= 300 else max(1, opts.repeats)  # a run at 300 takes minutes
        echo = [floor_rate(n, steps)]
        for _ in range(repeats):
            rate, miss, gone, _ = spawn_run(cfg, record=False)
            runs.append(rate)
            missed += miss
            lost += gone
            echo.append(floor_rate(n, steps))
        shares = sandwiched(runs, echo)
        k = f"median of {repeats}" if repeats > 1 else "1 run"
        rows += [
            Row("lockstep", f"n={n} agent processes, after warm-up ({k})", steps,
                statistics.median(runs), None),
            Row("lockstep", f"n={n} echo floor (median of {repeats + 1})", steps,
                statistics.median(echo), None),
            SoakRow("lockstep", f"n={n} lockstep / floor, {k} sandwiched", steps,
                    100 * statistics.median(shares), 60.0, False, "%"),
            SoakRow("lockstep", f"n={n} missed agent-steps ({repeats} runs)", steps, missed,
                    0.0, True, ""),
            SoakRow("lockstep", f"n={n} agents dropped or lost ({repeats} runs)", steps, lost,
                    0.0, True, ""),
        ]  # fmt: skip
    return rows


def bench_recording(opts: Options) -> list[Row]:
    """The recorder's cost: lockstep n = 7 and n = 100 with and without it.

    Each recorded run is sandwiched between two unrecorded ones (``repeats`` recorded runs,
    one more unrecorded), and its share is its rate over the mean of its two neighbours: the
    machine's speed drifts by 10-15 % between runs, which a best-of over separate runs takes
    for the recorder's cost.  The share reported is the median of those.
    Targets (issue 15): at least 0.85 (n = 7) and 0.8 (n = 100).
    """
    import statistics

    rows: list[Row] = []
    for n, steps, ratio in ((7, 2000, 0.85), (100, 300, 0.8)):
        if opts.quick:
            steps = max(50, steps // 10)
        cfg = config_for("heterogeneous", n, steps)
        k = max(1, opts.repeats)
        plain, recorded, rec_lost = [spawn_rate(cfg, record=False)], [], 0
        for _ in range(k):
            rate, _, _, lost = spawn_run(cfg, record=True)
            recorded.append(rate)
            rec_lost += lost
            plain.append(spawn_rate(cfg, record=False))
        shares = sandwiched(recorded, plain)
        rows += [
            Row("recording", f"n={n}, no recorder (median of {k + 1})", steps,
                statistics.median(plain), None),
            Row("recording", f"n={n}, recorded (median of {k})", steps,
                statistics.median(recorded), None),
            SoakRow("recording", f"n={n}, recorded / unrecorded, median of {k} sandwiched",
                    steps, 100 * statistics.median(shares), 100 * ratio, False, "%"),
            SoakRow("recording", f"n={n}, recorder messages dropped or states missing ({k} runs)",
                    steps, rec_lost, 0.0, True, ""),
        ]  # fmt: skip
    return rows


def rss_kib(pid: int) -> int | None:
    """Resident set size of a process, KiB, from /proc (None when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def run_processes(root_pid: int) -> dict[str, list[int]]:
    """The processes of a spawn run by role, from /proc: router, world, recorder, agents, and
    spawn itself (``root_pid``: it runs as long as they do)."""
    roles: dict[str, list[int]] = {"router": [], "world": [], "recorder": [], "agent": []}
    roles["spawn"] = [root_pid]
    role = {"protocol.router": "router", "world": "world", "recorder": "recorder"}
    for c in descendants(root_pid)[1:]:  # (the first is root_pid)
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [w.decode(errors="replace") for w in cmd]
        if "-m" in words and words.index("-m") + 1 < len(words):
            mod = words[words.index("-m") + 1]
            if mod in role:
                roles[role[mod]].append(c)
        else:  # forked from spawn: an agent
            roles["agent"].append(c)
    return roles


@dataclass
class SoakRow(Row):
    """A soak figure: ``value`` in ``unit`` (no steps/s)."""

    unit: str = ""


@dataclass
class SoakRun:
    """What a soak run left: RSS by role at the start, the middle and the end (KiB), spawn's
    table, the run's log, and its steps."""

    start: dict[str, list[int]]
    mid: dict[str, list[int]]
    end: dict[str, list[int]]
    table: dict[str, str]
    log: str
    steps: int
    ts: float


def soak_run(n: int, seconds: float, settle: float) -> SoakRun:
    """``n`` agents in realtime for ``seconds`` of wall time via spawn.py, sampling every
    process's RSS once the run has gone ``settle`` s (start), at half of it (middle) and until
    5 s before its end."""
    import os
    import subprocess
    import tempfile

    cfg = config_for("heterogeneous", n, 1)
    steps = int(round(seconds / cfg.world.ts))
    spawn = Path(__file__).resolve().parent / "spawn.py"
    with tempfile.TemporaryDirectory() as tmp:
        run_id = f"soak-{n}-{os.getpid()}"
        cmd = [sys.executable, str(spawn), "--scenario", "heterogeneous", "--n", str(n),
               "--steps", str(steps), "--spread", repr(cfg.spread), "--realtime", "--quiet",
               "--record-dir", tmp, "--run-id", run_id]  # fmt: skip
        out_path = Path(tmp) / "spawn.out"
        with out_path.open("w") as out:
            proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, preexec_fn=tied)
        log = Path(tmp) / f"{run_id}.log"
        try:
            start, mid, end = _sample_rss(proc, log, n, seconds, settle)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        text = out_path.read_text()
        log_text = log.read_text(errors="replace") if log.exists() else ""
    if proc.returncode != 0:
        raise RuntimeError(f"spawn failed ({proc.returncode}):\n{text}")
    return SoakRun(start, mid, end, spawn_table(text), log_text, steps, cfg.world.ts)


Samples = dict[str, list[int]]  # RSS (KiB) by role, one per process


def _sample_rss(
    proc: Any, log: Path, n: int, seconds: float, settle: float
) -> tuple[Samples, Samples, Samples]:
    """RSS by role at the start, the middle and near the end of the run ``proc`` (spawn.py)
    makes."""
    t0 = time.monotonic()
    start: Samples = {}
    mid: Samples = {}
    end: Samples = {}
    t_start = None
    while proc.poll() is None:
        time.sleep(1.0)
        if t_start is None:
            text = log.read_text(errors="replace") if log.exists() else ""
            if "started (realtime)" in text:  # the recorder saw lifecycle/start
                t_start = time.monotonic()
            continue
        now = time.monotonic() - t_start
        cur = run_processes(proc.pid)
        # a process gone is left out, not counted as 0 KiB (a -100 % growth)
        sample = {r: [k for p in pids if (k := rss_kib(p))] for r, pids in cur.items()}
        if not start and now >= settle and len(cur["agent"]) >= n:
            start = sample
        if start and not mid and now >= seconds / 2:
            mid = sample
        if now < seconds - 5.0 and all(cur[r] for r in ("router", "world", "recorder")):
            end = sample
        if time.monotonic() - t0 > seconds + 300:
            proc.kill()
            raise RuntimeError("the soak run did not end")
    proc.wait()
    return start, mid, end


ROLES = ("router", "world", "recorder", "agent", "spawn")  # the memory rows, one per role
GROWTH_MAX = 5.0  # % RSS growth at most over a run's second half (issue 15: flat after warm-up)


def role_mib(role: str, kib: list[int]) -> float:
    """One figure for a role's processes, MiB: the largest agent, or the sum of the others
    (one process each)."""
    return (max if role == "agent" else sum)(kib) / 1024


def soak(n: int, seconds: float, settle: float = 20.0) -> list[Row]:
    """``n`` agents in realtime for ``seconds`` of wall time: RSS at the start, the middle and
    the end per role and its growth over the second half (target: under 5 %, as the lockstep
    memory benchmark's), missed steps, command age and the recorder's own account."""
    r = soak_run(n, seconds, settle)
    steps, ts = r.steps, r.ts
    case = f"n={n}, {seconds:.0f} s realtime"

    def figure(label: str) -> float:
        val = r.table.get(label, "nan").split()[0]
        return float(val) if val not in ("n/a", "never") else math.nan

    def row(what: str, value: float, unit: str = "") -> Row:
        return SoakRow("soak", f"{case}, {what}", steps, value, None, unit=unit)

    rows: list[Row] = []
    for role in ROLES:
        a, h, b = r.start.get(role, []), r.mid.get(role, []), r.end.get(role, [])
        if not a or not h or not b:  # not sampled (or gone): said, not left out in silence
            rows.append(SoakRow("soak", f"{case}, {role} growth middle -> end (not sampled)",
                                steps, math.nan, GROWTH_MAX, True, "%"))  # fmt: skip
            continue
        a_v, h_v, b_v = role_mib(role, a), role_mib(role, h), role_mib(role, b)
        if role == "agent":  # the largest agent at each point, and the mean
            label = f"RSS agent (max of {len(a)}; mean {sum(a) / len(a) / 1024:.0f}"
            label += f" -> {sum(b) / len(b) / 1024:.0f} MiB)"
        else:
            label = f"RSS {role}"
        rows += [
            row(f"{label}, start", a_v, "MiB"),
            row(f"{label}, middle", h_v, "MiB"),
            row(f"{label}, end", b_v, "MiB"),
            SoakRow(
                "soak",
                f"{case}, {role} growth middle -> end",
                steps,
                100.0 * (b_v - h_v) / h_v,
                GROWTH_MAX,
                True,
                "%",
            ),
        ]
    n_steps = figure("steps")
    missed = figure("missed steps")  # NaN (a FAIL) when the table has none, not 0
    rows += [
        row("steps run", n_steps),
        row(f"steps/s (target {1 / ts:.0f})", figure("steps/s")),
        row("missed agent-steps", missed),
        SoakRow(
            "soak",
            f"{case}, missed per agent-step (target: under 1 %)",
            steps,
            missed / (n * n_steps) if n_steps > 0 else math.nan,
            0.01,
            True,
        ),  # fmt: skip
        row("command age median", figure("command age median"), "steps"),
        row("command age p99", figure("command age p99"), "steps"),
    ]
    # the recorder's own account (its last log line): did it keep up?
    wrote = re.search(
        r"wrote (\d+) steps .*; (\d+) refused, (\d+) dropped \(inbox full\), (\d+) states and "
        r"(\d+) telemetry missing",
        r.log,
    )
    if wrote:
        labels = ("steps written", "messages dropped (inbox full)", "states missing")
        for label, val in zip(
            (*labels, "telemetry missing"), wrote.groups()[:1] + wrote.groups()[2:], strict=True
        ):
            rows.append(row(f"recorder {label}", float(val)))
    return rows


def memory_run(n: int, steps: int) -> dict[int, dict[str, list[int]]]:
    """RSS (KiB) by role of a recorded lockstep run of n agents, at 20 %, 50 % and 90 % of its
    steps (spawn's progress lines, one per tenth when not on a terminal)."""
    import os
    import subprocess
    import tempfile

    cfg = config_for("heterogeneous", n, steps)
    spawn = Path(__file__).resolve().parent / "spawn.py"
    at: dict[int, dict[str, list[int]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, str(spawn), "--scenario", "heterogeneous", "--n", str(n),
               "--steps", str(steps), "--spread", repr(cfg.spread), "--record-dir", tmp,
               "--run-id", f"mem-{n}-{os.getpid()}"]  # fmt: skip
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=tied
        )
        try:
            for line in proc.stderr:  # "[####------] t=..." once per tenth of the run
                got = re.search(r"t=\s*([\d.]+)/([\d.]+) s", line)
                tenth = int(10 * float(got[1]) / float(got[2])) if got else -1
                if tenth in (2, 5, 9) and tenth not in at:
                    cur = run_processes(proc.pid)
                    at[tenth] = {
                        r: [k for p in pids if (k := rss_kib(p))] for r, pids in cur.items()
                    }
            proc.wait(timeout=600)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if proc.returncode != 0:
        raise RuntimeError(f"spawn failed ({proc.returncode})")
    return at


def bench_memory(opts: Options) -> list[Row]:
    """RSS of every process of a recorded lockstep run (n = 30, 30,000 steps; --quick 3,000)
    at 20 %, 50 % and 90 % of it.  Target (issue 15): under 5 % growth from 50 % to 90 %.

    Not run by default (``--only memory``): a few minutes.
    """
    n, steps = 30, 3000 if opts.quick else 30_000
    at = memory_run(n, steps)
    rows: list[Row] = []
    for role in ROLES:
        label = "largest agent" if role == "agent" else role
        if not all(at.get(t, {}).get(role) for t in (2, 5, 9)):  # said, not left out in silence
            rows.append(SoakRow("memory", f"n={n}, {label} growth 50 -> 90 % (not sampled)",
                                steps, math.nan, GROWTH_MAX, True, "%"))  # fmt: skip
            continue
        v = {t: role_mib(role, at[t][role]) for t in (2, 5, 9)}
        for t in (2, 5, 9):
            rows.append(SoakRow("memory", f"n={n}, RSS {label} at {t}0 %", steps, v[t], None,
                                False, "MiB"))  # fmt: skip
        growth = 100.0 * (v[9] - v[5]) / v[5]
        rows.append(SoakRow("memory", f"n={n}, {label} growth 50 -> 90 %", steps, growth,
                            GROWTH_MAX, True, "%"))  # fmt: skip
    return rows


def bench_soak(opts: Options) -> list[Row]:
    """30 agents for 10 minutes in realtime (a minute with --quick, ``--minutes M`` for M):
    memory, misses, ages.

    Not run by default (``--only soak``): it takes the whole ten minutes.
    """
    seconds = 60.0 if opts.quick else 600.0
    if opts.minutes is not None:
        seconds = 60.0 * opts.minutes
    return soak(30, seconds, settle=min(20.0, seconds / 6))


@dataclass
class CeilingRow(SoakRow):
    """A figure that must stay at or below its target (wall time, memory)."""

    @property
    def mark(self) -> str:
        if self.target is None:
            return "-"
        return "pass" if self.value <= self.target else "FAIL"

    @property
    def target_text(self) -> str:
        return "-" if self.target is None else f"<= {self.target:.4g}"


def peak_rss_mib() -> float:
    """This process's peak RSS, MiB: VmHWM, its own since exec (``ru_maxrss`` keeps the
    parent's at the fork of a spawned child: the bench's own process, numba and all)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def batch_case(
    name: str, n: int, steps: int, flocks: int, first_seed: int = 0
) -> tuple[float, float, float]:
    """(steps/s, wall s, peak RSS MiB) of ``engine.batch.run_batch`` over ``flocks`` seeds of
    ``name`` at n agents, unrecorded; run in a fresh process so the peak RSS is its own."""
    from engine.batch import run_batch

    if name == "large":
        sc = scenario.load(name)
        configs = [
            scenario.resolve(scenario.override(sc, {"n": n, "steps": steps, "seed": s}))
            for s in range(first_seed, first_seed + flocks)
        ]
    else:
        seeds = range(first_seed, first_seed + flocks)
        configs = [config_for(name, n, steps, seed=s) for s in seeds]
    run_batch([replace(c, steps=1) for c in configs[:1]], record=False)  # imports, the kernel
    t0 = time.perf_counter()
    run_batch(configs, record=False)
    wall = time.perf_counter() - t0
    rss = peak_rss_mib()
    return steps / wall, wall, rss


def record_case(n: int, steps: int) -> tuple[float, float, float]:
    """(recorded steps/s, MB of recording per 60 s of flight, peak RSS MiB) of ``large`` at n
    agents recorded in-process with the batch engine at the default ``--record-every``
    (world.pairs.default_record_every), ``steps`` steps; the size is scaled from the steps
    recorded to 3,000 (60 s at t_s = 0.02).  Run in a fresh process (its own peak RSS)."""
    import tempfile

    from recorder.inprocess import record_run
    from world.pairs import default_record_every, recorded

    sc = scenario.load("large")
    config = scenario.resolve(scenario.override(sc, {"n": n, "steps": steps, "seed": 0}))
    every = default_record_every(n)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        _, path = record_run(
            config, Path(tmp) / "big.rrd", "big", engine="batch", record=False,
            record_every=every, run_options={"record_every": every},
        )  # fmt: skip
        wall = time.perf_counter() - t0
        size = path.stat().st_size
    kept = sum(recorded(k, steps, every) for k in range(steps + 1))
    per_60s = size / kept * (3000 // every + 1) / 1e6
    rss = peak_rss_mib()
    return steps / wall, per_60s, rss


def _in_child(name: str, n: int, steps: int, flocks: int) -> tuple[float, float, float]:
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(batch_case, (name, n, steps, flocks))


def _in_children(name: str, n: int, steps: int, flocks: int, jobs: int) -> float:
    """Wall time of ``flocks`` seeds split over ``jobs`` fresh processes running at once (as
    trials.py splits a cell over --jobs): the longest part's run, configurations aside."""
    import multiprocessing as mp

    per = -(-flocks // jobs)
    parts = [(name, n, steps, min(per, flocks - a), a) for a in range(0, flocks, per)]
    with mp.get_context("spawn").Pool(len(parts)) as pool:
        pool.apply(batch_case, (name, n, 1, 1))  # start the processes, import everything
        return max(wall for _, wall, _ in pool.starmap(batch_case, parts))


def bench_batch(opts: Options) -> list[Row]:
    """The batched engine (issue 12): one flock of 30 beside the reference, with the default
    (compiled) kernel and the numpy one, 1,000 flocks of 7, n = 10,000 (``large``), and a
    scaling table n = 1,000 ... 100,000 with peak RSS."""
    q = 10 if opts.quick else 1
    cfg = config_for("heterogeneous", 30, 1000 // q)
    rows = [Row("batch", "reference, n=30", cfg.steps, best_rate(cfg, opts.repeats))]
    rate = best_batch(cfg, opts.repeats)  # the default kernel: compiled (engine/compiled.py)
    rows.append(Row("batch", "batch (compiled), n=30", cfg.steps, rate, 10_000))
    rate = best_batch(cfg, opts.repeats, kernel="numpy")
    rows.append(Row("batch", "batch (numpy kernel), n=30", cfg.steps, rate))
    rate, wall, rss = _in_child("heterogeneous", 7, 3000 // q, 1000)
    rows.append(CeilingRow("batch", "1000 flocks n=7, wall", 3000 // q, wall, 10.0 / q, "s"))
    wall = _in_children("heterogeneous", 7, 3000 // q, 1000, 2)
    case = "1000 flocks n=7, 2 processes, wall"
    rows.append(CeilingRow("batch", case, 3000 // q, wall, 10.0 / q, "s"))
    rate, wall, rss = _in_child("large", 10_000, 200 // q, 1)
    rows.append(Row("batch", "large n=10000", 200 // q, rate, 50.0))
    rows.append(CeilingRow("batch", "large n=10000, peak RSS", 200 // q, rss, 2048, "MiB"))
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(1) as pool:
        rate, size, rss = pool.apply(record_case, (10_000, 300 // q))
    case = "large n=10000 recorded (every 10th step)"
    rows.append(Row("batch", case, 300 // q, rate))
    case = "large n=10000 recording, per 60 s (scaled)"
    rows.append(CeilingRow("batch", case, 300 // q, size, 1000, "MB"))
    rows.append(SoakRow("batch", "large n=10000 recorded, peak RSS", 300 // q, rss, None, "MiB"))
    for n in (1_000, 3_000, 10_000, 30_000, 100_000):
        steps = max(3, 30_000 // n) if opts.quick else max(20, 300_000 // n)
        rate, wall, rss = _in_child("large", n, steps, 1)
        rows.append(Row("batch", f"scaling n={n}", steps, rate))
        rows.append(SoakRow("batch", f"scaling n={n}, peak RSS", steps, rss, None, "MiB"))
    return rows


def best_batch(config: RunConfig, repeats: int, kernel: str = "auto") -> float:
    """Best steps per second of the batch engine (one flock, record=False) with ``kernel``;
    after a 2-step run, so that imports and the compiled kernel's load are not counted."""
    from engine.batch import run as batch_run

    batch_run(replace(config, steps=2), record=False, kernel=kernel)
    best = 0.0
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        batch_run(config, record=False, kernel=kernel)
        best = max(best, config.steps / (time.perf_counter() - t0))
    return best


# name -> function(options) -> rows; the lead adds benchmarks here
def bench_profile(opts: Options) -> list[Row]:
    """Where the time of a lockstep step goes (issue 15), by ``tools/cpu_share.py``: CPU per
    step of the router, the world and the agents, an agent's step by part, and the echo
    floor's processes beside it.  On 2 cores the runtime is CPU-bound, so these add up."""
    from tools import cpu_share

    cases = [(7, 2000), (30, 800), (100, 400)] + ([(300, 200)] if opts.large else [])
    rows: list[Row] = []
    for n, steps in cases:
        if opts.quick:
            steps = max(100, steps // 4)
        spread = config_for("heterogeneous", n, steps).spread  # the lockstep rows' density
        ls = cpu_share.lockstep(n, steps, spread)
        fl = cpu_share.floor(n, steps)

        def ms(case: str, val: float, unit: str = "ms", n: int = n, steps: int = steps) -> None:
            rows.append(SoakRow("profile", f"n={n} {case}", steps, val, None, False, unit))

        ms("lockstep wall per step", ls["wall_ms"])
        for role in ("router", "world", "agents"):
            ms(f"lockstep CPU per step: {role}", ls[f"{role}_ms"])
        ms("agent CPU per agent-step", ls["agent_us"], "us")
        for part in (*cpu_share.PARTS, "callback_other"):
            ms(f"  of which {part.replace('_', ' ')}", ls[f"{part}_us"], "us")
        ms("  of which outside the callback (Zenoh)", ls["outside_us"], "us")
        ms("floor wall per round", 1e3 / fl["rounds_per_s"])
        ms("floor CPU per round: driver", fl["driver_ms"])
        ms("floor CPU per round: router", fl["router_ms"])
        ms("floor CPU per echo-round", fl["echo_us"], "us")
    return rows


BENCHMARKS: dict[str, Callable[[Options], list[Row]]] = {
    "in-process": bench_in_process,
    "lockstep": bench_lockstep,
    "recording": bench_recording,
    "soak": bench_soak,
    "batch": bench_batch,
    "memory": bench_memory,
    "profile": bench_profile,
}
OPT_IN = {"soak", "memory", "profile"}  # long benchmarks run only when named with --only


def _value(r: Row) -> str:
    """steps/s for speed rows; a soak row carries its own unit."""
    if isinstance(r, SoakRow):
        if math.isnan(r.value):
            return "n/a"
        text = f"{r.value:.4g}" if abs(r.value) < 10 else f"{r.value:.0f}"
        return f"{text} {r.unit}".strip()
    return f"{r.value:.0f}"


def _num(x: float) -> str:
    return f"{x:.0f}" if abs(x) >= 10 else f"{x:.4g}"


def cpu_times(stat: str = "/proc/stat") -> list[int] | None:
    """The machine's CPU time so far, all cores, by state (``/proc/stat``'s first line: user,
    nice, system, idle, iowait, irq, softirq, steal, ...); None where there is none."""
    try:
        with open(stat) as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    return [int(x) for x in fields[1:9]]


def machine_line(name: str, before: list[int] | None, after: list[int] | None) -> str | None:
    """How busy the machine was between two :func:`cpu_times`: what ran (this benchmark and
    anything else), and what the host's hypervisor gave other guests instead ("steal": time
    these CPUs wanted and did not get).  The figures of this table are comparable only
    between runs with similar shares."""
    if before is None or after is None:
        return None
    d = [a - b for a, b in zip(after, before, strict=True)]
    total = sum(d)
    if total <= 0:
        return None
    idle = d[3] + d[4]  # idle, iowait
    steal = d[7]
    busy = total - idle - steal
    busy_pc, steal_pc = 100 * busy / total, 100 * steal / total
    return f"{name}: CPU {busy_pc:.0f} % busy, {steal_pc:.0f} % stolen by the host"


def table(rows: list[Row]) -> str:
    """Aligned markdown table of the rows."""
    head = ("benchmark", "case", "steps", "value", "target", "")
    body = [
        (
            r.bench,
            r.case,
            str(r.steps),
            _value(r),
            r.target_text,
            r.mark,
        )
        for r in rows
    ]
    widths = [max(len(c[i]) for c in [head, *body]) for i in range(len(head))]
    right = {2, 3, 4}

    def line(cells: tuple[str, ...]) -> str:
        parts = [
            c.rjust(w) if i in right else c.ljust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ]
        return "| " + " | ".join(parts) + " |"

    sep = (
        "|"
        + "|".join(
            ("-" * (w + 1) + ":") if i in right else "-" * (w + 2) for i, w in enumerate(widths)
        )
        + "|"
    )
    return "\n".join([line(head), sep, *(line(b) for b in body)])


def main(argv: list[str] | None = None) -> int:
    parser = Parser(description=__doc__)
    parser.add_argument(
        "--only",
        choices=sorted(BENCHMARKS),
        help="run only this benchmark (default: all but " + ", ".join(sorted(OPT_IN)) + ")",
    )
    parser.add_argument(
        "--quick", action="store_true", help="a tenth of the steps and one repeat (smoke test)"
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="runs of each case (default 3; lockstep at n = 300 and 1,000 runs once): the "
        "in-process and batch rows take the best, lockstep and recording the median of the "
        "shares of runs each sandwiched between two runs of its reference (the floor, the "
        "unrecorded run)",
    )
    parser.add_argument(
        "--large", action="store_true", help="lockstep at n = 1,000 too (profile: n = 300 too)"
    )
    parser.add_argument(
        "--minutes",
        type=float,
        help="the soak's length in minutes (default 10; 1 with --quick): an hour's run is "
        "--only soak --minutes 60",
    )
    args = parser.parse_args(argv)
    if args.minutes is not None:
        if args.only != "soak":
            parser.error("--minutes sets the soak's length: use it with --only soak")
        if not 1.0 <= args.minutes <= 24 * 60 or math.isnan(args.minutes):
            parser.error(f"--minutes must be between 1 and 1440, got {args.minutes}")
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.large and args.only not in (None, "lockstep", "profile"):
        parser.error(f"--large adds cases to lockstep and profile only, not to {args.only}")
    repeats = 1 if args.quick else args.repeats
    opts = Options(quick=args.quick, repeats=repeats, large=args.large, minutes=args.minutes)
    names = [args.only] if args.only else [b for b in BENCHMARKS if b not in OPT_IN]
    rows: list[Row] = []
    load: list[str] = []
    for name in names:
        before = cpu_times()
        rows.extend(BENCHMARKS[name](opts))
        line = machine_line(name, before, cpu_times())
        if line is not None:
            load.append(line)
    print(table(rows))
    if load:
        print("\nThe machine meanwhile (/proc/stat, every core):")
        print("\n".join(f"- {line}" for line in load))
    return 0


if __name__ == "__main__":
    exit_with(main)
