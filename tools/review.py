#!/usr/bin/env python
"""Review a run from its Rerun recording: summary table, the paper's figures, plain arrays.

    python tools/review.py runs/<run_id>.rrd [--out DIR] [--export run.npz] [--no-figures]

Reads the recording back with the Rerun SDK (``recorder.readback``), prints a summary (n,
duration, settled time, final edges, components, violations, mean edge length, separation
error), writes PNG figures in the paper's style (needs the ``plot`` extra: matplotlib), and
with ``--export`` writes the arrays in the export format of ``world.export`` plus ``role``.
A file that is not a readable recording gets a one-line error and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from agent.law import bump, bump_gradient  # noqa: E402
from protocol.interrupt import exit_with  # noqa: E402
from protocol.parser import Parser  # noqa: E402
from recorder.readback import Recording, RecordingError, load  # noqa: E402
from recorder.rrd import role_color  # noqa: E402
from runconfig.outputs import OutputError, output_dir, output_file, write_whole  # noqa: E402
from world.export import export_arrays, write_npz  # noqa: E402
from world.metrics import settled_time  # noqa: E402
from world.pairs import ERROR_BIN_WIDTH, ERROR_BINS, error_histogram, sparse_export  # noqa: E402
from world.physics import sense  # noqa: E402

FIGURES = ("flock", "connectivity", "violations", "sep_error_heatmap", "bump")


def main(argv: list[str] | None = None) -> int:
    parser = Parser(
        prog="review.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("recording", help="a .rrd file written by the recorder")
    parser.add_argument(
        "--out", metavar="DIR", help="directory for the figures (default: <recording>-review/)"
    )
    parser.add_argument("--export", metavar="NPZ", help="write the run's arrays to this .npz")
    parser.add_argument("--no-figures", action="store_true", help="only the table (and export)")
    parser.add_argument(
        "--bounds",
        nargs=2,
        type=float,
        metavar=("D_MIN", "D_MAX"),
        help="d_i,min and d_i,max of the bump figure (default: 5 15, the paper's Fig. 2)",
    )
    parser.add_argument("--p", type=float, help="p of the bump figure (default 4)")
    args = parser.parse_args(argv)
    if args.no_figures:  # the figures' flags would be ignored
        given = [f for f, v in (("--out", args.out), ("--bounds", args.bounds), ("--p", args.p))
                 if v is not None]  # fmt: skip
        if given:
            parser.error(f"{', '.join(given)}: for the figures, not with --no-figures")
    args.bounds = (5.0, 15.0) if args.bounds is None else args.bounds
    args.p = 4.0 if args.p is None else args.p
    if not 0 < args.bounds[0] < args.bounds[1] < math.inf:  # as the law's d_min, d_max
        parser.error("--bounds: D_MIN and D_MAX must be finite, with 0 < D_MIN < D_MAX")
    if not args.p > 1:
        parser.error("--p must be > 1")
    try:  # the outputs, before the recording is read (it may take minutes)
        if args.export:
            output_file(args.export, "--export")
        figures = not args.no_figures and importlib.util.find_spec("matplotlib") is not None
        if args.out and figures:
            output_dir(args.out, "--out")
        elif figures and Path(args.recording).is_file():  # (no folder beside no recording)
            output_dir(default_out(Path(args.recording)), "the figures' folder (--out)")
    except OutputError as e:
        print(f"review: {e}", file=sys.stderr)
        return 2
    try:
        rec = load(args.recording)
    except RecordingError as e:
        print(f"review: {e}", file=sys.stderr)
        return 2
    print(summary_table(rec))
    if args.export:
        path = write_npz(args.export, export(rec))
        print(f"export: {path}")
    if not args.no_figures:
        out = Path(args.out) if args.out else default_out(rec.path)
        try:
            written = write_figures(rec, out, bounds=tuple(args.bounds), p=args.p)
        except ImportError:
            print("review: matplotlib is not installed (pip install -e '.[plot]'): no figures")
        except OSError as e:  # a full disk: each figure is whole or as it was (write_whole)
            print(f"review: the figures in {out} were not all written: {e}", file=sys.stderr)
            return 1
        else:
            print(f"figures: {', '.join(str(w) for w in written)}")
            if rec.config.environment and rec.config.dim != 2:
                print("review: no paths.png for a 3-D run (the paths figure is a plan view)")
    return 0


def default_out(path: Path) -> Path:
    """``runs/<id>.rrd`` -> ``runs/<id>-review/``."""
    return path.with_name(path.stem + "-review")


def summary(rec: Recording) -> dict[str, object]:
    """The summary values; metrics as recorded (``world.metrics``), settled time from them."""
    last = -1
    settled = settled_time(rec.t, rec.metric("max_speed"), rec.metric("components"))
    return {
        "run": rec.run_id,
        "scenario": rec.config.name,
        "seed": rec.config.seed,
        "n": rec.n,
        "steps": rec.steps,
        "duration": float(rec.t[last]) if rec.steps else 0.0,
        "settled": settled,
        "edges": rec.metric("edges")[last],
        "components": rec.metric("components")[last],
        "violations": rec.metric("violations")[last],
        "edge_mean": rec.metric("edge_mean")[last],
        "sep_error": rec.metric("sep_error")[last],
        "truncated": rec.truncated,
    }


def summary_table(rec: Recording) -> str:
    s = summary(rec)

    def num(x: object, fmt: str) -> str:
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)

    roles = rec.roles
    adv = {r: roles.count(r) for r in sorted(set(roles)) if r != "honest"}
    rows = [
        ("run", str(s["run"])),
        ("scenario", f"{s['scenario']} (seed {s['seed']})"),
        ("agents (n)", str(s["n"]) + "".join(f", {c} {r}" for r, c in adv.items())),
        (
            "steps",  # as spawn counts them, k = 0..K is K steps: the span of the states
            # recorded, which are fewer with --record-every or a late recorder
            (
                f"{rec.k[-1] - rec.k[0]} ({s['steps']} states, k = {rec.k[0]}..{rec.k[-1]})"
                if s["steps"]
                else "0"
            )
            + ("  (truncated file: read up to its last flush)" if s["truncated"] else ""),
        ),
        ("duration", f"{s['duration']:.2f} s"),
        ("settled time", "never" if s["settled"] is None else f"{s['settled']:.2f} s"),
        ("final edges", num(s["edges"], ".0f")),
        ("components", num(s["components"], ".0f")),
        ("violations", num(s["violations"], ".0f")),
        ("mean edge length", num(s["edge_mean"], ".3f") + " m"),
        ("separation error", num(s["sep_error"], ".4f") + " m"),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def export(rec: Recording) -> dict[str, np.ndarray]:
    """The export arrays (``world.export``) of the recorded steps, plus ``role`` (n,) and ``k``
    (the step of each row: 0..K for a complete recording; a recorder started late begins
    later, and a state lost on the way is a missing row); a large flock recorded sparse has
    its sensed pairs (``world.pairs.sparse_export``) instead of d and dhat."""
    extra = {"role": np.array(rec.roles, dtype=str), "k": rec.k}
    if rec.pairs is not None:
        extra.update(sparse_export(rec.pairs))
    if rec.trust is not None:  # the trust extension's w_ij (issue 13)
        extra["trust"] = rec.trust
    if rec.config.environment:  # issue 16's metrics a step, as the in-process export has them
        from world.envmetrics import environment_series

        extra.update(environment_series(rec.config.environment, rec.t, rec.x, rec.config.dim))
    return export_arrays(
        rec.config,
        rec.t,
        rec.x,
        rec.v,
        rec.pins,
        rec.d,
        rec.dhat,
        extra=extra,
    )


def separation_error(rec: Recording) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """(pairs x steps) e_ij = dhat_ji - d_ij for j in N_i (NaN otherwise), and the pairs.

    Rows are the ordered pairs ever in N_i, ordered by the step they were first seen in
    (the paper's Fig. 8 orders its connections the same way, without naming i and j).
    """
    r = np.array([rec.config.agents[i].r if i < rec.config.n else np.nan for i in range(rec.n)])
    K, n = rec.steps, rec.n
    e = np.full((K, n, n), np.nan)
    for a in range(K):
        live = ~np.isnan(rec.x[a, :, 0])
        g = np.flatnonzero(live)
        s, _ = sense(rec.x[a, g], r[g])
        sub = rec.dhat[a][np.ix_(g, g)] - rec.d[a][np.ix_(g, g)]
        e[a][np.ix_(g, g)] = np.where(s, sub, np.nan)
    seen = ~np.isnan(e)
    ii, jj = np.nonzero(seen.any(axis=0))
    first = np.argmax(seen[:, ii, jj], axis=0)
    order = np.lexsort((jj, ii, first))
    ii, jj = ii[order], jj[order]
    return e[:, ii, jj].T, list(zip(ii.tolist(), jj.tolist(), strict=True))


FIGURE_STYLE = {
    "font.family": "serif",
    "font.size": 9,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.titlesize": 9,
    "legend.fontsize": 7,
    "figure.dpi": 150,
    "savefig.bbox": "tight",
}


def write_figures(
    rec: Recording, out: Path, bounds: tuple[float, float] = (5.0, 15.0), p: float = 4.0
) -> list[Path]:
    """Write the review figures as PNGs into ``out``; raises ImportError without matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    with plt.rc_context(FIGURE_STYLE):
        figs = [
            _fig_flock(plt, rec, out / "flock.png"),
            _fig_connectivity(plt, rec, out / "connectivity.png"),
            _fig_violations(plt, rec, out / "violations.png"),
            _fig_heatmap(plt, rec, out / "sep_error_heatmap.png"),
            _fig_bump(plt, bounds, p, out / "bump.png"),
        ]
        if rec.config.environment and rec.config.dim == 2:  # issue 16: obstacles, target
            figs.append(_fig_paths(plt, rec, out / "paths.png"))
        return figs


def _fig_flock(plt: Any, rec: Recording, path: Path) -> Path:
    """Initial and final flock (paper Figs. 1, 4, 6)."""
    fig, axes = plt.subplots(1, 2, figsize=(7.0, 3.4), layout="constrained")  # no overlap
    for ax, a, title in ((axes[0], 0, "initial state"), (axes[1], rec.steps - 1, "final state")):
        _draw_flock(ax, rec, a, role_color)
        ax.set_title(f"{title} (t = {rec.t[a]:.1f} s)")
    return _save(fig, path)


def _fig_connectivity(plt: Any, rec: Recording, path: Path) -> Path:
    """Connectivity and edge length (paper Figs. 5, 7)."""
    t = rec.t
    fig, ax = plt.subplots(figsize=(5.0, 3.0))
    ax.plot(t, rec.metric("edges"), color="tab:blue", label="edges")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("edges", color="tab:blue")
    ax2 = ax.twinx()
    ax2.grid(False)
    ax2.fill_between(
        t,
        rec.metric("edge_min"),
        rec.metric("edge_max"),
        color="tab:green",
        alpha=0.25,
        linewidth=0,
        label="min-max edge length",
    )
    ax2.plot(t, rec.metric("edge_mean"), color="tab:green", label="mean edge length")
    ax2.plot(t, rec.metric("pair_mean"), color="0.4", linestyle=":", label="all-pairs mean")
    ax2.set_ylabel("distance (m)", color="tab:green")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    fig.legend(
        lines[0] + lines2[0],
        lines[1] + lines2[1],
        loc="upper center",
        ncol=4,
        bbox_to_anchor=(0.5, 0.0),
        frameon=False,
    )
    ax.set_title("connectivity and edge length")
    return _save(fig, path)


def _fig_violations(plt: Any, rec: Recording, path: Path) -> Path:
    """Connections with a potential violation (paper Fig. 7, dashed)."""
    fig, ax = plt.subplots(figsize=(5.0, 2.4))
    ax.plot(rec.t, rec.metric("edges"), color="tab:blue", label="edges")
    ax.plot(rec.t, rec.metric("violations"), "--", color="tab:blue", label="potential violations")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("count")
    ax.legend(loc="upper right")
    ax.set_title("connections with d_ji outside [d_i,min, d_i,max]")
    return _save(fig, path)


def _fig_heatmap(plt: Any, rec: Recording, path: Path) -> Path:
    """Separation-error heatmap (paper Fig. 8); a large flock recorded sparse: the number of
    sensed pairs per bin of |e_ij| over time (``world.pairs.error_histogram``)."""
    t = rec.t
    fig, ax = plt.subplots(figsize=(5.0, 3.0))
    cmap = plt.get_cmap("plasma").with_extremes(bad="white")
    if rec.pairs is not None:
        hist = np.stack([error_histogram(p) for p in rec.pairs], axis=1).astype(float)
        hist[hist == 0] = np.nan
        top = ERROR_BINS * ERROR_BIN_WIDTH
        if rec.steps:
            im = ax.imshow(
                np.ma.masked_invalid(hist),
                aspect="auto",
                interpolation="nearest",
                cmap=cmap,
                origin="lower",
                extent=(t[0], t[-1], 0, top),
            )
            fig.colorbar(im, ax=ax, label="sensed pairs")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"|e_ij| (m; top bin: >= {top - ERROR_BIN_WIDTH:g})")
        ax.grid(False)
        ax.set_title("separation error |dhat_ji - d_ij|, pairs per bin")
        return _save(fig, path)
    err, pairs = separation_error(rec)
    if err.size:
        im = ax.imshow(
            np.ma.masked_invalid(np.abs(err)),
            aspect="auto",
            interpolation="nearest",
            cmap=cmap,
            origin="lower",
            extent=(t[0], t[-1], 0, len(pairs)),
        )
        fig.colorbar(im, ax=ax, label="|e_ij| (m)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("connection ij")
    ax.grid(False)
    ax.set_title("separation error |dhat_ji - d_ij|")
    return _save(fig, path)


def _fig_bump(plt: Any, bounds: tuple[float, float], p: float, path: Path) -> Path:
    """The bump function and its gradient (paper Figs. 2, 3)."""
    d_min, d_max = bounds
    span = d_max - d_min
    s = np.linspace(d_min - 0.1 * span, d_max + 0.1 * span, 1001)
    fig, axes = plt.subplots(2, 1, figsize=(4.5, 4.0), sharex=True)
    axes[0].plot(s, bump(s, d_min, d_max, p), color="tab:blue")
    axes[0].set_ylabel("V_b(s)")
    axes[0].set_title(f"bump function, d_min = {d_min:g}, d_max = {d_max:g}, p = {p:g}")
    axes[1].plot(s, bump_gradient(s, d_min, d_max, p), color="tab:red")
    axes[1].set_ylabel("dV_b/ds")
    axes[1].set_xlabel("s (m)")
    return _save(fig, path)


def _draw_flock(ax: object, rec: Recording, a: int, role_color: object) -> None:
    """One step of the flock: edges, pinned rings, agents by role with ids, target x_r."""
    x = rec.x[a]
    live = np.flatnonzero(~np.isnan(x[:, 0]))
    large = rec.pairs is not None  # recorded sparse: edges from its pairs, no ids drawn
    if large:
        from matplotlib.collections import LineCollection

        ei, ej = rec.pairs[a].edges()
        segs = np.stack([x[ei, :2], x[ej, :2]], axis=1)
        ax.add_collection(LineCollection(segs, colors="0.6", linewidths=0.3, zorder=1))
    else:
        r = np.array([rec.config.agents[i].r if i < rec.config.n else np.nan for i in live])
        s, _ = sense(x[live], r)
        adj = s & s.T
        for b, c in zip(*np.nonzero(np.triu(adj, 1)), strict=True):
            i, j = live[b], live[c]
            ax.plot([x[i, 0], x[j, 0]], [x[i, 1], x[j, 1]], color="0.6", linewidth=0.7, zorder=1)
    pinned = live[rec.pins[a, live]]
    ax.scatter(
        x[pinned, 0],
        x[pinned, 1],
        s=12 if large else 160,
        facecolors="none",
        edgecolors="goldenrod",
        linewidths=1.5,
        zorder=2,
        label="pinned",
    )
    roles = rec.roles
    for role in sorted({roles[i] for i in live}):
        sel = [i for i in live if roles[i] == role]
        color = np.array(role_color(role)) / 255.0
        ax.scatter(x[sel, 0], x[sel, 1], s=2 if large else 40, color=color, zorder=3, label=role)
    for i in [] if large else live:
        ax.annotate(
            str(i), (x[i, 0], x[i, 1]), xytext=(4, 4), textcoords="offset points", fontsize=7
        )
    x_r = np.asarray(rec.config.agents[0].x_r if rec.config.n else (0.0, 0.0))
    ax.scatter([x_r[0]], [x_r[1]], marker="x", color="k", s=40, zorder=4, label="target x_r")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=4, frameon=False)


def _fig_paths(plt: Any, rec: Recording, path: Path) -> Path:
    """Every agent's path among the obstacles (2D), the target's path, flock at a few times."""
    from matplotlib.patches import Circle

    from protocol.environment import Segment, Sphere, Wall

    cfg = rec.config
    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    for ob in cfg.environment.obstacles:
        if isinstance(ob, Sphere):
            ax.add_patch(Circle(ob.centre, ob.radius, color="0.55", zorder=1))
        elif isinstance(ob, Segment):
            ax.plot(*np.array([ob.a, ob.b]).T, color="0.55", linewidth=2.5, solid_capstyle="round")
        elif isinstance(ob, Wall):
            t = np.array([-ob.normal[1], ob.normal[0]])
            pts = np.array([np.asarray(ob.point) - 200 * t, np.asarray(ob.point) + 200 * t])
            ax.plot(*pts.T, color="0.55", linewidth=2.5)
    if cfg.environment.target is not None:
        path_t = np.arange(0.0, float(rec.t[-1]) + 0.25, 0.5)
        xr = np.array([cfg.environment.target.at(float(t), 2)[0] for t in path_t])
        ax.plot(xr[:, 0], xr[:, 1], "k--", linewidth=0.8, label="target path x_r(t)")
    else:
        x_r = cfg.agents[0].x_r
        ax.scatter([x_r[0]], [x_r[1]], marker="x", color="k", s=40, zorder=4, label="target x_r")
    x = rec.x
    for i in range(x.shape[1]):
        ax.plot(x[:, i, 0], x[:, i, 1], linewidth=0.7, color="tab:blue", alpha=0.6, zorder=2)
    # the flock every 4 s for 16 s, and at the end: the first state at or after each time (by
    # time, not by row: --record-every keeps every K-th step, a late recorder starts later)
    at_t = [4.0 * j for j in range(5) if rec.t[0] + 4.0 * j <= rec.t[-1]]
    first = np.searchsorted(rec.t, [rec.t[0] + t - 1e-9 for t in at_t])
    snaps = sorted({*(int(a) for a in first), rec.steps - 1})
    for a in snaps:
        ax.scatter(x[a, :, 0], x[a, :, 1], s=12, color="tab:blue", zorder=3)
        at = (np.nanmean(x[a, :, 0]), np.nanmin(x[a, :, 1]))
        ax.annotate(
            f"{rec.t[a]:.0f} s", at, xytext=(0, -10), textcoords="offset points", fontsize=7,
            ha="center",
        )  # fmt: skip
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    where = "among the obstacles" if cfg.environment.obstacles else "after the moving target"
    ax.set_title(f"{cfg.name}, seed {cfg.seed}: paths {where}")
    ax.legend(loc="upper left", frameon=False)
    return _save(fig, path)


def _save(fig: object, path: Path) -> Path:
    import matplotlib.pyplot as plt

    try:  # whole or none: a kill or a full disk leaves the figure of before, not half of one
        write_whole(path, lambda part: fig.savefig(part, format="png"))  # (every figure's)
    finally:
        plt.close(fig)
    return path


if __name__ == "__main__":
    exit_with(main)
