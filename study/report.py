"""Reporting a study: the markdown table, the summary CSV and the figure of the cells."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from runconfig.outputs import write_whole
from study.aggregate import SUMMARY, CellSummary
from study.grid import onoff
from study.results import fmt_cell


def _pm(stat: tuple[float, float, int], fmt: str) -> str:
    m, sd, n = stat
    if n == 0:
        return "-"
    return fmt.format(m) if n == 1 or sd == 0 else f"{fmt.format(m)} ± {fmt.format(sd)}"


def _of(count: int, s: CellSummary) -> str:
    """``count/runs`` of a count over honest agents; "-" for a cell without any."""
    return f"{count}/{s.runs}" if s.honest_runs else "-"


def markdown(summaries: list[CellSummary]) -> str:
    """The summary table: one row per cell, mean ± sample sd over its seeds."""
    head = ["adversaries", "negotiate", "bump", "runs", "settled", "runs with honest violations"]
    head += [h for _, h, _ in SUMMARY] + ["trust", "honest settled"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summaries:
        c = s.cell
        adv = "0" if not c.adversaries else f"{c.adversaries} {c.kind}"
        vals = [adv, onoff(c.negotiate), onoff(c.bump), str(s.runs)]
        vals += [f"{s.settled}/{s.runs}", _of(s.honest_viol_runs, s)]
        vals += [_pm(s.stats[col], fmt) for col, _, fmt in SUMMARY]
        vals += [onoff(c.trust), _of(s.honest_settled, s)]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)


def write_summary_csv(path: Path, summaries: list[CellSummary]) -> None:
    cols = ["kind", "adversaries", "negotiate", "bump", "trust", "runs", "settled"]
    cols += ["honest_settled", "honest_viol_runs"]
    for col, _, _ in SUMMARY:
        cols += [f"{col}_mean", f"{col}_sd", f"{col}_n"]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for s in summaries:
            c = s.cell
            row: list[Any] = [c.kind, c.adversaries, onoff(c.negotiate), onoff(c.bump)]
            row += [onoff(c.trust), s.runs, s.settled]
            # counts over honest agents: empty (as a NaN) for a cell without any
            row += [s.honest_settled, s.honest_viol_runs] if s.honest_runs else ["", ""]
            for col, _, _ in SUMMARY:
                row += [fmt_cell(v) for v in s.stats[col]]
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
    write_whole(path, lambda part: fig.savefig(part, dpi=110, format="png"))  # whole or none
    plt.close(fig)
    return f"plot: {path}"
