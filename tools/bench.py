#!/usr/bin/env python
"""Benchmarks: in-process steps per second, with the issue's targets.

Each benchmark is a function returning rows; add one to BENCHMARKS to get a new table section.
``--only NAME`` runs one benchmark, ``--quick`` runs fewer steps and repeats (a smoke test).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from protocol.config import RunConfig  # noqa: E402
from world import scenario  # noqa: E402
from world.runner import run  # noqa: E402


@dataclass
class Row:
    """One line of the table: what was measured, the figure, and its target (None: no target)."""

    bench: str
    case: str
    steps: int
    value: float  # steps per second
    target: float | None = None

    @property
    def mark(self) -> str:
        if self.target is None:
            return "-"
        return "pass" if self.value >= self.target else "FAIL"


@dataclass(frozen=True)
class Options:
    quick: bool = False
    repeats: int = 3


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
    """The issue's figure: steps/s of world.runner.run, heterogeneous draws, n = 7, 30, 100."""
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


# name -> function(options) -> rows; the lead adds benchmarks here
BENCHMARKS: dict[str, Callable[[Options], list[Row]]] = {
    "in-process": bench_in_process,
}


def table(rows: list[Row]) -> str:
    """Aligned markdown table of the rows."""
    head = ("benchmark", "case", "steps", "steps/s", "target", "")
    body = [
        (
            r.bench,
            r.case,
            str(r.steps),
            f"{r.value:.0f}",
            "-" if r.target is None else f">= {r.target:.0f}",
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
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--only", choices=sorted(BENCHMARKS), help="run only this benchmark (default: all)"
    )
    parser.add_argument(
        "--quick", action="store_true", help="a tenth of the steps and one repeat (smoke test)"
    )
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs (default 3)")
    args = parser.parse_args(argv)
    opts = Options(quick=args.quick, repeats=1 if args.quick else args.repeats)
    names = [args.only] if args.only else list(BENCHMARKS)
    rows: list[Row] = []
    for name in names:
        rows.extend(BENCHMARKS[name](opts))
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
