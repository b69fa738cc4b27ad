"""Run metrics, defined once: the in-process runner, the world and the recorder all use these.

Per step (state at the start of step k, before its commands): edges, components, pins, mean /
min / max of D over edges, mean of D over all pairs, violations, separation error, max speed and
centroid distance to x_r.  Over a run: settled time.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.geometry import norm
from world.physics import components, graph, pair_components

SETTLE_SPEED = 0.05  # m/s: "at rest" for the settled time
METRIC_NAMES = (
    "edges",
    "components",
    "pins",
    "edge_mean",
    "edge_min",
    "edge_max",
    "pair_mean",
    "violations",
    "sep_error",
    "max_speed",
    "centroid_dist",
)


@dataclass(frozen=True)
class StepMetrics:
    """Metrics of one step; NaN where a quantity is undefined (no edges, one agent)."""

    edges: int
    components: int
    pins: int
    edge_mean: float
    edge_min: float
    edge_max: float
    pair_mean: float
    violations: int
    sep_error: float
    max_speed: float
    centroid_dist: float

    def as_tuple(self) -> tuple[float, ...]:
        return tuple(float(getattr(self, n)) for n in METRIC_NAMES)


class Bounds:
    """(r, d_min, d_max) of the live agents as arrays, rows in ascending id, for
    :func:`world.physics.sense` and :func:`step_metrics`; rebuilt only when the ids change.

    ``params(i)`` gives agent i's :class:`protocol.config.AgentParams`.
    """

    def __init__(self, params: Callable[[int], Any]) -> None:
        self.params = params
        self._ids: tuple[int, ...] | None = None
        self._arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __call__(self, ids: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._arrays is None or ids != self._ids:
            ps = [self.params(i) for i in ids]
            self._arrays = (
                np.array([p.r for p in ps], dtype=float),
                np.array([p.d_min for p in ps], dtype=float),
                np.array([p.d_max for p in ps], dtype=float),
            )
            self._ids = ids
        return self._arrays


def step_metrics(
    x: np.ndarray,
    v: np.ndarray,
    s: np.ndarray,
    dist: np.ndarray,
    pins: np.ndarray,
    d: np.ndarray,
    dhat: np.ndarray,
    d_min: np.ndarray,
    d_max: np.ndarray,
    x_r: np.ndarray,
) -> StepMetrics:
    """Metrics of one step over n agents (rows in ascending id).

    ``s`` and ``dist`` from :func:`world.physics.sense`; ``d[i, j]`` is agent i's d_ij and
    ``dhat[i, j]`` its dhat_ji (NaN where never seen); ``d_min``, ``d_max`` per agent.

    - violations: ordered pairs (i, j) with j in N_i and d_ji outside [d_min_i, d_max_i]
      (paper Fig. 7, dashed); pairs where j has no d_ji yet are not counted.
    - sep_error: mean over j in N_i of |e_ij|, e_ij = dhat_ji - d_ij (paper Fig. 8).
    """
    n = x.shape[0]
    adj = graph(s)
    iu = _upper(n)
    pair_d = dist[iu]
    edge_d = pair_d[adj[iu]]
    d_ji = d.T  # d_ji[i, j] = d[j, i], agent j's desired separation to i
    with np.errstate(invalid="ignore"):
        outside = (d_ji < d_min[:, None]) | (d_ji > d_max[:, None])  # False where NaN
    viol = int(np.count_nonzero(s & outside))
    err = (dhat - d)[s]
    err = np.abs(err[~np.isnan(err)])
    ne = edge_d.size
    return StepMetrics(
        edges=int(ne),
        components=len(components(adj)) if n else 0,
        pins=int(np.count_nonzero(pins)),
        edge_mean=float(edge_d.sum() / ne) if ne else math.nan,
        edge_min=float(edge_d.min()) if ne else math.nan,
        edge_max=float(edge_d.max()) if ne else math.nan,
        pair_mean=float(pair_d.sum() / pair_d.size) if n > 1 else math.nan,
        violations=viol,
        sep_error=float(err.sum() / err.size) if err.size else math.nan,
        max_speed=float(norm(v).max()) if n else 0.0,
        centroid_dist=float(norm(x.sum(axis=0) / n - x_r)) if n else math.nan,
    )


SMALL_GRAPH = 64  # agents a step up to which steps_metrics labels components in numpy


def steps_metrics(
    x: np.ndarray,
    v: np.ndarray,
    s: np.ndarray,
    dist: np.ndarray,
    pins: np.ndarray,
    d: np.ndarray,
    dhat: np.ndarray,
    d_min: np.ndarray,
    d_max: np.ndarray,
    x_r: np.ndarray,
) -> np.ndarray:
    """(B, len(METRIC_NAMES)): :func:`step_metrics` of B steps of the same n agents, each row
    ``step_metrics(...).as_tuple()`` of its step in every bit, at a fraction of the cost of B
    calls (the recorder measures its steps in batches; ``tests/test_metrics.py`` checks the
    bits).

    ``x``, ``v`` (B, n, dim); ``s``, ``dist``, ``d``, ``dhat`` (B, n, n); ``pins`` (B, n);
    ``d_min``, ``d_max`` (n,).  What is elementwise, counted, a minimum or a maximum is done
    for all steps at once; the means are sums of a step's values alone, as in
    :func:`step_metrics` (numpy sums pairwise: a sum over several steps would not be).
    """
    B, n = x.shape[0], x.shape[1]
    col = METRIC_NAMES.index
    out = np.full((B, len(METRIC_NAMES)), math.nan)
    out[:, col("pins")] = np.count_nonzero(pins, axis=1)
    if n == 0:
        out[:, [col("edges"), col("components"), col("violations"), col("max_speed")]] = 0.0
        return out
    adj = s & s.transpose(0, 2, 1)  # graph(s), per step
    iu0, iu1 = _upper(n)
    pair_d, up = dist[:, iu0, iu1], adj[:, iu0, iu1]  # (B, pairs i < j)
    ne = np.count_nonzero(up, axis=1)
    out[:, col("edges")] = ne
    edge_d = pair_d[up]  # every step's edges, one step after the other
    d_ji = d.transpose(0, 2, 1)  # d_ji[b, i, j] = d[b, j, i], agent j's desired separation to i
    with np.errstate(invalid="ignore"):
        outside = (d_ji < d_min[:, None]) | (d_ji > d_max[:, None])  # False where NaN
    out[:, col("violations")] = np.count_nonzero(s & outside, axis=(1, 2))
    e = dhat - d
    ok = s & ~np.isnan(e)
    ce = np.count_nonzero(ok, axis=(1, 2))
    err = np.abs(e[ok])  # every step's |e_ij|, one step after the other
    cum_e = np.cumsum(ne)  # where each step's edges end in edge_d
    ends_e, ends_d = cum_e.tolist(), np.cumsum(ce).tolist()
    means, errs = out[:, col("edge_mean")], out[:, col("sep_error")]  # views: written into
    a = c = 0
    for k in range(B):  # the sums, a step at a time
        if ends_e[k] > a:
            means[k] = edge_d[a : ends_e[k]].sum() / (ends_e[k] - a)
        if ends_d[k] > c:
            errs[k] = err[c : ends_d[k]].sum() / (ends_d[k] - c)
        a, c = ends_e[k], ends_d[k]
    has = ne > 0
    if edge_d.size:
        at = (cum_e - ne)[has]
        out[has, col("edge_min")] = np.minimum.reduceat(edge_d, at)
        out[has, col("edge_max")] = np.maximum.reduceat(edge_d, at)
    if n > 1:
        out[:, col("pair_mean")] = [row.sum() / row.size for row in pair_d]
    b, i, j = np.nonzero(adj)
    lab = pair_components(b * n + i, b * n + j, B * n, n <= SMALL_GRAPH)
    roots = np.flatnonzero(lab == np.arange(B * n))  # one per component
    out[:, col("components")] = np.bincount(roots // n, minlength=B)
    out[:, col("max_speed")] = norm(v).max(axis=1)
    xs = np.array([xk.sum(axis=0) for xk in x])  # as step_metrics sums, a step at a time
    out[:, col("centroid_dist")] = norm(xs / n - x_r)
    return out


@functools.lru_cache(maxsize=64)
def _upper(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the pairs i < j (cached: the same n every step)."""
    return np.triu_indices(n, k=1)


def settled_time(t: np.ndarray, max_speed: np.ndarray, comps: np.ndarray) -> float | None:
    """First time after which max speed < 0.05 m/s and components == 1 hold to the end.

    None if the condition does not hold at the last step.
    """
    ok = (np.asarray(max_speed) < SETTLE_SPEED) & (np.asarray(comps) == 1)
    if ok.size == 0 or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    first = 0 if bad.size == 0 else int(bad[-1]) + 1
    return float(t[first])


class RunSummary:
    """What a run's summary needs of its metrics, kept in constant memory as steps come.

    Equal to :func:`settled_time` over the whole series, the last step's metrics and the
    maximum of ``violations``, without keeping one row per step (a long run would grow).
    """

    def __init__(self) -> None:
        self.steps = 0  # rows seen
        self.first_t: float | None = None  # t of the first row
        self.last: tuple[float, ...] | None = None
        self.violations_max = -math.inf
        self._settled_from: float | None = None  # t of the first row of the current ok run
        self._ok = False
        self._speed = METRIC_NAMES.index("max_speed")
        self._comps = METRIC_NAMES.index("components")
        self._viol = METRIC_NAMES.index("violations")

    def add(self, t: float, metrics: tuple[float, ...]) -> None:
        """One step's metrics (``StepMetrics.as_tuple()``) at time t."""
        v = float(metrics[self._viol])
        if math.isnan(v) or v > self.violations_max:  # a NaN stays, as in np.max
            self.violations_max = v
        self.last = tuple(metrics)
        self.add_motion(t, metrics[self._speed], metrics[self._comps])

    def add_motion(self, t: float, max_speed: float, components: float) -> None:
        """One step's max speed and components alone, at time t: what the settled time needs
        (the world's summary, which has no memories for the other metrics)."""
        ok = bool(max_speed < SETTLE_SPEED and components == 1)
        if ok and not self._ok:
            self._settled_from = float(t)
        self._ok = ok
        if self.first_t is None:
            self.first_t = float(t)
        self.steps += 1

    @property
    def settled(self) -> float | None:
        """:func:`settled_time` of every row added."""
        return self._settled_from if self._ok else None

    def metric(self, name: str) -> float:
        """The last row's value of metric ``name`` (NaN before any row)."""
        return math.nan if self.last is None else float(self.last[METRIC_NAMES.index(name)])


# -- the trust extension's metrics (agent/trust.py; honest agents apart, see study/honest.py) --

DISTRUST = 0.5  # w_ij below this: i distrusts j


def false_distrust(w: np.ndarray, honest: np.ndarray) -> int:
    """Ordered honest pairs (i, j), i != j, with w_ij < 0.5 (NaN, never seen: not counted)."""
    hh = w[np.ix_(honest, honest)]
    with np.errstate(invalid="ignore"):
        return int(np.count_nonzero(hh < DISTRUST))


def distrusted_by_all(w: np.ndarray, s: np.ndarray, honest: np.ndarray, j: int) -> bool:
    """Whether every honest agent that senses j holds w_ij < 0.5 (and at least one senses j)."""
    who = honest & s[:, j]
    who[j] = False
    if not who.any():
        return False
    with np.errstate(invalid="ignore"):
        return bool((w[who, j] < DISTRUST).all())
