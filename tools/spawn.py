#!/usr/bin/env python
"""Run a flocking scenario.  ``--in-process`` runs every agent and the world in this process."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from protocol.config import ConfigError  # noqa: E402
from world import cli, scenario  # noqa: E402
from world.export import export_arrays, write_npz  # noqa: E402
from world.metrics import settled_time  # noqa: E402
from world.runner import run  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--in-process", action="store_true", help="run without any transport")
    parser.add_argument("--export", metavar="NPZ", help="write the run's arrays to this file")
    cli.add_scenario_args(parser)
    args = parser.parse_args(argv)
    try:
        config = scenario.resolve(cli.scenario_from_args(args))
    except ConfigError as e:
        print(f"spawn: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    res = run(config)
    wall = time.perf_counter() - t0
    settled = settled_time(res.t, res.metric("max_speed"), res.metric("components"))
    print(summary_table(config.name, config.n, res, settled, wall))
    if args.export:
        path = write_npz(
            args.export,
            export_arrays(config, res.t, res.x, res.v, res.pins, res.d, res.dhat, res.extra),
        )
        print(f"export: {path}")
    return 0


def summary_table(name: str, n: int, res, settled: float | None, wall: float) -> str:
    rows = [
        ("scenario", name),
        ("agents", str(n)),
        ("steps", str(len(res.t) - 1)),
        ("settled time", "never" if settled is None else f"{settled:.2f} s"),
        ("edges", f"{res.metric('edges')[-1]:.0f}"),
        ("components", f"{res.metric('components')[-1]:.0f}"),
        ("violations", f"{res.metric('violations')[-1]:.0f}"),
        ("wall time", f"{wall:.2f} s"),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


if __name__ == "__main__":
    sys.exit(main())
