"""Issue 15: long runs stay in constant memory.

Every per-step structure of the recorder process (its inbox's assembly of steps, the
summary's figures, :class:`recorder.rrd.RunRecorder`'s buffers) has the same size after 400
steps as after 200: what must grow with time goes to the file.  ``tools/bench.py`` measures
the processes' RSS over long runs.
"""

from __future__ import annotations

import logging
import math
import subprocess
import sys
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from recorder.process import RecorderProcess
from recorder.process import parse_args as recorder_args
from recorder.rrd import RunRecorder
from world.metrics import METRIC_NAMES, RunSummary, settled_time

N = 4
TS = 0.02


def sizes(obj: Any) -> dict[str, int]:
    """The length of every container attribute of ``obj`` (arrays: their size)."""
    out = {}
    for name, val in vars(obj).items():
        if isinstance(val, list | dict | set | deque | tuple):
            out[name] = len(val)
        elif isinstance(val, np.ndarray):
            out[name] = val.size
    return out


def feed(proc: RecorderProcess, k0: int, k1: int) -> None:
    """Steps k0..k1-1 as the wire brings them: a state, then every agent's telemetry."""
    ids = list(range(N))
    for k in range(k0, k1):
        xs = [[float(3 * i) + 0.01 * k, 0.0] for i in ids]
        vel = [[0.01, 0.0] for _ in ids]
        state = {"step": k, "t": k * TS, "ids": ids, "x": xs, "vel": vel, "pins": [k % N]}
        proc.handle("state", {**state, "stats": {}})
        for i in ids:
            nb = [j for j in ids if j != i]
            tel = {"step": k, "id": i, "nb": nb, "d": [10.0] * len(nb), "dhat": [9.0] * len(nb)}
            proc.handle("telemetry", tel)
        proc.write_ready()


def test_no_structure_of_the_recorder_grows_with_the_steps(tmp_path: Path) -> None:
    args = recorder_args(["--run-id", "mem", "--record-dir", str(tmp_path), "--n", str(N)])
    proc = RecorderProcess(args, logging.getLogger("mem"))
    # flushed every 100 steps, never by the clock: the checkpoints below see the same buffers
    proc.rec = RunRecorder(
        proc.config,
        tmp_path / "mem.rrd",
        run_id="mem",
        flush_steps=100,
        flush_seconds=1e9,
        params=proc.params,
    )
    try:
        feed(proc, 0, 200)
        first = (sizes(proc), sizes(proc.rec))
        feed(proc, 200, 400)
        second = (sizes(proc), sizes(proc.rec))
        assert proc.next_k == 400 and proc.rec.steps_logged == 400  # all were written
        summary = proc.summary("done")
    finally:
        proc.rec.close()
    assert first == second, {"after 200": first, "after 400": second}
    assert summary["steps"] == 399 and summary["edges"] is not None


def test_run_summary_equals_the_whole_series() -> None:
    rng = np.random.default_rng(5)
    for case in range(200):
        k = int(rng.integers(1, 60))
        rows = np.zeros((k, len(METRIC_NAMES)))
        speed, comps = METRIC_NAMES.index("max_speed"), METRIC_NAMES.index("components")
        viol = METRIC_NAMES.index("violations")
        rows[:, speed] = rng.choice([0.01, 0.2], size=k, p=[0.8, 0.2])
        rows[:, comps] = rng.choice([1, 2], size=k, p=[0.85, 0.15])
        rows[:, viol] = rng.integers(0, 5, size=k)
        t = np.arange(k) * TS
        acc = RunSummary()
        for row, tk in zip(rows, t, strict=True):
            acc.add(float(tk), tuple(row))
        assert acc.settled == settled_time(t, rows[:, speed], rows[:, comps]), case
        assert acc.violations_max == rows[:, viol].max()
        assert acc.last == tuple(rows[-1]) and acc.steps == k
    empty = RunSummary()
    assert empty.settled is None and math.isnan(empty.metric("edges"))


def _trace_reference(n: int, dim: int, ts: float, steps: list) -> dict[str, np.ndarray]:
    """The arrays the world wrote from its steps kept in memory (before the trace went to
    disk), one column per agent ever in the flock (at least 0..n-1, ascending): the layout
    :class:`world.trace.TraceWriter` must keep."""
    cols = sorted(set(range(n)).union(*[ids for _, ids, _, _, _ in steps]))
    at = {i: c for c, i in enumerate(cols)}
    x = np.full((len(steps), len(cols), dim), np.nan)
    v = np.full((len(steps), len(cols), dim), np.nan)
    pins = np.zeros((len(steps), len(cols)), dtype=bool)
    for row, (_, ids, xs, vs, pn) in enumerate(steps):
        if ids:
            x[row, [at[i] for i in ids]] = xs
            v[row, [at[i] for i in ids]] = vs
        pins[row, [at[i] for i in pn]] = True
    t = np.array([k for k, *_ in steps]) * ts
    return {"t": t, "x": x, "v": v, "pins": pins, "ids": np.array(cols, dtype=np.int64)}


def test_the_world_trace_goes_to_disk_and_keeps_its_layout(tmp_path: Path) -> None:
    """The world's ``--trace``: the steps of a run with joins, departures and pins give the
    arrays the world always wrote, and the writer holds nothing per step in memory."""
    import tracemalloc

    from world.trace import TraceWriter

    rng = np.random.default_rng(3)
    steps = []
    ids = [0, 1, 2]
    for k in range(300):
        if k % 37 == 5:
            ids = sorted(set(ids) | {int(rng.integers(0, 9))})  # a joiner, maybe past n
        if k == 200:
            ids = sorted(set(ids) | {9999})  # one high id: one column more, not 9,990
        if k % 53 == 7 and len(ids) > 1:
            ids = ids[1:]  # a departure
        if k == 250:
            ids = []  # nobody left
        xs, vs = rng.normal(size=(len(ids), 2)), rng.normal(size=(len(ids), 2))
        steps.append((k, list(ids), xs, vs, [i for i in ids if i % 2]))
    tw = TraceWriter(tmp_path / "run", 3, 2, TS)  # np.savez's name: run.npz
    for step in steps:
        tw.add(*step)
    assert tw.close() == tmp_path / "run.npz"
    assert [p.name for p in tmp_path.iterdir()] == ["run.npz"]  # part and maps gone
    got, want = np.load(tmp_path / "run.npz"), _trace_reference(3, 2, TS, steps)
    assert sorted(got.files) == sorted(want)
    for name, arr in want.items():
        assert got[name].dtype == arr.dtype and np.array_equal(got[name], arr, equal_nan=True)
    assert got["ids"][-1] == 9999 and got["x"].shape[1] <= 10

    # 20,000 steps of 30 agents: 19 MB of x and v, none of it held by the writer
    tw = TraceWriter(tmp_path / "long.npz", 30, 2, TS)
    x = rng.normal(size=(30, 2))
    ids30, pins = list(range(30)), [0, 7]
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        for k in range(20_000):
            tw.add(k, ids30, x, x, pins)
        grown = tracemalloc.get_traced_memory()[0] - base
    finally:
        tracemalloc.stop()
    assert grown < 200_000, grown  # the file's buffer; in memory the steps were 36 MB
    tw.close()
    assert np.load(tmp_path / "long.npz")["x"].shape == (20_000, 30, 2)


def test_a_trace_that_could_not_be_written_keeps_its_steps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A full disk at the end removed the part file (every step of the run) and left a
    half-written ``.npz`` where the trace should be; a world killed during its run left a part
    file nothing could read.  Now the part file stays, describes itself, and
    ``python -m world.trace`` writes the trace from it, without a step cut off at its end."""
    from world import trace

    rng = np.random.default_rng(4)
    steps = [
        (k, [0, 1, 5], rng.normal(size=(3, 2)), rng.normal(size=(3, 2)), [1]) for k in range(50)
    ]
    tw = trace.TraceWriter(tmp_path / "run.npz", 3, 2, TS)
    for step in steps:
        tw.add(*step)

    def full_disk(file: Path, **arrays: np.ndarray) -> None:
        Path(file).write_bytes(b"PK\x03\x04 half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(trace.np, "savez", full_disk)
    with pytest.raises(OSError, match="No space"):
        tw.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz.part"]  # nothing half-written
    # and writing it from its part on the same full disk: a failure (1), not bad input (2)
    assert trace.main([str(tmp_path / "run.npz.part")]) == 1
    assert trace.main([str(tmp_path / "none.npz.part")]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz.part"]
    monkeypatch.undo()

    part = tmp_path / "run.npz.part"
    with part.open("ab") as f:  # a world killed while it wrote a step
        f.write(trace._HEAD.pack(50, 3, 1) + b"\0" * 20)
    res = subprocess.run(
        [sys.executable, "-m", "world.trace", str(part)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz"]
    got, want = np.load(tmp_path / "run.npz"), _trace_reference(3, 2, TS, steps)
    for name, arr in want.items():
        assert np.array_equal(got[name], arr, equal_nan=True), name
    bad = tmp_path / "junk.part"
    bad.write_bytes(b"not a trace")
    res = subprocess.run(
        [sys.executable, "-m", "world.trace", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 2 and "not a trace's part file" in res.stderr
    assert bad.exists()
