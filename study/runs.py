"""Running a study's tasks: one trial in this process or as real processes, many in
parallel, each finished run appended to the results file at once."""

from __future__ import annotations

import functools
import json
import math
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from engine import run_function
from engine.batch import Batch, Pairs, run_batch
from engine.runner import StepState
from protocol.interrupt import die_with_parent
from recorder.inprocess import record_run
from recorder.readback import RecordingError, load
from runconfig.roles import role_array
from runconfig.run import RunConfig
from study.grid import Task, config_key, onoff
from study.honest import HonestTracker, flock_metrics, metrics_from_arrays
from study.results import ResultsFile, read_rows
from world.envmetrics import summarise
from world.export import export_arrays, write_npz

RunFn = Callable[[RunConfig, str | None], dict[str, Any]]
# agent-steps (flocks x n x steps) of one batch of the batch engine at most: about a minute of
# the numpy step of the trust extension (15,000 agent-steps/s, 10 flocks of n = 30 on this
# machine, 2026-12-21), a second compiled (1.1 million a second)
BATCH_AGENT_STEPS = 1_000_000
# the name of a --processes run's recording until it is whole (then renamed to the run's)
PARTIAL = "trial-"


class RunFailed(Exception):
    """A run of the grid failed (its runner raised, or its recording is not whole): the
    message names the run, so trials can stop with one line and keep the rows done."""


def run_inprocess(
    config: RunConfig, record: str | None = None, engine: str = "reference"
) -> dict[str, Any]:
    """One trial in this process (``engine.runner.run``, or the batch engine's ``run`` with
    ``engine="batch"``; every agent by its role).

    ``record``: a path stem; keeps ``STEM.rrd`` (``recorder.inprocess.record_run``) and
    ``STEM.npz`` (the export, with ``role``); the metrics then come from the recorded arrays,
    the same numbers as the live tracker's.
    """
    if record is not None:
        res, _ = record_run(config, record + ".rrd", Path(record).name, record=True, engine=engine)
        out = metrics_from_arrays(
            config, res.t, res.x, res.v, res.pins, res.d, res.dhat, res.extra.get("trust")
        )
        extra = {**res.extra, "role": role_array(config)}
        write_npz(
            record + ".npz",
            export_arrays(config, res.t, res.x, res.v, res.pins, res.d, res.dhat, extra),
        )
        return out
    tracker = HonestTracker(config)

    def on_step(st: StepState) -> None:
        tracker.update(st.t, st.s, st.dist, st.d, st.dhat, st.v, st.w)

    res = run_function(engine)(config, record=False, on_step=on_step)
    return {**flock_metrics(res.t, res.metrics), **tracker.result(), **summarise(res.extra)}


def run_batch_inprocess(configs: list[RunConfig]) -> list[dict[str, Any]]:
    """Many trials (the seeds of one grid cell) as one batch of the batch engine: the
    metrics of :func:`run_inprocess` for each, in order."""
    trackers = [HonestTracker(c) for c in configs]

    def on_step(k: int, b: Batch, pr: Pairs, mets: Any) -> None:
        for f, tracker in enumerate(trackers):
            st = b.flock_state(f, pr, mets)
            tracker.update(st.t, st.s, st.dist, st.d, st.dhat, st.v, st.w)

    results = run_batch(configs, record=False, on_step=on_step)
    return [
        {**flock_metrics(r.t, r.metrics), **tr.result(), **summarise(r.extra)}
        for r, tr in zip(results, trackers, strict=True)
    ]


def run_processes(config: RunConfig, record: str | None = None) -> dict[str, Any]:
    """One trial as real processes: ``tools/spawn.py --config`` (router, world, recorder, one
    process per agent), then the metrics from its recording, read back through the Rerun SDK.

    ``record``: a path stem; keeps ``STEM.rrd`` and ``STEM.npz`` (the export, with ``role``).
    A recording without every step k = 0..K, or not closed cleanly, raises RuntimeError: its
    metrics would be those of part of the run.
    """
    spawn = Path(__file__).resolve().parent.parent / "tools" / "spawn.py"
    with tempfile.TemporaryDirectory(prefix="trial-") as tmp:
        cfg_path = Path(tmp) / "config.json"
        cfg_path.write_text(json.dumps(config.to_dict(), allow_nan=False))
        run_id = f"{PARTIAL}{config_key(config)}-{os.getpid()}"
        rec_dir = Path(record).parent if record else Path(tmp)
        cmd = [sys.executable, str(spawn), "--config", str(cfg_path), "--run-id", run_id,
               "--record-dir", str(rec_dir), "--quiet"]  # fmt: skip
        # spawn stops (and stops every process of the trial) when its pool worker dies
        stop = functools.partial(die_with_parent, signal.SIGTERM)
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600, preexec_fn=stop)
        if out.returncode != 0:
            lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
            raise RuntimeError(
                f"spawn.py failed (exit {out.returncode}): {lines[-1] if lines else 'no message'}"
            )
        path = rec_dir / f"{run_id}.rrd"
        rec = load(path)
        # a recording cut short or missing steps would give metrics of part of the run (a
        # violation count too low, a settled time of steps that are not there)
        want = config.steps + 1
        if rec.truncated or len(rec.k) != want or not np.array_equal(rec.k, np.arange(want)):
            cut = " and is truncated" if rec.truncated else ""
            raise RuntimeError(
                f"its recording has {len(rec.k)} of its {want} steps{cut}"
                + (f" (kept: {path})" if record else "")
            )
        if record:
            path = path.rename(record + ".rrd")
            (rec_dir / f"{run_id}.log").unlink(missing_ok=True)
    n = config.n
    x, v, pins = rec.x[:, :n], rec.v[:, :n], rec.pins[:, :n]
    d, dhat = rec.d[:, :n, :n], rec.dhat[:, :n, :n]
    if record is not None:
        extra = {"role": role_array(config)}
        write_npz(record + ".npz", export_arrays(config, rec.t, x, v, pins, d, dhat, extra))
    trust = None if rec.trust is None else rec.trust[:, :n, :n]  # the trust extension's w_ij
    return metrics_from_arrays(config, rec.t, x, v, pins, d, dhat, trust)


def run_batch_single(config: RunConfig, record: str | None = None) -> dict[str, Any]:
    """:func:`run_inprocess` with the batch engine (one flock: a recorded trial)."""
    return run_inprocess(config, record, engine="batch")


RUNNERS: dict[str, RunFn] = {
    "inprocess": run_inprocess,
    "batch": run_batch_single,
    "processes": run_processes,
}
# each runner's label in results.csv's ``runner`` column (study.results.RUNNER_FLAGS): the
# command line's name (``--engine reference`` is the in-process runner)
LABELS = {"inprocess": "reference", "batch": "batch", "processes": "processes"}
# what a failing run raises (a worker's exception comes back to the parent through the pool)
FAILURES = (RuntimeError, RecordingError, OSError, subprocess.SubprocessError)


def execute(args: tuple[str, Task]) -> dict[str, Any]:
    """Run one task with the named runner and return its CSV row (a pool worker's job)."""
    runner, task = args
    t0 = time.perf_counter()
    try:
        metrics = RUNNERS[runner](task.config, task.record)
    except FAILURES as e:
        raise RunFailed(f"run {task.cell.label}, seed {task.seed} failed: {e}") from None
    return task_row(task, metrics, time.perf_counter() - t0, LABELS[runner])


def execute_batch(tasks: list[Task]) -> list[dict[str, Any]]:
    """Run tasks (one cell's seeds, unrecorded) as one batch; their CSV rows (each row's
    ``wall_s`` is the batch's wall time shared out equally)."""
    t0 = time.perf_counter()
    try:
        metrics = run_batch_inprocess([t.config for t in tasks])
    except FAILURES as e:
        seeds = ",".join(str(t.seed) for t in tasks)
        raise RunFailed(f"runs {tasks[0].cell.label}, seeds {seeds} failed: {e}") from None
    wall = (time.perf_counter() - t0) / len(tasks)
    return [task_row(t, m, wall, "batch") for t, m in zip(tasks, metrics, strict=True)]


def task_row(
    task: Task, metrics: dict[str, Any], wall: float, runner: str = "reference"
) -> dict[str, Any]:
    """The CSV row of one finished task (``runner``: its label, :data:`LABELS`)."""
    cell = task.cell
    row = {
        "key": task.key,
        "scenario": task.config.name,
        "kind": cell.kind,
        "adversaries": cell.adversaries,
        "negotiate": onoff(cell.negotiate),
        "bump": onoff(cell.bump),
        "trust": onoff(cell.trust),
        "seed": task.seed,
        "steps": task.config.steps,
        "runner": runner,
        **metrics,
        "wall_s": wall,
    }
    return row


class Progress:
    """A progress bar on stderr (one line per run when stderr is not a terminal)."""

    def __init__(self, total: int, skipped: int, stream: Any = None) -> None:
        self.total, self.done, self.t0 = total, 0, time.perf_counter()
        self.stream = stream if stream is not None else sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        if skipped:
            print(f"trials: {skipped} run(s) already in the results, skipped", file=self.stream)
        self.show("")

    def show(self, what: str) -> None:
        if not self.total:
            return
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done) if self.done else math.nan
        width = 30
        fill = int(width * self.done / self.total)
        bar = "#" * fill + "." * (width - fill)
        eta_s = "" if math.isnan(eta) else f" eta {eta:4.0f}s"
        line = f"[{bar}] {self.done}/{self.total} {el:4.0f}s{eta_s} {what}"
        if self.tty:
            print("\r" + line[:110].ljust(110), end="", file=self.stream, flush=True)
        elif self.done:
            print(line, file=self.stream, flush=True)

    def step(self, what: str) -> None:
        self.done += 1
        self.show(what)

    def close(self) -> None:
        if self.tty and self.total:
            print(file=self.stream)


@dataclass
class GridResult:
    """What :func:`run_grid` did: runs executed and skipped, this grid's rows (one per run,
    in grid order) and how many valid rows of ``results.csv`` are of other grids."""

    executed: int
    skipped: int
    rows: list[dict[str, str]]
    other: int = 0
    workers: int = 1  # the processes the runs ran in (the pool's, or 1: trials itself)


def run_grid(
    tasks: list[Task],
    out: Path,
    jobs: int = 1,
    runner: str = "inprocess",
    stream: Any = None,
) -> GridResult:
    """Run the tasks not yet in ``out/results.csv``, ``jobs`` at a time; return this grid's rows.

    The caller holds ``out``'s lock (:func:`study.results.lock`, as tools/trials.py does) when
    another process may run a study there.  The rows come back one per key (the first valid
    one) in the tasks' order, whatever order the runs finished in: the summary's means and
    sds are then the same to the last bit however often the grid was resumed."""
    stream = stream if stream is not None else sys.stderr
    results = ResultsFile(out / "results.csv", LABELS[runner])
    todo = [t for t in tasks if t.key not in results.done]
    todo = list({t.key: t for t in todo}.values())
    if results.partial:
        print(
            f"trials: {results.path} ended in a partial row (a run cut while it was written): "
            "removed, that run runs again",
            file=stream,
        )
    if results.bad:
        line, problem = results.bad[0]
        print(
            f"trials: warning: {results.path}: {len(results.bad)} row(s) not as trials.py "
            f"writes them (e.g. line {line}: {problem}), left in the file but not read: a run "
            "without a valid row runs again",
            file=stream,
        )
    progress = Progress(len(todo), len(tasks) - len(todo), stream)
    try:
        if runner == "batch":
            workers = _run_batches(todo, jobs, results, progress)
        else:
            workers = _run_each(runner, todo, jobs, results, progress)
    except KeyboardInterrupt:
        # the recordings of --processes runs cut short (not in results.csv, and under a name
        # no one would look for: their runs run again, recorded again)
        for part in (out / "runs").glob(f"{PARTIAL}*-*.*"):
            if part.suffix in (".rrd", ".log"):
                part.unlink(missing_ok=True)
        raise
    finally:
        progress.close()
        results.close()
    order: dict[str, int] = {}
    for i, t in enumerate(tasks):
        order.setdefault(t.key, i)
    mine: dict[str, dict[str, str]] = {}
    other = 0
    for r in read_rows(out / "results.csv"):
        if r["key"] in order:
            mine.setdefault(r["key"], r)
        else:
            other += 1
    rows = sorted(mine.values(), key=lambda r: order[r["key"]])
    return GridResult(len(todo), len(tasks) - len(todo), rows, other, workers)


def _pool(jobs: int, work: int) -> Any:
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    return ctx.Pool(_workers(jobs, work), initializer=_worker_start, initargs=(os.getpid(),))


def _worker_start(parent: int) -> None:
    """A pool worker leaves Ctrl-C to its parent, which stops the pool (one message, not a
    traceback from every worker), and dies of the pool's SIGTERM (not of a handler its
    parent may have installed before forking it), and of its parent's death: a worker left
    behind by a trials killed with -9 ran its batch on (hours, for the batch engine) for
    nothing, holding the study's lock (inherited with the fork) all the while."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with_parent(signal.SIGTERM)
    if os.getppid() != parent:  # the parent died before the line above: no signal will come
        os._exit(1)


def _workers(jobs: int, items: int) -> int:
    """How many processes :func:`_imap` runs ``items`` in (1: this one)."""
    return 1 if jobs <= 1 or items <= 1 else min(jobs, items)


def _imap(fn: Callable[[Any], Any], items: list[Any], jobs: int) -> Iterator[Any]:
    """``fn`` over ``items``, ``jobs`` in parallel (in this process for one job or item)."""
    if _workers(jobs, len(items)) == 1:
        yield from map(fn, items)
        return
    with _pool(jobs, len(items)) as pool:
        yield from pool.imap_unordered(fn, items)


def _run_each(
    runner: str, todo: list[Task], jobs: int, results: ResultsFile, progress: Progress
) -> int:
    """One task at a time, ``jobs`` in parallel; the processes it ran them in."""
    for row in _imap(execute, [(runner, t) for t in todo], jobs):
        results.append(row)
        progress.step(_what(row))
    return _workers(jobs, len(todo))


def _run_batches(todo: list[Task], jobs: int, results: ResultsFile, progress: Progress) -> int:
    """The unrecorded tasks of each cell (same n, world and steps) as one batch (split in
    up to ``jobs`` batches, so every core works), ``jobs`` batches in parallel; recorded
    tasks one at a time with the batch engine.  The processes it ran them in (the most)."""
    groups: dict[tuple[Any, ...], list[Task]] = {}
    for t in todo:
        if t.record is None:
            c = t.config
            groups.setdefault((t.cell, c.n, c.steps, c.world), []).append(t)
    per = max(1, -(-sum(len(g) for g in groups.values()) // max(jobs, 1)))
    batches = []
    for (_, n, steps, _), g in groups.items():
        # no more than BATCH_AGENT_STEPS a batch: its rows land only when it ends, and a
        # Ctrl-C loses the batches running (all of a study split in `jobs` batches, before)
        size = min(per, max(1, BATCH_AGENT_STEPS // max(1, n * steps)))
        batches += [g[a : a + size] for a in range(0, len(g), size)]
    recorded = [t for t in todo if t.record is not None]
    workers = _run_each("batch", recorded, jobs, results, progress) if recorded else 0
    for rows in _imap(execute_batch, batches, jobs):
        for row in rows:
            results.append(row)
            progress.step(_what(row))
    return max(workers, _workers(jobs, len(batches)))


def _what(row: dict[str, Any]) -> str:
    adv = "honest" if not row["adversaries"] else f"{row['adversaries']} {row['kind']}"
    return f"{adv} neg {row['negotiate']} bump {row['bump']} seed {row['seed']}"
