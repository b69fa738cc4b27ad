"""Aggregating a study's rows: per grid cell, mean and sample standard deviation over seeds."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from study.grid import Cell, onoff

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
    ("obstacle_min", "closest to an obstacle (m)", "{:.2f}"),
    ("collisions_max", "agents inside obstacles (max)", "{:.1f}"),
    ("track_mean", "centroid tracking error, mean (m)", "{:.2f}"),
    ("honest_settled_time", "honest settled time (s)", "{:.1f}"),
    ("honest_speed_end", "honest max speed at end (m/s)", "{:.3f}"),
    ("false_distrust_end", "false distrust at end (pairs)", "{:.1f}"),
    ("false_distrust_max", "false distrust max (pairs)", "{:.1f}"),
    ("distrust_time", "time to distrust every adversary (s)", "{:.1f}"),
)


def num(s: str | None) -> float:
    """A results.csv cell as a float: NaN for an empty cell (how the writer writes NaN)."""
    return math.nan if s in ("", None) else float(s)


def finite(s: str | None) -> bool:
    """Whether a cell holds a finite number (a settled time that is there)."""
    return math.isfinite(num(s))


def mean_sd(vals: Iterable[float]) -> tuple[float, float, int]:
    """(mean, sample standard deviation, count) over the non-NaN values; NaN when none."""
    a = np.array([v for v in vals if not math.isnan(v)], dtype=float)
    if a.size == 0:
        return math.nan, math.nan, 0
    sd = float(a.std(ddof=1)) if a.size > 1 else 0.0
    return float(a.mean()), sd, int(a.size)


def _seed_order(r: dict[str, str]) -> tuple[int, str, str]:
    """A row's place in its cell: by seed (a non-negative integer: by its number of digits,
    then its digits), then by key (one per run, whatever the file's order)."""
    seed = r.get("seed") or ""
    return len(seed), seed, r.get("key") or ""


@dataclass
class CellSummary:
    cell: Cell
    runs: int
    settled: int
    honest_viol_runs: int  # runs with at least one honest bound violation
    stats: dict[str, tuple[float, float, int]]
    honest_settled: int = 0  # runs whose honest agents settled (study/honest.py)
    honest_runs: int = 0  # runs with honest agents (an honest_viol value): none, "-"


def aggregate(rows: list[dict[str, str]], cells: list[Cell]) -> list[CellSummary]:
    """Per cell, in grid order: runs, settled runs, runs with honest violations, mean/sd/count.

    A cell's rows are taken in seed order (then key), not in the order given: the order a
    resumed or parallel study wrote them in would otherwise change the sums' last bits."""
    out = []
    for cell in cells:
        mine = sorted(
            (
                r
                for r in rows
                if r["kind"] == cell.kind
                and int(r["adversaries"]) == cell.adversaries
                and r["negotiate"] == onoff(cell.negotiate)
                and r["bump"] == onoff(cell.bump)
                and (r.get("trust") or "off") == onoff(cell.trust)
            ),
            key=_seed_order,
        )
        stats = {col: mean_sd(num(r[col]) for r in mine) for col, _, _ in SUMMARY}
        out.append(
            CellSummary(
                cell,
                len(mine),
                sum(1 for r in mine if finite(r.get("settled_time"))),
                sum(1 for r in mine if num(r["honest_viol"]) > 0),
                stats,
                sum(1 for r in mine if finite(r.get("honest_settled_time"))),
                sum(1 for r in mine if finite(r.get("honest_viol"))),
            )
        )
    return out
