#!/usr/bin/env python
"""Semi-trust trials: a grid of runs over seeds, adversary counts and kinds, and the law's
switches (negotiation on/off, bump V_b on/off), in parallel, resumable, with a summary table.

    python tools/trials.py --seeds 0-9 --adversaries 0,1,2 --kinds close --bump on,off \\
        --scenario heterogeneous --out trials/close

The work is done by the ``study`` package (grid, runs, results, aggregate, report); this is
its command line.  Every run appends one row to ``OUT/results.csv``, keyed by a hash of its
resolved configuration (so a re-run skips finished runs, and a changed flag reruns them), with
its ``runner`` (batch, reference or processes: a run of another runner than the rows' is
refused, and so is a second run while one writes ``OUT``); then ``OUT/summary.md`` (mean +/-
sample standard deviation per grid cell), ``OUT/summary.csv`` and ``OUT/cells.png`` (and
``OUT/trust.png`` with ``--trust on,off``) are rewritten from the rows of this grid.  Columns
per run (k = 0..K, honest agents H, adversaries A):

- ``settled_time``: world.metrics.settled_time of the whole flock (empty if never).
- ``honest_viol``: number of (k, i in H, j) with agent i's remembered d_ij outside its own
  [d_i,min, d_i,max] (closed interval), summed over steps and pairs: the paper's guarantee is
  that this is 0 with the bump on.  ``honest_excursion``: the largest distance outside, m.
  These and the other honest metrics are empty in a run of adversaries only.
- ``paper_viol_end`` / ``paper_viol_max``: world.metrics ``violations`` (pairs (i, j), j in
  N_i, with d_ji outside [d_i,min, d_i,max]; adversaries included) at K and its maximum.
- ``honest_components``: components of the graph restricted to H, at K.
- ``honest_sep_error``: mean over i in H, j in N_i of |dhat_ji - d_ij| at K, m.
- ``closest_adv``: min over k, i in H, j in A of D_ij, m (empty without adversaries).
- ``centroid_end``: world.metrics ``centroid_dist`` (all agents) at K, m.
- ``obstacle_min``, ``collisions_max``, ``track_mean`` (runs with obstacles or a target,
  world/envmetrics.py; empty otherwise): the smallest signed distance of any agent to any
  obstacle (m, < 0 inside), the most agents inside obstacles at one step, the mean over k of
  ||mean x - x_r(k ts)|| (m; over the steps where it is defined).
- ``honest_settled_time``: the first t after which the honest agents' max speed stays below
  0.05 m/s and the graph restricted to H stays one component, to the end (empty if never).
- ``honest_speed_end``: the honest agents' max speed at K, m/s.
- ``false_distrust_end`` / ``false_distrust_max``: ordered honest pairs (i, j) with trust
  w_ij < 0.5 at K, and the most at any step (0 without ``--trust on``).
- ``distrust_time``: the first t by which every adversary has been distrusted (w < 0.5) by
  every honest agent sensing it at some step (empty if one never was, or without trust).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from protocol.config import ConfigError  # noqa: E402
from protocol.interrupt import exit_with, sigterm_as_ctrl_c  # noqa: E402
from protocol.parser import Parser  # noqa: E402
from recorder.inprocess import Interrupted  # noqa: E402
from runconfig import cli  # noqa: E402
from runconfig.kinds import DEFAULT_KIND, KINDS  # noqa: E402
from runconfig.outputs import OutputError, output_dir, write_whole  # noqa: E402
from runconfig.roles import bounds_warnings  # noqa: E402
from study.aggregate import aggregate  # noqa: E402
from study.grid import (  # noqa: E402
    Cell,
    Task,
    build_tasks,
    grid,
    parse_ints,
    parse_kinds,
    parse_switch,
)
from study.report import markdown, plot, write_summary_csv  # noqa: E402
from study.results import lock as results_lock  # noqa: E402
from study.results import read_rows  # noqa: E402
from study.runs import RunFailed, run_grid  # noqa: E402
from study.trust_report import plot_trust  # noqa: E402
from world.pairs import DENSE_PAIRS_MAX_N, sparse  # noqa: E402

# runs in a grid from which resolving them is said first: 0.5-1.5 ms and 6 KB a run (100,000
# runs: one or two minutes and 650 MB before the first run; 3,000: a few seconds)
RESOLVE_NOTICE = 3_000


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        conflict_handler="resolve",  # --negotiate / --bump below are grid axes, not scalars
    )
    cli.add_scenario_args(p, adversaries=False)
    # a scenario flag, out of the help: trials refuses it (the seeds are the grid's --seeds)
    p.add_argument("--seed", type=int, default=None, help=argparse.SUPPRESS)
    g = p.add_argument_group("grid")
    g.add_argument(
        "--seeds", default="0-9", help="seeds, e.g. 0-9 or 0,3,5-7 (default: %(default)s)"
    )
    g.add_argument(
        "--adversaries", default="0,1,2", help="adversary counts, e.g. 0,1,2 (default: %(default)s)"
    )
    g.add_argument(
        "--kinds",
        default=DEFAULT_KIND,
        help=f"adversary kinds, some of {','.join(KINDS)} (default: %(default)s)",
    )
    g.add_argument(
        "--negotiate", default="on", help="negotiation of d_ij: on, off or on,off (default: on)"
    )
    g.add_argument(
        "--bump",
        default="on,off",
        help="bump V_b (off: V_b = 1): on, off or on,off (default: on,off)",
    )
    g.add_argument(
        "--trust",
        default="off",
        help="the trust extension (agent/trust.py): on, off or on,off (default: off); its "
        "parameters are the --trust-* flags",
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
        "--engine",
        choices=("batch", "reference"),
        help="in-process engine: batch (default; engine/batch.py, all seeds of a grid cell as "
        "one batch, the reference's numbers to 1e-9) or reference (engine/runner.py, one "
        "Agent object per agent); not with --processes",
    )
    r.add_argument(
        "--record",
        action="store_true",
        help="keep each trial's recording (OUT/runs/CELL-sSEED-KEY.rrd, KEY the start of its "
        "results.csv key) and export (*.npz, with role)",
    )
    cli.add_adversary_args(p, selection=False)
    for action in p._actions:  # a resolved run has one seed: trials refuses it (main), unlisted
        if "--config" in action.option_strings:
            action.help = argparse.SUPPRESS
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.seed is not None:
            raise ConfigError("--seed: use --seeds for trials (e.g. --seeds 0-9)")
        if args.config is not None:  # a resolved run has one seed and its adversaries
            raise ConfigError(
                "--config: trials varies the seed and the adversaries of a scenario; give "
                "--scenario (a name or a .toml file) and its flags instead"
            )
        seeds = parse_ints(args.seeds, "seeds")
        counts = parse_ints(args.adversaries, "adversaries")
        kinds = parse_kinds(args.kinds)
        cells = grid(
            kinds,
            counts,
            parse_switch(args.negotiate, "negotiate"),
            parse_switch(args.bump, "bump"),
            parse_switch(args.trust, "trust"),
        )
        stray = cli.stray_trust_flags(args)
        if stray and not any(c.trust for c in cells):
            raise ConfigError(
                f"{', '.join(stray)}: the trust extension's, and --trust is off in every cell: "
                "give --trust on (or on,off) too, or leave them out"
            )
        active = kinds if any(counts) else []  # as cli.overrides: no kind runs with count 0
        bad = cli.unused_kind_flags(active, args)
        if bad and not active:
            raise ConfigError(
                f"{', '.join(bad)}: an adversary kind's, and --adversaries has no count above "
                "0: give one (e.g. --adversaries 0,1), or leave them out"
            )
        if bad:
            raise ConfigError(f"{', '.join(bad)} apply to none of the kinds {', '.join(kinds)}")
        kparams = {k: cli.kind_args(k, args) for k in kinds}
        if args.jobs is None:
            args.jobs = 1 if args.processes else (os.cpu_count() or 1)
        if args.jobs < 1:
            raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
        if args.processes and args.engine is not None:
            raise ConfigError("--engine chooses the in-process engine: not with --processes")
        runner = (
            "processes"
            if args.processes
            else {"batch": "batch", "reference": "inprocess"}[args.engine or "batch"]
        )
        out = Path(args.out)
        runs = len(cells) * len(seeds)
        try:
            with sigterm_as_ctrl_c():
                if runs >= RESOLVE_NOTICE:  # else a silent minute (and memory) before anything
                    print(f"trials: resolving the grid's {runs:,} runs", file=sys.stderr)
                tasks = build_tasks(
                    cli.scenario_from_args(args),
                    cells,
                    seeds,
                    kparams,
                    out / "runs" if args.record else None,
                )
        except KeyboardInterrupt:
            print(
                "\ntrials: interrupted while resolving the grid: nothing was run", file=sys.stderr
            )
            return 130
        big = max((t.config.n for t in tasks), default=0)
        # study.honest reads every step's (n, n) arrays: only the reference keeps them for more
        if sparse(big) and (args.record or runner != "inprocess"):
            raise ConfigError(
                f"n = {big}: the honest metrics need each step's (n, n) d_ij and sensing, "
                f"which the batch engine, --processes and --record keep up to "
                f"{DENSE_PAIRS_MAX_N} agents only: give --engine reference without --record "
                f"(slower), or n <= {DENSE_PAIRS_MAX_N}"
            )
        output_dir(out, "--out")  # last: no folder is made for a grid refused
    except (ConfigError, OutputError) as e:
        print(f"trials: {e}", file=sys.stderr)
        return 2
    try:
        with results_lock(out):  # for the run's whole duration: one study writes out at a time
            return run_study(args, tasks, cells, runner, out)
    except ConfigError as e:  # another run holds out, or its results.csv is refused
        print(f"trials: {e}", file=sys.stderr)
        return 2


def run_study(
    args: argparse.Namespace, tasks: list[Task], cells: list[Cell], runner: str, out: Path
) -> int:
    """Run the grid into ``out`` (whose lock the caller holds) and write its summary; the
    exit code (130 interrupted, 1 a run failed: the rows done are kept either way)."""
    if args.record:  # a run already in results.csv is not run again, so not recorded either
        done = {r.get("key") for r in read_rows(out / "results.csv")}
        unrecorded = [
            t for t in tasks if t.key in done and t.record and not Path(t.record + ".rrd").exists()
        ]
        if unrecorded:
            print(
                f"trials: warning: {len(unrecorded)} run(s) are already in "
                f"{out / 'results.csv'} without a recording, and are not run again: --record "
                "keeps only the runs it runs (another --out records them all)",
                file=sys.stderr,
            )
    warned = [(t, w) for t in tasks for w in bounds_warnings(t.config)[:1]]
    if warned:
        t, w = warned[0]
        print(
            f"trials: warning: in {len(warned)} run(s) an adversary is not out of the honest "
            f"bounds its kind promises, e.g. seed {t.seed}, {t.cell.label}: {w}",
            file=sys.stderr,
        )
    t0 = time.perf_counter()
    try:
        with sigterm_as_ctrl_c():
            res = run_grid(tasks, out, jobs=args.jobs, runner=runner)
    except (KeyboardInterrupt, Interrupted):  # Interrupted: a recorded run in this process
        print(
            f"\ntrials: interrupted after {time.perf_counter() - t0:.1f} s: {_kept(tasks, out)}; "
            "the same command runs the rest",
            file=sys.stderr,
        )
        return 130
    except RunFailed as e:  # the pool stops at it; the runs finished are in results.csv
        print(
            f"trials: {e}; {_kept(tasks, out)}; the same command runs the rest (and that run "
            "again: it fails again while its cause remains)",
            file=sys.stderr,
        )
        return 1
    except OSError as e:  # results.csv could not be written (a full disk, ulimit -f)
        print(f"trials: cannot write {_os_reason(e)}; {_kept(tasks, out)}", file=sys.stderr)
        return 1
    wall = time.perf_counter() - t0
    summaries = aggregate(res.rows, cells)
    table = markdown(summaries)
    try:
        with sigterm_as_ctrl_c():  # each file whole or as it was: written beside, then moved
            write_whole(out / "summary.md", lambda p: p.write_text(table + "\n"))
            write_whole(out / "summary.csv", lambda p: write_summary_csv(p, summaries))
            msg = plot(out / "cells.png", summaries)
            if len({c.trust for c in cells}) == 2:  # trust on and off: the extension's figure
                msg += "\n" + plot_trust(out / "trust.png", summaries)
    except KeyboardInterrupt:
        print(
            f"\ntrials: interrupted while writing the summary; every run is in "
            f"{out / 'results.csv'}: the same command writes the summary",
            file=sys.stderr,
        )
        return 130
    except OSError as e:
        print(
            f"trials: cannot write the summary: {_os_reason(e)}; every run is in "
            f"{out / 'results.csv'}",
            file=sys.stderr,
        )
        return 1
    print(table)
    if res.other:
        print(
            f"trials: {out / 'results.csv'} also holds {res.other} row(s) of other grids (other "
            f"flags): the summary covers this grid's {len(res.rows)} only",
            file=sys.stderr,
        )
    print(
        f"\n{res.executed} run(s) in {wall:.1f} s on {res.workers} job(s), {res.skipped} skipped; "
        f"results: {out / 'results.csv'}, table: {out / 'summary.md'}",
        file=sys.stderr,
    )
    print(msg, file=sys.stderr)
    return 0


def _os_reason(e: OSError) -> str:
    """What an OSError says, as one line: the file and why."""
    return f"{e.filename}: {e.strerror}" if e.filename and e.strerror else str(e)


def _kept(tasks: list[Task], out: Path) -> str:
    """How many of the grid's runs results.csv holds, as a message."""
    keys = {t.key for t in tasks}
    done = len({r["key"] for r in read_rows(out / "results.csv") if r["key"] in keys})
    return f"{done} of {len(keys)} run(s) are in {out / 'results.csv'}"


if __name__ == "__main__":
    exit_with(main)
