#!/usr/bin/env python
"""Semi-trust trials: a grid of runs over seeds, adversary counts and kinds, and the law's
switches (negotiation on/off, bump V_b on/off), in parallel, resumable, with a summary table.

    python tools/trials.py --seeds 0-9 --adversaries 0,1,2 --kinds close --bump on,off \\
        --scenario heterogeneous --out trials/close

Every run appends one row to ``OUT/results.csv``, keyed by a hash of its resolved configuration
(so a re-run skips finished runs, and a changed flag reruns them); then ``OUT/summary.md`` (mean
+/- sample standard deviation per grid cell), ``OUT/summary.csv`` and ``OUT/cells.png`` are
rewritten from the rows of this grid.  Columns per run (k = 0..K, honest agents H, adversaries A):

- ``settled_time``: world.metrics.settled_time of the whole flock (empty if never).
- ``honest_viol``: number of (k, i in H, j) with agent i's remembered d_ij outside its own
  [d_i,min, d_i,max] (closed interval), summed over steps and pairs: the paper's guarantee is
  that this is 0 with the bump on.  ``honest_excursion``: the largest distance outside, m.
- ``paper_viol_end`` / ``paper_viol_max``: world.metrics ``violations`` (pairs (i, j), j in
  N_i, with d_ji outside [d_i,min, d_i,max]; adversaries included) at K and its maximum.
- ``honest_components``: components of the graph restricted to H, at K.
- ``honest_sep_error``: mean over i in H, j in N_i of |dhat_ji - d_ij| at K, m.
- ``closest_adv``: min over k, i in H, j in A of D_ij, m (empty without adversaries).
- ``centroid_end``: world.metrics ``centroid_dist`` (all agents) at K, m.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import importlib.util
import json
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import world.runner as runner_mod  # noqa: E402
from agent import adversary  # noqa: E402
from protocol.config import ConfigError, RunConfig  # noqa: E402
from world import cli, scenario  # noqa: E402
from world.export import export_arrays, write_npz  # noqa: E402
from world.metrics import METRIC_NAMES, settled_time, step_metrics  # noqa: E402
from world.physics import components, graph, sense  # noqa: E402
from world.runner import StepState, run  # noqa: E402

NONE_KIND = "none"  # the kind label of a cell without adversaries
KEY_COLS = ("key", "scenario", "kind", "adversaries", "negotiate", "bump", "seed", "steps")
METRIC_COLS = (
    "settled_time",
    "honest_viol",
    "honest_excursion",
    "paper_viol_end",
    "paper_viol_max",
    "honest_components",
    "honest_sep_error",
    "closest_adv",
    "centroid_end",
    "wall_s",
)
COLUMNS = KEY_COLS + METRIC_COLS


# ---- the grid -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cell:
    """One grid cell: adversary kind and count, and the honest law's switches."""

    kind: str
    adversaries: int
    negotiate: bool
    bump: bool

    @property
    def label(self) -> str:
        adv = "honest" if not self.adversaries else f"{self.adversaries} {self.kind}"
        return f"{adv}, neg {_onoff(self.negotiate)}, bump {_onoff(self.bump)}"

    @property
    def slug(self) -> str:
        return f"{self.kind}{self.adversaries}-neg{_onoff(self.negotiate)}-bump{_onoff(self.bump)}"


@dataclass(frozen=True)
class Task:
    """One run of the grid: its cell, seed, resolved configuration and key."""

    cell: Cell
    seed: int
    config: RunConfig
    key: str
    record: str | None  # path stem of the kept recording, or None


def _onoff(b: bool) -> str:
    return "on" if b else "off"


def parse_ints(text: str, what: str) -> list[int]:
    """``0-9``, ``0,2,5-7``: a sorted list of distinct non-negative integers."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1)
                a, b = int(lo), int(hi)
                if a > b:
                    raise ValueError
                out.update(range(a, b + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise ConfigError(f"--{what}: cannot read {part!r} (use e.g. 0-9 or 0,2,5)") from None
    if not out or min(out) < 0:
        raise ConfigError(f"--{what}: expected non-negative integers, got {text!r}")
    return sorted(out)


def parse_switch(text: str, what: str) -> list[bool]:
    """``on``, ``off``, ``on,off``: the values of one of the law's switches."""
    vals = []
    for part in text.split(","):
        part = part.strip().lower()
        if part not in ("on", "off"):
            raise ConfigError(f"--{what}: expected on, off or on,off, got {text!r}")
        if (part == "on") not in vals:
            vals.append(part == "on")
    return vals


def parse_kinds(text: str) -> list[str]:
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in adversary.KINDS]
    if bad or not kinds:
        raise ConfigError(f"--kinds: expected some of {', '.join(adversary.KINDS)}, got {text!r}")
    return list(dict.fromkeys(kinds))


def grid(
    kinds: list[str], counts: list[int], negotiate: list[bool], bump: list[bool]
) -> list[Cell]:
    """Every cell, in table order; a count of 0 is one cell (kind ``none``) whatever the kinds."""
    cells: list[Cell] = []
    for neg in negotiate:
        for b in bump:
            for c in counts:
                for k in [NONE_KIND] if c == 0 else kinds:
                    cells.append(Cell(k, c, neg, b))
    return list(dict.fromkeys(cells))


def config_key(config: RunConfig) -> str:
    """A short hash of the whole resolved configuration: the resume key of a run."""
    text = json.dumps(config.to_dict(), sort_keys=True, allow_nan=True)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def build_tasks(
    base: scenario.Scenario,
    cells: list[Cell],
    seeds: list[int],
    kind_params: dict[str, dict[str, float]],
    record_dir: Path | None = None,
) -> list[Task]:
    """Resolve every (cell, seed) into a run (validated; adversaries per agent.adversary.assign)."""
    tasks = []
    for cell in cells:
        sc = scenario.override(base, {"negotiate": cell.negotiate, "bump": cell.bump})
        for seed in seeds:
            config = scenario.resolve(replace(sc, seed=seed))
            if cell.adversaries:
                config = adversary.assign(
                    config, cell.adversaries, cell.kind, kind_params.get(cell.kind)
                )
            rec = str(record_dir / f"{cell.slug}-s{seed}") if record_dir else None
            tasks.append(Task(cell, seed, config, config_key(config), rec))
    return tasks


# ---- per-run metrics ------------------------------------------------------------------------


class HonestTracker:
    """Accumulates the per-run honest metrics over the steps of one run (see the module doc)."""

    def __init__(self, config: RunConfig) -> None:
        self.h = adversary.honest_mask(config)
        self.a = ~self.h
        self.d_min = np.array([a.d_min for a in config.agents])[self.h][:, None]
        self.d_max = np.array([a.d_max for a in config.agents])[self.h][:, None]
        self.viol = 0
        self.excursion = 0.0
        self.closest = math.inf
        self.last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def update(self, s: np.ndarray, dist: np.ndarray, d: np.ndarray, dhat: np.ndarray) -> None:
        """One step's sensing S, distances D and memories d, dhat (NaN where never seen)."""
        dh = d[self.h]
        with np.errstate(invalid="ignore"):
            below = np.where(dh < self.d_min, self.d_min - dh, 0.0)
            above = np.where(dh > self.d_max, dh - self.d_max, 0.0)
        out = np.maximum(below, above)
        bad = out > 0
        if bad.any():
            self.viol += int(bad.sum())
            self.excursion = max(self.excursion, float(out.max()))
        if self.a.any() and self.h.any():
            self.closest = min(self.closest, float(dist[np.ix_(self.h, self.a)].min()))
        self.last = (s, d, dhat)

    def result(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "honest_viol": self.viol,
            "honest_excursion": self.excursion,
            "closest_adv": self.closest if math.isfinite(self.closest) else math.nan,
            "honest_components": math.nan,
            "honest_sep_error": math.nan,
        }
        if self.last is not None and self.h.any():
            s, d, dhat = self.last
            hh = np.ix_(self.h, self.h)
            out["honest_components"] = len(components(graph(s)[hh]))
            err = (dhat - d)[self.h][s[self.h]]
            err = err[~np.isnan(err)]
            out["honest_sep_error"] = float(np.abs(err).mean()) if err.size else math.nan
        return out


def _flock_metrics(t: np.ndarray, mets: np.ndarray) -> dict[str, Any]:
    def col(name: str) -> np.ndarray:
        return mets[:, METRIC_NAMES.index(name)]

    st = settled_time(t, col("max_speed"), col("components"))
    return {
        "settled_time": math.nan if st is None else st,
        "paper_viol_end": int(col("violations")[-1]),
        "paper_viol_max": int(col("violations").max()),
        "centroid_end": float(col("centroid_dist")[-1]),
    }


def metrics_from_arrays(
    config: RunConfig,
    t: np.ndarray,
    x: np.ndarray,
    v: np.ndarray,
    pins: np.ndarray,
    d: np.ndarray,
    dhat: np.ndarray,
) -> dict[str, Any]:
    """The per-run metrics from a run's export arrays (world/export.py), e.g. of a recording.

    The same numbers as the in-process tracker: a multi-process runner can plug in here.
    """
    tracker = HonestTracker(config)
    r = np.array([a.r for a in config.agents])
    d_min = np.array([a.d_min for a in config.agents])
    d_max = np.array([a.d_max for a in config.agents])
    x_r = np.asarray(config.agents[0].x_r, dtype=float)
    mets = np.zeros((len(t), len(METRIC_NAMES)))
    for k in range(len(t)):
        s, dist = sense(x[k], r)
        mets[k] = step_metrics(
            x[k], v[k], s, dist, pins[k], d[k], dhat[k], d_min, d_max, x_r
        ).as_tuple()
        tracker.update(s, dist, d[k], dhat[k])
    return {**_flock_metrics(np.asarray(t), mets), **tracker.result()}


RunFn = Callable[[RunConfig, str | None], dict[str, Any]]


def run_inprocess(config: RunConfig, record: str | None = None) -> dict[str, Any]:
    """One trial in this process (world.runner.run with agent.adversary.make_agents).

    ``record``: a path stem; keeps ``STEM.npz`` (the export, with ``role``) and, when
    recorder/inprocess.py exists, ``STEM.rrd`` from ``recorder.inprocess.record_run`` (then
    the metrics come from the recorded arrays, the same numbers as the live tracker).
    """
    rec = recorder_fn() if record is not None else None
    if rec is not None and record is not None:
        with _adversaries_in_runner():
            res, _ = rec(config, record + ".rrd", Path(record).name, record=True)
        out = metrics_from_arrays(config, res.t, res.x, res.v, res.pins, res.d, res.dhat)
    else:
        tracker = HonestTracker(config)

        def on_step(st: StepState) -> None:
            tracker.update(st.s, st.dist, st.d, st.dhat)

        res = run(
            config,
            record=record is not None,
            on_step=on_step,
            agents=adversary.make_agents(config),
        )
        out = {**_flock_metrics(res.t, res.metrics), **tracker.result()}
    if record is not None:
        extra = {**res.extra, "role": adversary.role_array(config)}
        write_npz(
            record + ".npz",
            export_arrays(config, res.t, res.x, res.v, res.pins, res.d, res.dhat, extra),
        )
    return out


@contextmanager
def _adversaries_in_runner() -> Iterator[None]:
    """Make ``world.runner.run`` build its agents with agent.adversary.make_agents.

    recorder.inprocess.record_run calls ``world.runner.run(config)`` without ``agents``; until
    the runner builds agents by role itself, this keeps a recorded trial's adversaries.
    """
    saved = runner_mod.make_agents
    runner_mod.make_agents = adversary.make_agents
    try:
        yield
    finally:
        runner_mod.make_agents = saved


def recorder_fn() -> Callable[..., Any] | None:
    """``recorder.inprocess.record_run`` if that module exists, else None."""
    if importlib.util.find_spec("recorder.inprocess") is None:
        return None
    from recorder import inprocess  # type: ignore[attr-defined]

    return getattr(inprocess, "record_run", None)


def run_processes(config: RunConfig, record: str | None = None) -> dict[str, Any]:
    """One trial as real processes: ``tools/spawn.py --config`` (router, world, recorder, one
    process per agent), then the metrics from its recording, read back through the Rerun SDK.

    ``record``: a path stem; keeps ``STEM.rrd`` and ``STEM.npz`` (the export, with ``role``).
    """
    import subprocess
    import tempfile

    from recorder.readback import load

    spawn = Path(__file__).resolve().parent / "spawn.py"
    with tempfile.TemporaryDirectory(prefix="trial-") as tmp:
        cfg_path = Path(tmp) / "config.json"
        cfg_path.write_text(json.dumps(config.to_dict(), allow_nan=False))
        run_id = f"trial-{config_key(config)}-{os.getpid()}"
        rec_dir = Path(record).parent if record else Path(tmp)
        cmd = [sys.executable, str(spawn), "--config", str(cfg_path), "--run-id", run_id,
               "--record-dir", str(rec_dir), "--quiet"]  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
        if out.returncode != 0:
            raise RuntimeError(f"spawn.py failed ({out.returncode}): {out.stderr[-2000:]}")
        path = rec_dir / f"{run_id}.rrd"
        rec = load(path)
        if record:
            path = path.rename(record + ".rrd")
            (rec_dir / f"{run_id}.log").unlink(missing_ok=True)
    n = config.n
    x, v, pins = rec.x[:, :n], rec.v[:, :n], rec.pins[:, :n]
    d, dhat = rec.d[:, :n, :n], rec.dhat[:, :n, :n]
    if record is not None:
        extra = {"role": adversary.role_array(config)}
        write_npz(record + ".npz", export_arrays(config, rec.t, x, v, pins, d, dhat, extra))
    return metrics_from_arrays(config, rec.t, x, v, pins, d, dhat)


RUNNERS: dict[str, RunFn] = {"inprocess": run_inprocess, "processes": run_processes}


def execute(args: tuple[str, Task]) -> dict[str, Any]:
    """Run one task with the named runner and return its CSV row (a pool worker's job)."""
    runner, task = args
    t0 = time.perf_counter()
    metrics = RUNNERS[runner](task.config, task.record)
    cell = task.cell
    row = {
        "key": task.key,
        "scenario": task.config.name,
        "kind": cell.kind,
        "adversaries": cell.adversaries,
        "negotiate": _onoff(cell.negotiate),
        "bump": _onoff(cell.bump),
        "seed": task.seed,
        "steps": task.config.steps,
        **metrics,
        "wall_s": time.perf_counter() - t0,
    }
    return row


# ---- results file, resume, progress ---------------------------------------------------------


def read_rows(path: Path) -> list[dict[str, str]]:
    """Rows of a results CSV (empty if it does not exist)."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _fmt_cell(v: Any) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


class ResultsFile:
    """``results.csv``: one row per finished run, appended and flushed as each run ends."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        rows = read_rows(path)
        if rows and tuple(rows[0].keys()) != COLUMNS:
            raise ConfigError(f"{path}: written by another version of trials.py (columns differ)")
        self.done = {r["key"] for r in rows}
        new = not path.is_file() or path.stat().st_size == 0
        self._f = path.open("a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=COLUMNS)
        if new:
            self._w.writeheader()
            self._f.flush()

    def append(self, row: dict[str, Any]) -> None:
        self._w.writerow({k: _fmt_cell(row[k]) for k in COLUMNS})
        self._f.flush()
        self.done.add(row["key"])

    def close(self) -> None:
        self._f.close()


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
    """What :func:`run_grid` did: runs executed and skipped, and this grid's rows."""

    executed: int
    skipped: int
    rows: list[dict[str, str]]


def run_grid(
    tasks: list[Task],
    out: Path,
    jobs: int = 1,
    runner: str = "inprocess",
    stream: Any = None,
) -> GridResult:
    """Run the tasks not yet in ``out/results.csv``, ``jobs`` at a time; return this grid's rows."""
    results = ResultsFile(out / "results.csv")
    todo = [t for t in tasks if t.key not in results.done]
    todo = list({t.key: t for t in todo}.values())
    progress = Progress(len(todo), len(tasks) - len(todo), stream)
    try:
        work = [(runner, t) for t in todo]
        if jobs <= 1 or len(todo) <= 1:
            for w in work:
                row = execute(w)
                results.append(row)
                progress.step(_what(row))
        else:
            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            with ctx.Pool(min(jobs, len(todo))) as pool:
                for row in pool.imap_unordered(execute, work):
                    results.append(row)
                    progress.step(_what(row))
    finally:
        progress.close()
        results.close()
    keys = {t.key for t in tasks}
    rows = [r for r in read_rows(out / "results.csv") if r["key"] in keys]
    rows = list({r["key"]: r for r in rows}.values())
    return GridResult(len(todo), len(tasks) - len(todo), rows)


def _what(row: dict[str, Any]) -> str:
    adv = "honest" if not row["adversaries"] else f"{row['adversaries']} {row['kind']}"
    return f"{adv} neg {row['negotiate']} bump {row['bump']} seed {row['seed']}"


# ---- aggregation ----------------------------------------------------------------------------

# (column, header, format) of the summary, in order
SUMMARY = (
    ("settled_time", "settled time (s)", "{:.1f}"),
    ("honest_viol", "honest bound violations (pair-steps)", "{:.0f}"),
    ("honest_excursion", "max honest excursion (m)", "{:.2f}"),
    ("paper_viol_end", "paper violations at end", "{:.1f}"),
    ("paper_viol_max", "paper violations max", "{:.1f}"),
    ("honest_components", "honest components at end", "{:.1f}"),
    ("honest_sep_error", "honest sep. error at end (m)", "{:.2f}"),
    ("closest_adv", "closest honest-adversary (m)", "{:.2f}"),
    ("centroid_end", "centroid to target at end (m)", "{:.2f}"),
)


def _num(s: str) -> float:
    return math.nan if s in ("", None) else float(s)


def mean_sd(vals: Iterable[float]) -> tuple[float, float, int]:
    """(mean, sample standard deviation, count) over the non-NaN values; NaN when none."""
    a = np.array([v for v in vals if not math.isnan(v)], dtype=float)
    if a.size == 0:
        return math.nan, math.nan, 0
    sd = float(a.std(ddof=1)) if a.size > 1 else 0.0
    return float(a.mean()), sd, int(a.size)


@dataclass
class CellSummary:
    cell: Cell
    runs: int
    settled: int
    honest_viol_runs: int  # runs with at least one honest bound violation
    stats: dict[str, tuple[float, float, int]]


def aggregate(rows: list[dict[str, str]], cells: list[Cell]) -> list[CellSummary]:
    """Per cell, in grid order: runs, settled runs, runs with honest violations, mean/sd/count."""
    out = []
    for cell in cells:
        mine = [
            r
            for r in rows
            if r["kind"] == cell.kind
            and int(r["adversaries"]) == cell.adversaries
            and r["negotiate"] == _onoff(cell.negotiate)
            and r["bump"] == _onoff(cell.bump)
        ]
        stats = {col: mean_sd(_num(r[col]) for r in mine) for col, _, _ in SUMMARY}
        out.append(
            CellSummary(
                cell,
                len(mine),
                sum(1 for r in mine if r["settled_time"] != ""),
                sum(1 for r in mine if _num(r["honest_viol"]) > 0),
                stats,
            )
        )
    return out


def _pm(stat: tuple[float, float, int], fmt: str) -> str:
    m, sd, n = stat
    if n == 0:
        return "-"
    return fmt.format(m) if n == 1 or sd == 0 else f"{fmt.format(m)} ± {fmt.format(sd)}"


def markdown(summaries: list[CellSummary]) -> str:
    """The summary table: one row per cell, mean ± sample sd over its seeds."""
    head = ["adversaries", "negotiate", "bump", "runs", "settled", "runs with honest violations"]
    head += [h for _, h, _ in SUMMARY]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summaries:
        c = s.cell
        adv = "0" if not c.adversaries else f"{c.adversaries} {c.kind}"
        vals = [adv, _onoff(c.negotiate), _onoff(c.bump), str(s.runs)]
        vals += [f"{s.settled}/{s.runs}", f"{s.honest_viol_runs}/{s.runs}"]
        vals += [_pm(s.stats[col], fmt) for col, _, fmt in SUMMARY]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)


def write_summary_csv(path: Path, summaries: list[CellSummary]) -> None:
    cols = ["kind", "adversaries", "negotiate", "bump", "runs", "settled", "honest_viol_runs"]
    for col, _, _ in SUMMARY:
        cols += [f"{col}_mean", f"{col}_sd", f"{col}_n"]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for s in summaries:
            c = s.cell
            row: list[Any] = [c.kind, c.adversaries, _onoff(c.negotiate), _onoff(c.bump)]
            row += [s.runs, s.settled, s.honest_viol_runs]
            for col, _, _ in SUMMARY:
                row += [_fmt_cell(v) for v in s.stats[col]]
            w.writerow(row)


def plot(path: Path, summaries: list[CellSummary]) -> str:
    """One PNG comparing cells; returns a message (written, or why not)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "cells.png skipped: matplotlib is not installed (pip install -e '.[plot]')"
    labels = [s.cell.label for s in summaries]
    ypos = np.arange(len(summaries))
    panels: list[tuple[str, np.ndarray, np.ndarray]] = []
    for col, title in (
        ("honest_viol", "honest bound violations (pair-steps)"),
        ("closest_adv", "closest honest-adversary distance (m)"),
        ("honest_components", "honest components at end"),
    ):
        m = np.array([s.stats[col][0] for s in summaries])
        sd = np.array([s.stats[col][1] for s in summaries])
        panels.append((title, m, sd))
    frac = np.array([s.settled / s.runs if s.runs else np.nan for s in summaries])
    panels.append(("fraction of runs settled", frac, np.zeros_like(frac)))
    colors = ["tab:blue" if s.cell.bump else "tab:red" for s in summaries]
    fig, axes = plt.subplots(
        1, len(panels), figsize=(4 * len(panels) + 3, 0.45 * len(labels) + 2), squeeze=False
    )
    for n, (ax, (title, m, sd)) in enumerate(zip(axes[0], panels, strict=True)):
        ax.barh(ypos, np.nan_to_num(m), xerr=np.nan_to_num(sd), color=colors, alpha=0.8)
        ax.set_title(title, fontsize=9)
        ax.set_yticks(ypos)
        ax.set_yticklabels(labels if n == 0 else [], fontsize=8)
        ax.invert_yaxis()
        ax.grid(axis="x", alpha=0.3)
        if n == 0 and np.nanmax(np.append(m, 0)) > 0:
            ax.set_xscale("symlog", linthresh=1)
    fig.suptitle("semi-trust trials: mean ± sd over seeds (red: bump off)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return f"plot: {path}"


# ---- command line ---------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        conflict_handler="resolve",  # --negotiate / --bump below are grid axes, not scalars
    )
    cli.add_scenario_args(p, adversaries=False)
    g = p.add_argument_group("grid")
    g.add_argument(
        "--seeds", default="0-9", help="seeds, e.g. 0-9 or 0,3,5-7 (default: %(default)s)"
    )
    g.add_argument(
        "--adversaries", default="0,1,2", help="adversary counts, e.g. 0,1,2 (default: %(default)s)"
    )
    g.add_argument(
        "--kinds",
        default="close",
        help=f"adversary kinds, some of {','.join(adversary.KINDS)} (default: %(default)s)",
    )
    g.add_argument(
        "--negotiate", default="on", help="negotiation of d_ij: on, off or on,off (default: on)"
    )
    g.add_argument(
        "--bump",
        default="on,off",
        help="bump V_b (off: V_b = 1): on, off or on,off (default: on,off)",
    )
    r = p.add_argument_group("running")
    r.add_argument("--out", default="trials", help="output folder (default: %(default)s)")
    r.add_argument(
        "--jobs",
        type=int,
        default=None,
        help=f"runs in parallel (default: the machine's cores, {os.cpu_count() or 1}; "
        "1 with --processes)",
    )
    r.add_argument(
        "--processes",
        action="store_true",
        help="run each trial as real processes (tools/spawn.py: world, recorder and one "
        "process per agent over Zenoh); one trial at a time unless --jobs is given",
    )
    r.add_argument(
        "--record",
        action="store_true",
        help="keep each trial's export (OUT/runs/*.npz, with role) and, when recorder/inprocess.py "
        "exists, its recording (*.rrd)",
    )
    adversary.add_cli_args(p, selection=False)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.seed is not None:
            raise ConfigError("--seed: use --seeds for trials (e.g. --seeds 0-9)")
        seeds = parse_ints(args.seeds, "seeds")
        counts = parse_ints(args.adversaries, "adversaries")
        kinds = parse_kinds(args.kinds)
        cells = grid(
            kinds,
            counts,
            parse_switch(args.negotiate, "negotiate"),
            parse_switch(args.bump, "bump"),
        )
        bad = adversary.unused_flags(kinds, args)
        if bad:
            raise ConfigError(f"{', '.join(bad)} apply to none of the kinds {', '.join(kinds)}")
        kparams = {k: adversary.params_from_args(k, args) for k in kinds}
        if args.jobs is None:
            args.jobs = 1 if args.processes else (os.cpu_count() or 1)
        if args.jobs < 1:
            raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
        out = Path(args.out)
        tasks = build_tasks(
            cli.scenario_from_args(args),
            cells,
            seeds,
            kparams,
            out / "runs" if args.record else None,
        )
    except ConfigError as e:
        print(f"trials: {e}", file=sys.stderr)
        return 2
    runner = "processes" if args.processes else "inprocess"
    warned = [(t, w) for t in tasks for w in adversary.bounds_warnings(t.config)[:1]]
    if warned:
        t, w = warned[0]
        print(
            f"trials: warning: in {len(warned)} run(s) an adversary is not out of the honest "
            f"bounds its kind promises, e.g. seed {t.seed}, {t.cell.label}: {w}",
            file=sys.stderr,
        )
    if args.record and recorder_fn() is None:
        print(
            "trials: --record: recorder/inprocess.py (record_run) is not present; keeping only "
            "each trial's export .npz in OUT/runs/",
            file=sys.stderr,
        )
    t0 = time.perf_counter()
    res = run_grid(tasks, out, jobs=args.jobs, runner=runner)
    wall = time.perf_counter() - t0
    summaries = aggregate(res.rows, cells)
    table = markdown(summaries)
    (out / "summary.md").write_text(table + "\n")
    write_summary_csv(out / "summary.csv", summaries)
    msg = plot(out / "cells.png", summaries)
    print(table)
    print(
        f"\n{res.executed} run(s) in {wall:.1f} s on {args.jobs} job(s), {res.skipped} skipped; "
        f"results: {out / 'results.csv'}, table: {out / 'summary.md'}",
        file=sys.stderr,
    )
    print(msg, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
