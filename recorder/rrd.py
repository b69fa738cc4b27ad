"""Write one run as one self-contained Rerun recording (``runs/<run_id>.rrd``).

:class:`RunRecorder` is transport-independent: the recorder process feeds it from Zenoh
messages, the in-process runner through :meth:`RunRecorder.on_step`.  It computes the sensing
graph with :func:`world.physics.sense` and the metrics with :func:`world.metrics.step_metrics`
(the one definition of the metrics), and logs every quantity of a step as ONE entity for all
agents together.

Layout of a recording (timelines ``step`` = k, sequence, and ``time`` = k t_s, duration):

==========================  ========================================================
entity                      content
==========================  ========================================================
``/__properties/run``       run id, scenario, seed, n, dim, steps, t_s, roles, config
                            (``RunConfig.to_dict()`` as JSON), software versions
``/__properties/agents``    every agent's parameters, one list per parameter
``/state``                  the raw state, float64, exact: ``ids``, ``x`` and ``v``
                            (m * dim, row-major), ``pins`` (m), ``d`` and ``dhat``
                            (m * m, row-major; NaN where never seen)
``/metrics/<name>``         one ``Scalars`` per name of ``world.metrics.METRIC_NAMES``
``/agents/d``               every agent's d_ij, one series per ordered pair of slots
``/world/agents``           positions, coloured by role, labelled by id, larger when pinned
``/world/pins``             a ring under every pinned agent
``/world/edges``            the sensing graph (edges {i, j}: i senses j and j senses i)
``/world/trails``           the last few seconds of every agent's path
``/world/target``           x_r (static)
``/separation/error``       heatmap of |e_ij| = |dhat_ji - d_ij| (pairs x time bins)
``/__properties/closed``    the steps logged, logged last by a clean close
==========================  ========================================================

A large flock (n > ``world.pairs.DENSE_PAIRS_MAX_N``) is recorded without any (n, n) array:
``/state`` carries ``pair_i``, ``pair_j`` (the sensed pairs, int32) and ``d``, ``dhat`` at
those pairs instead of (m * m) arrays; ``/agents/d`` and the trails are left out, agents are
not labelled, and ``/separation/error`` is a histogram of |e_ij| (pairs per bin of
``world.pairs.ERROR_BIN_WIDTH`` m x time bins).  ``record_every`` K records every K-th step
and the last (``world.pairs.recorded``), for any n.

Flushing: the rows of a step are buffered in Python and sent with ``send_columns`` every
``flush_steps`` steps, ``flush_seconds`` of wall time or ``FLUSH_CELLS`` buffered pair
cells, whichever comes first, then the stream is flushed to the file. A clean :meth:`close`
logs ``/__properties/closed`` last, then Rerun writes its footer: a manifest of every chunk,
which Rerun builds in memory during the whole run, so a run of more than
``FOOTER_MAX_STEPS`` steps is written without it (its memory stays flat; ``footer=``
chooses). After a kill -9 the file ends without either (possibly in the middle of a frame),
and :func:`recorder.readback.load` still reads it up to the last complete frame, and says it
is truncated.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import platform
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr  # (recorder/__init__.py sets its environment first)
import rerun.blueprint as rrb
from rerun.encodings import Vec2DBatch, Vec3DBatch

from protocol.config import AgentParams
from recorder import trust_rrd
from recorder.bins import pair_image
from recorder.environment import log_environment
from runconfig import draws, kinds, scenario
from runconfig.run import RunConfig
from runconfig.stream import LiveStream, bracketed
from world.metrics import METRIC_NAMES, Bounds, step_metrics
from world.pairs import (
    DENSE_PAIRS_MAX_N,
    ERROR_BIN_WIDTH,
    ERROR_BINS,
    SensedPairs,
    error_histogram,
    pair_trust,
    recorded,
    sparse,
)
from world.physics import graph, sense

_log = logging.getLogger(__name__)  # debug: each flush's last step (tests/test_faults.py)
# what Rerun 0.41's gRPC client says when a flush fails over the viewer's connection once this
# process has shut it down (LiveStream.cut_viewer), naming no address (seen once in CI, on a
# busy machine; the usual error names the viewer's host and port)
CUT_CLIENT_FAILED = "gRPC connection is open, but flush still failed"
APPLICATION_ID = "disagree"
RECORD_DIR = Path("runs")
FORMAT_VERSION = 1  # layout of the entities above; readers check it
# Rerun's footer (a manifest of every chunk, for random access and `rerun rrd verify`) is built
# in memory as the file is written, and grows with every flush: about 50 KB a flush at n = 30,
# 180 MiB an hour of realtime (2026-12-15).  Runs of more steps than this leave it out (their
# memory stays flat); `rerun rrd optimize F.rrd -o G.rrd` adds one afterwards.
FOOTER_MAX_STEPS = 10_000
CLOSED = "closed"  # the property logged last by a clean close: the file is complete

METRIC_COLORS: dict[str, tuple[int, int, int]] = {
    "edges": (31, 119, 180),
    "components": (214, 39, 40),
    "pins": (255, 127, 14),
    "edge_mean": (44, 160, 44),
    "edge_min": (152, 223, 138),
    "edge_max": (152, 223, 138),
    "pair_mean": (127, 127, 127),
    "violations": (31, 119, 180),
    "sep_error": (148, 103, 189),
    "max_speed": (140, 86, 75),
    "centroid_dist": (23, 190, 207),
}
AGENT_RADIUS = 0.35  # m, drawn size of an agent
PIN_RADIUS = 0.7  # m, drawn size of the ring under a pinned agent
HEATMAP_COLUMNS = 600  # time bins of the separation-error heatmap
# A flush also happens once the buffered steps hold this many pair cells (m * m a dense step,
# its sensed pairs a large one's).  The memory a flush takes (numpy's columns, then Rerun's
# Arrow arrays and chunks) is not given back to the system after it: Rerun's allocator
# (mimalloc) and glibc's keep their high-water mark.  Without this bound a recorder that fell
# behind (a load burst on the machine) wrote 1,000-step flushes where 1 s held 200 at n = 30,
# and kept the memory of the largest: the RSS rose 202 -> 241 MiB after a 30 s burst and
# stayed there (2026-12-19).  250,000 cells caps n = 30 at 278 steps, n = 100 at 25; n = 7
# stays at flush_steps (1,000).  At n = 30 and 100 the smaller flushes cost no more CPU a step.
FLUSH_CELLS = 250_000


def role_color(role: str) -> tuple[int, int, int]:
    """Colour of an agent's role in the viewer and in the review figures (each kind declares
    its own: ``runconfig/kinds/``)."""
    return kinds.color(role)


def new_run_id(config: RunConfig) -> str:
    """A run id that sorts by start time: ``<scenario>-s<seed>-<UTC timestamp>``."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
    return f"{config.name}-s{config.seed}-{stamp}"


def default_path(run_id: str, record_dir: str | Path = RECORD_DIR) -> Path:
    """Where the recording of ``run_id`` goes: ``<record_dir>/<run_id>.rrd``."""
    return Path(record_dir) / f"{run_id}.rrd"


def software_versions() -> dict[str, str]:
    """Versions of this project (and its git commit when known), Rerun and Python."""
    try:
        own = metadata.version("disagree")
    except metadata.PackageNotFoundError:
        own = "unknown"
    out = {"disagree": own, "rerun": rr.__version__, "python": platform.python_version()}
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        ).stdout.strip()
        if commit:
            out["git"] = commit
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def blueprint(dim: int = 2, large: bool = False, trust: bool = False) -> rrb.Blueprint:
    """The layout ``rerun runs/<id>.rrd`` opens on: flock, connectivity, edges, heatmap
    (``large``: a flock recorded sparse, the histogram of |e_ij| and no per-agent d_ij; with
    ``trust`` the trust heatmap and series, ``recorder.trust_rrd``)."""
    flock_view = rrb.Spatial3DView if dim == 3 else rrb.Spatial2DView
    series = rrb.TimeSeriesView
    heat_name = "separation error |e_ij| (pairs x time)"
    if large:
        heat_name = f"separation error: pairs per |e_ij| bin of {ERROR_BIN_WIDTH:g} m (x time)"
    heat = rrb.TensorView(
        name=heat_name,
        origin="/separation/error",
        scalar_mapping=rrb.TensorScalarMapping(colormap="plasma"),
    )
    extra = trust_rrd.views() if trust else []
    d_ij = series(name="d_ij per agent (m)", contents=["/agents/d"])
    per_agent = [] if large else [rrb.Tabs(d_ij, *extra[1:]) if trust else d_ij]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                flock_view(name="flock", origin="/world", contents="/world/**"),
                rrb.Tabs(heat, *extra[:1]) if trust else heat,
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                series(
                    name="connectivity: edges, components, pins",
                    contents=["/metrics/edges", "/metrics/components", "/metrics/pins"],
                ),
                series(
                    name="edge length: mean, min, max; all-pairs mean (m)",
                    contents=[
                        "/metrics/edge_mean",
                        "/metrics/edge_min",
                        "/metrics/edge_max",
                        "/metrics/pair_mean",
                    ],
                ),
                rrb.Tabs(
                    series(name="violations", contents=["/metrics/violations"]),
                    series(name="max speed (m/s)", contents=["/metrics/max_speed"]),
                    series(name="separation error (m)", contents=["/metrics/sep_error"]),
                    series(name="centroid to x_r (m)", contents=["/metrics/centroid_dist"]),
                ),
                *per_agent,
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="expanded"),
        collapse_panels=False,
    )


class RunRecorder:
    """Writes one run to a Rerun recording; feed it one step at a time.

    ``config`` is the resolved run (its scenario, seed, every agent's parameters and roles go
    into the recording's properties); ``path`` defaults to ``runs/<run_id>.rrd``; ``live``
    (:class:`runconfig.stream.LiveStream`) also serves the stream over gRPC for live viewers
    (``rerun --connect <url>``, see :attr:`url`) and/or streams it to a viewer already open,
    while writing the file.  Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        config: RunConfig,
        path: str | Path | None = None,
        *,
        run_id: str | None = None,
        live: LiveStream | None = None,
        flush_steps: int = 1000,
        flush_seconds: float = 1.0,
        trail_seconds: float = 2.0,
        trail_stride: int = 5,
        heatmap_steps: int = 250,
        params: Callable[[int], AgentParams] | None = None,
        record_every: int = 1,
        footer: bool | None = None,
    ) -> None:
        # about 60 lines: every option and buffer of a recording is set up here, in one place
        self.config = config
        if params is None:  # the run's draws (runconfig.draws.params_for), the one source
            sc = scenario.of_config(config)
            params = functools.partial(draws.params_for, sc, config)
        self.params = params
        self.run_id = run_id or new_run_id(config)
        self.path = Path(path) if path is not None else default_path(self.run_id)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_steps = max(1, int(flush_steps))
        self.flush_seconds = float(flush_seconds)
        self.trail_stride = max(1, int(trail_stride))
        self.heatmap_steps = max(1, int(heatmap_steps))
        if int(record_every) < 1:
            raise ValueError(f"record_every must be >= 1, got {record_every}")
        self.record_every = int(record_every)
        self.large = sparse(config.n)  # per-pair data sparse, no (n, n) array
        self.dim = config.dim
        self.ts = config.world.ts
        self.url: str | None = None
        self.steps_logged = 0
        self.last_step: int | None = None  # the step of the newest state logged
        self._closed = False
        self._last_flush = time.monotonic()
        self._buf: list[_Row] = []
        self._buf_cells = 0  # pair cells in _buf (FLUSH_CELLS)
        self._prev_ids: tuple[int, ...] | None = None
        self._bounds = Bounds(self.params)
        self._prev_pins: np.ndarray | None = None
        trail_len = max(2, int(round(trail_seconds / (self.ts * self.trail_stride))))
        self._trail: deque[tuple[tuple[int, ...], np.ndarray]] = deque(maxlen=trail_len)
        self._x_r = np.asarray(config.agents[0].x_r if config.n else (0.0,) * self.dim, float)
        # pair slots for the per-agent d_ij series and the heatmap: ids 0..slots-1
        self.slots = max(config.n, 1)
        side = 1 if self.large else self.slots
        self._pair_mask = ~np.eye(side, dtype=bool)
        # heatmap of |e_ij| in time bins, accumulated as sums and counts (a large flock: the
        # pairs per bin of |e_ij|, world.pairs.error_histogram)
        total = max(config.steps + 1, 1)
        self._bin = max(1, math.ceil(total / HEATMAP_COLUMNS))
        nbins = math.ceil(total / self._bin)
        # np.full, not np.zeros: committed now, not page by page as the run fills the bins
        # (lazily mapped zeros made the recorder's RSS grow through the run by the heatmap's
        # whole size, 6.5 MB at n = 30, which looked like a leak in issue 15's memory figure)
        self._hsum = np.full((nbins, side, side), 0.0)
        self._hcnt = np.full((nbins, side, side), 0, dtype=np.int32)
        self._hist = np.full((nbins, ERROR_BINS), 0, dtype=np.int64) if self.large else None
        self._heatmap_dirty = False
        self._last_heatmap_k = -1
        self._last_sent_k = -1  # the step of the last row sent to the file
        self._sent_parts = 0  # parts of _buf's batch already sent (an interrupted _send)
        self.trust = (  # w_ij of the trust extension (recorder/trust_rrd.py), when on
            trust_rrd.TrustTrack(self.slots, config.steps, HEATMAP_COLUMNS)
            if trust_rrd.has_trust(config) and not self.large  # (n, n): dense flocks only
            else None
        )

        # None: Rerun's footer only for runs of at most FOOTER_MAX_STEPS steps
        self.footer = config.steps <= FOOTER_MAX_STEPS if footer is None else bool(footer)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.run_id)
        bp = blueprint(self.dim, self.large, trust=self.trust is not None)
        self.live = live or LiveStream()
        self._viewer_gone = False
        if self.live.on:
            sinks: list[Any] = [rr.FileSink(str(self.path), write_footer=self.footer)]
            if self.live.serve:
                server = rr.GrpcServerSink(
                    bind_ip=bracketed(self.live.host),
                    port=self.live.port,
                    server_memory_limit=self.live.memory,
                )
                sinks.append(server)
                self.url = self.live.url
            if self.live.viewer is not None:
                sinks.append(rr.GrpcSink(self.live.viewer))
            self.rec.set_sinks(*sinks, default_blueprint=bp)
        else:
            self.rec.save(self.path, default_blueprint=bp, write_footer=self.footer)
        self._log_header()
        self.flush()

    # -- per-agent parameters ------------------------------------------------------------

    def role(self, agent_id: int) -> str:
        """Role of ``agent_id`` from the run's configuration (never from the agent): honest
        beyond its n, as the world makes an agent that joins with such an id."""
        return self.config.role(agent_id) if 0 <= agent_id < self.config.n else "honest"

    # -- header --------------------------------------------------------------------------

    def _log_header(self) -> None:
        cfg = self.config
        rec = self.rec
        rec.send_recording_name(self.run_id)
        versions = software_versions()
        rec.send_property(
            "run",
            rr.AnyValues(
                format_version=FORMAT_VERSION,
                run_id=self.run_id,
                scenario=cfg.name,
                seed=int(cfg.seed),
                n=int(cfg.n),
                dim=int(cfg.dim),
                steps=int(cfg.steps),
                ts=float(cfg.world.ts),
                roles=[cfg.role(i) for i in range(cfg.n)] or [""],
                config=json.dumps(cfg.to_dict(), allow_nan=True),
                versions=json.dumps(versions),
                disagree_version=versions["disagree"],
                rerun_version=versions["rerun"],
            ),
        )
        per_agent: dict[str, Any] = {}
        for name, val in (cfg.agents[0].to_dict() if cfg.n else {}).items():
            vals = [a.to_dict()[name] for a in cfg.agents]
            if isinstance(val, list):
                vals = [json.dumps(v) for v in vals]
            per_agent[name] = vals
        per_agent["role"] = [cfg.role(i) for i in range(cfg.n)]
        per_agent["id"] = list(range(cfg.n))
        rec.send_property("agents", rr.AnyValues(**per_agent))

        static = {"static": True}
        if self.dim == 3:
            target: Any = rr.Points3D([self._x_r], radii=[0.5], labels=["x_r"], colors=[(0, 0, 0)])
            agents: Any = rr.Points3D.from_fields(show_labels=not self.large)
        else:
            target = rr.Points2D([self._x_r], radii=[0.5], labels=["x_r"], colors=[(0, 0, 0)])
            agents = rr.Points2D.from_fields(show_labels=not self.large)
        rec.log("/world/target", target, **static)
        if cfg.environment:  # obstacles, walls, the target's path (recorder/environment.py)
            log_environment(rec, cfg)
        rec.log("/world/agents", agents, **static)
        for name in METRIC_NAMES:
            rec.log(
                f"/metrics/{name}",
                rr.SeriesLines(names=[name], colors=[METRIC_COLORS[name]], widths=[1.5]),
                **static,
            )
        if self.large:
            return
        pairs = [(i, j) for i in range(self.slots) for j in range(self.slots) if i != j]
        colors = [role_color(self.role(i)) for i, _ in pairs]
        series = [("/agents/d", "d")]
        if self.trust is not None:  # the same pairs, in the same order (TrustTrack.mask)
            series.append((trust_rrd.SERIES, "w"))
        for path, symbol in series:
            rec.log(
                path,
                rr.SeriesLines(
                    names=[f"{symbol} {i}->{j}" for i, j in pairs],
                    colors=colors,
                    widths=[1.0] * len(pairs),
                ),
                **static,
            )

    # -- logging -------------------------------------------------------------------------

    def log_step(
        self,
        k: int,
        t: float,
        ids: Sequence[int],
        x: np.ndarray,
        v: np.ndarray,
        pins: np.ndarray,
        d: np.ndarray,
        dhat: np.ndarray,
        *,
        s: np.ndarray | None = None,
        dist: np.ndarray | None = None,
        metrics: Sequence[float] | None = None,
        pairs: SensedPairs | None = None,
        w: np.ndarray | None = None,
    ) -> None:
        """Record the state at the start of step k (before its commands), t = k t_s.

        ``ids`` are the live agents in ascending order; ``x``, ``v`` (m, dim); ``pins`` (m,)
        bool; ``d[a, b]`` is agent ids[a]'s d_ij to ids[b] and ``dhat[a, b]`` its dhat_ji,
        NaN where never seen.  ``s``, ``dist`` (from :func:`world.physics.sense`) and
        ``metrics`` (``step_metrics(...).as_tuple()``) are computed here when not given;
        ``w[a, b]`` is agent ids[a]'s trust in ids[b] (the trust extension; NaN where none).
        A large flock (``self.large``) gives ``pairs`` and ``metrics`` instead (d, dhat, s,
        dist and w are ignored).  Steps that ``record_every`` skips are ignored.
        """
        # about 60 lines: one step copied, its metrics, and the buffering rule, kept together
        if self._closed:
            raise RuntimeError("RunRecorder is closed")
        if not recorded(int(k), self.config.steps, self.record_every):
            return
        ids_t = tuple(int(i) for i in ids)
        m = len(ids_t)
        x = np.array(x, dtype=float, copy=True).reshape(m, self.dim)
        v = np.array(v, dtype=float, copy=True).reshape(m, self.dim)
        pins = np.array(pins, dtype=bool, copy=True).reshape(m)
        if ids_t != self._prev_ids:
            self._ids_arr = np.array(ids_t, dtype=np.int64)
            self._ids_are_slots = ids_t == tuple(range(len(ids_t)))
        ids_arr = self._ids_arr
        if self.large and pairs is None:  # given dense (the recorder process): made sparse
            if d is None or dhat is None:
                raise ValueError(
                    f"a flock of n = {self.config.n} (> {DENSE_PAIRS_MAX_N}) is recorded from "
                    "its sensed pairs (log_step(..., pairs=, metrics=)) or from d and dhat"
                )
            d = np.asarray(d, dtype=float).reshape(m, m)
            dhat = np.asarray(dhat, dtype=float).reshape(m, m)
            s, dist, metrics = self._sensed(ids_t, x, v, pins, d, dhat, s, dist, metrics)
            a, b = np.nonzero(s)
            wp = None if w is None else np.asarray(w, dtype=float).reshape(m, m)[a, b]
            pairs = SensedPairs(a, b, dist[a, b], d[a, b], dhat[a, b], s[b, a], wp)  # slots
        if self.large:
            if metrics is None:
                raise ValueError("a large flock's step is logged with its metrics")
            d = dhat = s = None
        else:
            d = np.array(d, dtype=float, copy=True).reshape(m, m)
            dhat = np.array(dhat, dtype=float, copy=True).reshape(m, m)
            s, dist, metrics = self._sensed(ids_t, x, v, pins, d, dhat, s, dist, metrics)
        row = _Row(
            int(k),
            float(t),
            ids_arr,
            ids_t != self._prev_ids,
            self._prev_pins is None or not np.array_equal(pins, self._prev_pins),
            x,
            v,
            pins,
            d,
            dhat,
            np.asarray(metrics, dtype=float),
            s,
        )
        row.pairs = pairs
        if w is not None and self.trust is not None:
            row.w = np.array(w, dtype=float, copy=True).reshape(m, m)
        self._prev_ids = ids_t
        self._prev_pins = pins
        if k % self.trail_stride == 0 and not self.large:
            self._trail.append((ids_t, x))
            row.trail = self._trail_strips(ids_t)
        if self._sent_parts:  # a batch whose sending was interrupted: finish it as it was
            self.flush()
        self._buf.append(row)
        self._buf_cells += len(pairs.i) if self.large else m * m
        self.steps_logged += 1
        self.last_step = int(k)
        if (
            len(self._buf) >= self.flush_steps
            or self._buf_cells >= FLUSH_CELLS
            or time.monotonic() - self._last_flush >= self.flush_seconds
        ):
            self.flush()

    def _sensed(
        self,
        ids_t: tuple[int, ...],
        x: np.ndarray,
        v: np.ndarray,
        pins: np.ndarray,
        d: np.ndarray,
        dhat: np.ndarray,
        s: np.ndarray | None,
        dist: np.ndarray | None,
        metrics: Sequence[float] | None,
    ) -> tuple[np.ndarray, np.ndarray, Sequence[float]]:
        """(S, D, metrics) of a dense step: the given ones, or computed from the state."""
        r, d_min, d_max = self._bounds(ids_t)
        if s is None or dist is None:
            s, dist = sense(x, r)
        if metrics is None:
            metrics = step_metrics(x, v, s, dist, pins, d, dhat, d_min, d_max, self._x_r).as_tuple()
        return s, dist, metrics

    def on_step(self, state: Any) -> None:
        """Adapter for ``engine.runner.run(config, on_step=recorder.on_step)``.

        ``state`` is a :class:`engine.runner.StepState` (ids 0..n-1); its ``s`` and ``dist``
        are reused, and so are its metrics if the runner provides them (``state.metrics``).
        """
        n = state.x.shape[0]
        self.log_step(
            state.k,
            state.t,
            range(n),
            state.x,
            state.v,
            state.pins,
            state.d,
            state.dhat,
            s=state.s,
            dist=state.dist,
            metrics=getattr(state, "metrics", None) or None,
            pairs=getattr(state, "pairs", None),
            w=getattr(state, "w", None),
        )

    def _trail_strips(self, ids_t: tuple[int, ...]) -> np.ndarray:
        """(m, L, dim) positions of the current agents over the last trail samples."""
        samples = list(self._trail)
        if all(sid == ids_t for sid, _ in samples):
            return np.ascontiguousarray(np.stack([sx for _, sx in samples], axis=1))
        # ids changed within the window: each agent's trail starts where it was first seen
        out = np.empty((len(ids_t), len(samples), self.dim))
        for a, i in enumerate(ids_t):
            last = None
            for b in range(len(samples) - 1, -1, -1):
                sid, sx = samples[b]
                if i in sid:
                    last = sx[sid.index(i)]
                out[a, b] = last if last is not None else samples[-1][1][a]
        return out

    def _accumulate_heatmap(self, rows: list[_Row]) -> None:
        """Add |e_ij| of every row to its time bin (sums and counts per ordered pair)."""
        nb = self._hsum.shape[0]
        if self._hist is not None:  # a large flock: pairs per bin of |e_ij|
            for r in rows:
                self._hist[min(max(r.k, 0) // self._bin, nb - 1)] += error_histogram(r.pairs)
            return
        full = tuple(range(self.slots))
        if all(len(r.ids) == self.slots and tuple(r.ids) == full for r in rows):
            # the common case, vectorised over the batch: agents 0..n-1 all live
            d = np.stack([r.d for r in rows])
            e = np.abs(np.stack([r.dhat for r in rows]) - d)
            ok = np.stack([r.s for r in rows]) & ~np.isnan(e)
            bins = np.minimum(np.array([max(r.k, 0) for r in rows]) // self._bin, nb - 1)
            np.add.at(self._hsum, bins, np.where(ok, e, 0.0))
            np.add.at(self._hcnt, bins, ok.astype(np.int32))
            return
        for r in rows:
            b = min(max(r.k, 0) // self._bin, nb - 1)
            e = np.abs(r.dhat - r.d)
            inside = r.ids < self.slots
            ok = r.s & ~np.isnan(e) & inside[:, None] & inside[None, :]
            a, c = np.nonzero(ok)
            self._hsum[b, r.ids[a], r.ids[c]] += e[a, c]
            self._hcnt[b, r.ids[a], r.ids[c]] += 1

    def heatmap(self) -> tuple[np.ndarray, list[tuple[int, int]]]:
        """(rows x time bins) mean |e_ij| per bin, NaN where j not in N_i; and the pairs.

        e_ij = dhat_ji - d_ij (paper Fig. 8).  Rows are the ordered pairs (i, j) that were ever
        in N_i, ordered by the time bin they were first seen in, then by (i, j).  Flushes the
        buffered steps first.
        """
        if self._buf and not self._closed:
            self.flush()
        if self._hist is not None:  # a large flock: (ERROR_BINS x time bins), no pairs
            return self._hist.T.astype(float), []
        img, ii, jj = pair_image(self._hsum, self._hcnt)
        return img, list(zip(ii.tolist(), jj.tolist(), strict=True))

    def _log_heatmap(self, k: int) -> None:
        img, _ = self.heatmap()
        if img.size == 0:
            return
        self.rec.set_time("step", sequence=k)
        self.rec.set_time("time", duration=k * self.ts)
        self.rec.log(
            "/separation/error",
            rr.Tensor(
                img.astype(np.float32),
                dim_names=["|e_ij| bin" if self.large else "pair", "time bin"],
            ),
        )
        if self.trust is not None:
            self.trust.log_heatmap(self.rec)
        self._heatmap_dirty = False
        self._last_heatmap_k = k

    def flush(self) -> None:
        """Send every buffered step to the file (and viewer) and wait until it is written."""
        sent = bool(self._buf)
        if sent:
            self._send(self._buf)
            self._accumulate_heatmap(self._buf)
            if self.trust is not None:
                self.trust.accumulate(self._buf)
            self._heatmap_dirty = True
            last = self._last_sent_k = self._buf[-1].k
            self._buf = []
            self._buf_cells = 0
            if self._heatmap_dirty and last - self._last_heatmap_k >= self.heatmap_steps:
                self._log_heatmap(last)
        self._flush_sinks()
        self._last_flush = time.monotonic()
        if sent:  # in the file now, whatever kills us next
            _log.debug("flushed: steps up to %d are in %s", last, self.path)

    def _send(self, rows: list[_Row]) -> None:
        """Send a batch of steps, one ``send_columns`` (or a few) per entity; the raw state
        last, so a step whose state is in the file has all its other rows too, even when the
        file is cut in the middle of a flush.  Interrupted (Ctrl-C in an in-process run), the
        same batch sent again at the close starts at the first part not sent: no entity gets
        a step's rows twice."""
        b = _Batch(rows)
        parts = [
            self._send_metrics,
            self._send_d,
            self._send_agents,
            self._send_pins,
            self._send_edges,
            self._send_trails,
        ]
        if self.trust is not None:
            trust = self.trust
            parts.append(lambda b: trust.send(self.rec, b.rows, b.index()))
        parts.append(self._send_state)
        for part in parts[self._sent_parts :]:
            part(b)
            self._sent_parts += 1
        self._sent_parts = 0

    def _points(self) -> Any:
        return rr.Points3D if self.dim == 3 else rr.Points2D

    def _strips(self) -> Any:
        return rr.LineStrips3D if self.dim == 3 else rr.LineStrips2D

    def _strip_batch(self, strips: np.ndarray) -> pa.Array:
        """(S, L, dim) points as S line strips of L points, one Arrow array built from numpy
        at once: the SDK's own conversion loops over the strips in Python (a third of a
        flush's time at n = 7).  The SDK takes an Arrow array of its own type as it is (its
        ``_ARROW_DATATYPE``, private: rerun-sdk is pinned below 0.42, and
        ``tests/test_recorder.py`` checks the array against the SDK's own conversion)."""
        s, length = strips.shape[0], strips.shape[1]
        batch, vec = (
            (rr.components.LineStrip3DBatch, Vec3DBatch)
            if self.dim == 3
            else (rr.components.LineStrip2DBatch, Vec2DBatch)
        )
        offsets = pa.array(np.arange(0, s * length + 1, length, dtype=np.int32))
        inner = vec(np.ascontiguousarray(strips, dtype=np.float32).reshape(-1, self.dim))
        return pa.ListArray.from_arrays(offsets, inner.as_arrow_array(), type=batch._ARROW_DATATYPE)

    def _send_metrics(self, b: _Batch) -> None:
        """``/metrics/<name>``: one scalar series per name of ``METRIC_NAMES``."""
        mets = np.stack([r.metrics for r in b.rows])
        for c, name in enumerate(METRIC_NAMES):
            self.rec.send_columns(
                f"/metrics/{name}",
                indexes=b.index(),
                columns=rr.Scalars.columns(scalars=mets[:, c]),
            )

    def _send_d(self, b: _Batch) -> None:
        """``/agents/d``: every agent's d_ij over fixed pair slots (ids 0..slots-1)."""
        if self.large:
            return
        rows = b.rows
        full = tuple(range(self.slots))
        if all(len(r.ids) == self.slots and tuple(r.ids) == full for r in rows):
            dd = np.stack([r.d for r in rows])
        else:
            dd = np.full((len(rows), self.slots, self.slots), np.nan)
            for a, r in enumerate(rows):
                inside = r.ids < self.slots
                g = r.ids[inside]
                dd[a][np.ix_(g, g)] = r.d[np.ix_(inside, inside)]
        dd = dd[:, self._pair_mask]
        self.rec.send_columns(
            "/agents/d",
            indexes=b.index(),
            columns=rr.Scalars.columns(scalars=dd.ravel()).partition(
                np.full(len(rows), dd.shape[1])
            ),
        )

    def _send_agents(self, b: _Batch) -> None:
        """``/world/agents``: positions every step; colours, labels and radii when they change."""
        points, rows = self._points(), b.rows
        pos = np.concatenate([r.x for r in rows]).astype(np.float32)
        self.rec.send_columns(
            "/world/agents",
            indexes=b.index(),
            columns=points.columns(positions=pos).partition(b.lens),
        )
        sel = np.array([r.new_ids for r in rows])
        if sel.any():
            chosen = [r for r in rows if r.new_ids]
            ids_all = np.concatenate([r.ids for r in chosen])
            colors = np.array([role_color(self.role(int(i))) for i in ids_all], dtype=np.uint8)
            labels = [str(int(i)) for i in ids_all]
            self.rec.send_columns(
                "/world/agents",
                indexes=b.index(sel),
                columns=points.columns(colors=colors, labels=labels).partition(
                    [len(r.ids) for r in chosen]
                ),
            )
        sel = np.array([r.new_pins or r.new_ids for r in rows])
        if sel.any():
            chosen = [r for r in rows if r.new_pins or r.new_ids]
            radii = np.concatenate(
                [np.where(r.pins, 1.6 * AGENT_RADIUS, AGENT_RADIUS) for r in chosen]
            ).astype(np.float32)
            self.rec.send_columns(
                "/world/agents",
                indexes=b.index(sel),
                columns=points.columns(radii=radii).partition([len(r.ids) for r in chosen]),
            )

    def _send_pins(self, b: _Batch) -> None:
        """``/world/pins``: a gold ring under every pinned agent."""
        pin_pos = np.concatenate([r.x[r.pins] for r in b.rows]).astype(np.float32)
        pin_lens = np.array([int(r.pins.sum()) for r in b.rows])
        self.rec.send_columns(
            "/world/pins",
            indexes=b.index(),
            columns=self._points()
            .columns(
                positions=pin_pos.reshape(-1, self.dim),
                radii=np.full(len(pin_pos), PIN_RADIUS, dtype=np.float32),
                colors=np.tile(np.array([[255, 215, 0, 160]], dtype=np.uint8), (len(pin_pos), 1)),
            )
            .partition(pin_lens),
        )

    def _send_edges(self, b: _Batch) -> None:
        """``/world/edges``: the sensing graph's edges {i, j}."""
        edge_pos, edge_lens = _edge_strips(b.rows, self.dim)
        self.rec.send_columns(
            "/world/edges",
            indexes=b.index(),
            columns=self._strips()
            .columns(
                strips=self._strip_batch(edge_pos),
                colors=np.tile(
                    np.array([[160, 160, 160, 200]], dtype=np.uint8), (len(edge_pos), 1)
                ),
                radii=np.full(len(edge_pos), 0.05, dtype=np.float32),
            )
            .partition(edge_lens),
        )

    def _send_trails(self, b: _Batch) -> None:
        """``/world/trails``: every agent's last seconds, on the steps that carry a trail."""
        rows = b.rows
        sel = np.array([r.trail is not None for r in rows])
        if not sel.any():
            return
        chosen = [r for r in rows if r.trail is not None]
        # strips of different lengths (the first seconds) are sent one batch per length
        by_len: dict[int, list[int]] = {}
        for a, r in enumerate(chosen):
            by_len.setdefault(r.trail.shape[1], []).append(a)
        ksel = np.flatnonzero(sel)
        for group in by_len.values():
            tr = np.concatenate([chosen[a].trail for a in group]).astype(np.float32)
            ids_all = np.concatenate([chosen[a].ids for a in group])
            colors = np.array(
                [(*role_color(self.role(int(i))), 110) for i in ids_all], dtype=np.uint8
            )
            self.rec.send_columns(
                "/world/trails",
                indexes=b.index(ksel[group]),
                columns=self._strips()
                .columns(
                    strips=self._strip_batch(tr),
                    colors=colors,
                    radii=np.full(len(tr), 0.04, dtype=np.float32),
                )
                .partition([len(chosen[a].ids) for a in group]),
            )

    def _send_state(self, b: _Batch) -> None:
        """``/state``: the raw state, float64, exact (what ``recorder.readback`` reads)."""
        rows, lens, dim = b.rows, b.lens, self.dim

        def raw(name: str, parts: list[np.ndarray], lengths: np.ndarray) -> Any:
            # a pyarrow array skips the SDK's per-element conversion of a flat numpy array
            return rr.AnyValues.columns(**{name: pa.array(np.concatenate(parts))}).partition(
                lengths
            )

        cols = [
            *raw("ids", [r.ids for r in rows], lens),
            *raw("pins", [r.pins for r in rows], lens),
            *raw("x", [r.x.ravel() for r in rows], lens * dim),
            *raw("v", [r.v.ravel() for r in rows], lens * dim),
        ]
        if self.large:  # the sensed pairs and their d_ij, dhat_ji (world.pairs.SensedPairs)
            plens = np.array([r.pairs.i.size for r in rows])
            cols += [
                # agent ids (the pairs are in the rows' slots: the same when ids are 0..n-1)
                *raw("pair_i", [r.ids[r.pairs.i].astype(np.int32) for r in rows], plens),
                *raw("pair_j", [r.ids[r.pairs.j].astype(np.int32) for r in rows], plens),
                *raw("d", [r.pairs.d for r in rows], plens),
                *raw("dhat", [r.pairs.dhat for r in rows], plens),
            ]
            if any(r.pairs.w is not None for r in rows):  # the trust extension's w_ij
                cols += raw("trust", [pair_trust(r.pairs) for r in rows], plens)
        else:
            cols += [
                *raw("d", [r.d.ravel() for r in rows], lens * lens),
                *raw("dhat", [r.dhat.ravel() for r in rows], lens * lens),
            ]
        if self.trust is not None:  # the trust extension's w_ij, NaN where none
            nan = [np.full(n * n, np.nan) for n in lens]
            ws = [nan[a] if r.w is None else r.w.ravel() for a, r in enumerate(rows)]
            cols += raw("trust", ws, lens * lens)
        self.rec.send_columns("/state", indexes=b.index(), columns=cols)

    def close(self) -> None:
        """Flush everything, log the final heatmap and close the file cleanly: the
        ``closed`` property last (the file is complete), then Rerun's footer if any."""
        if self._closed:
            return
        self.flush()
        last = self._last_sent_k  # the last step in the file: its heatmap is the final one
        if self._heatmap_dirty and last >= 0:
            self._log_heatmap(last)
        self._flush_sinks()
        self.rec.send_property(CLOSED, rr.AnyValues(steps=self.steps_logged))
        self._flush_sinks()
        self._disconnect()
        self._closed = True

    def _flush_sinks(self) -> None:
        """Rerun's flush, which waits until the file (and a viewer) has everything logged.  A
        viewer that is gone, or never was one, costs the live view, never the file: Rerun
        fails the flush for it after writing the file.  So does one that stopped reading
        (frozen, or no viewer at all on its port), which Rerun's flush would wait for without
        end: :meth:`_flush_past_viewer`."""
        try:
            if not self._viewer_on:
                self.rec.flush()
            else:
                self._flush_past_viewer()
        except RuntimeError as e:
            if not self._viewer_error(str(e)):  # not the viewer's client: a real failure
                raise
            if not self._viewer_gone:
                self._viewer_gone = True
                _log.warning(
                    "the viewer at %s: %s; the run goes on to %s", self.live.viewer, e, self.path
                )

    def _flush_past_viewer(self) -> None:
        """Flush, in waits of ``live.stall`` s.  Once neither the viewer took a byte
        (:meth:`LiveStream.viewer_progress`) nor the file grew over a whole wait, the viewer
        stopped reading: its connection is cut (:meth:`LiveStream.cut_viewer`) and the flush
        then fails for it as for a closed viewer.  A flush slow for another reason (the
        file's disk, a viewer on a slow link) is waited for, the viewer kept."""
        if self._wait_past_viewer(lambda: self.rec.flush(timeout_sec=self.live.stall), "a flush"):
            self.rec.flush()  # the viewer cut off: this one fails for it, after the file

    def _disconnect(self) -> None:
        """Rerun's disconnect, which waits for the viewer's answer to the end of the stream
        without end when the viewer stopped reading (everything sent fitted in the buffers,
        so no flush had to wait): in a thread, past a viewer that takes nothing, as a flush."""
        if not self._viewer_on:
            self.rec.disconnect()
            return
        failed: list[RuntimeError] = []

        def disconnect() -> None:
            try:
                self.rec.disconnect()
            except RuntimeError as e:  # raised below, in the caller's thread
                failed.append(e)

        done = threading.Thread(target=disconnect, daemon=True)
        done.start()

        def wait() -> None:
            done.join(self.live.stall)
            if done.is_alive():
                raise RuntimeError("timed out")  # as a flush that did not end says it

        self._wait_past_viewer(wait, "the end of the recording")
        done.join()  # (ended, or ending: a viewer cut off is let go of at once)
        if failed and not self._viewer_error(str(failed[0])):
            raise failed[0]

    def _viewer_error(self, message: str) -> bool:
        """Whether Rerun's error ``message`` is its viewer client's: it names the viewer's
        address, or (once the viewer is cut off) it is the client's flush failing over the
        connection this process shut down, which names no address."""
        return self.live.names_viewer(message) or (
            self._viewer_gone and CUT_CLIENT_FAILED in message
        )

    @property
    def _viewer_on(self) -> bool:
        """Whether a viewer (--connect-viewer) is still streamed to."""
        return self.live.viewer is not None and not self._viewer_gone

    def _wait_past_viewer(self, attempt: Callable[[], None], what: str) -> bool:
        """Run ``attempt`` (which raises a RuntimeError saying "timed out" after
        ``live.stall`` s) until it ends: False.  Once two in a row passed in which the viewer
        took nothing and the file did not grow, cut the viewer off instead: True."""
        said, mark, t0 = False, None, time.monotonic()
        while True:
            try:
                attempt()
                return False
            except RuntimeError as e:
                if "timed out" not in str(e):
                    raise
            now = (self.live.viewer_progress(), self._file_size())
            if now[0] is not None and now == mark and self.live.cut_viewer():
                self._viewer_gone = True
                _log.warning(
                    "the viewer at %s took nothing for %g s (%s waited %.1f s): cut off; the "
                    "run goes on to %s",
                    self.live.viewer,
                    self.live.stall,
                    what,
                    time.monotonic() - t0,
                    self.path,
                )
                return True
            if mark is not None and not said:
                said = True
                why = (
                    "no connection to the viewer found to check (Linux only)"
                    if now[0] is None
                    else "the viewer still takes what it is sent, or the file grows"
                )
                wait = 2 * self.live.stall
                _log.warning("%s has waited %g s (%s); waiting on", what, wait, why)
            mark = now

    def _file_size(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return -1

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Row:
    """One buffered step."""

    __slots__ = ("k", "t", "ids", "new_ids", "new_pins", "x", "v", "pins", "d", "dhat")
    __slots__ += ("metrics", "s", "trail", "pairs", "w")

    def __init__(self, *values: Any) -> None:
        (
            self.k,
            self.t,
            self.ids,
            self.new_ids,
            self.new_pins,
            self.x,
            self.v,
            self.pins,
            self.d,
            self.dhat,
            self.metrics,
            self.s,
        ) = values
        self.trail: np.ndarray | None = None
        self.pairs: SensedPairs | None = None
        self.w: np.ndarray | None = None  # the trust extension's w_ij (recorder/trust_rrd.py)


class _Batch:
    """Steps sent together: their rows, and the two timelines of all or some of them."""

    def __init__(self, rows: list[_Row]) -> None:
        self.rows = rows
        self.ks = np.array([r.k for r in rows], dtype=np.int64)
        self.ts = np.array([r.t for r in rows], dtype=float)
        self.lens = np.array([len(r.ids) for r in rows])

    def index(self, sel: np.ndarray | None = None) -> list[rr.TimeColumn]:
        kk, tt = (self.ks, self.ts) if sel is None else (self.ks[sel], self.ts[sel])
        return [rr.TimeColumn("step", sequence=kk), rr.TimeColumn("time", duration=tt)]


def _edge_strips(rows: list[_Row], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(E, 2, dim) endpoints of every edge {i, j} of every row, and the edge count per row."""
    if rows[0].pairs is not None:  # a large flock: from its sensed pairs
        ends = [(r.x, *r.pairs.edges()) for r in rows]
        parts = [np.stack([x[i], x[j]], axis=1) for x, i, j in ends]
        lens = np.array([i.size for _, i, _ in ends])
        return np.concatenate(parts).reshape(-1, 2, dim), lens
    m = len(rows[0].ids)
    if all(len(r.ids) == m for r in rows):
        adj = np.stack([r.s for r in rows])
        adj = adj & adj.transpose(0, 2, 1) & np.triu(np.ones((m, m), dtype=bool), 1)
        b, i, j = np.nonzero(adj)
        x = np.stack([r.x for r in rows])
        return np.stack([x[b, i], x[b, j]], axis=1), np.bincount(b, minlength=len(rows))
    parts, lens = [], []
    for r in rows:
        i, j = np.nonzero(np.triu(graph(r.s), 1))
        parts.append(np.stack([r.x[i], r.x[j]], axis=1))
        lens.append(len(i))
    return np.concatenate(parts), np.array(lens)
