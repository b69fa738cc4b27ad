"""Per-run metrics of a semi-trust study, honest agents apart (see ``tools/trials.py``).

:class:`HonestTracker` accumulates them over the steps of a live run; :func:`metrics_from_arrays`
computes the same numbers from a run's export arrays (of a recording, say).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from protocol.geometry import norm
from runconfig.roles import honest_mask
from runconfig.run import RunConfig
from world.envmetrics import run_environment_metrics
from world.metrics import (
    METRIC_NAMES,
    distrusted_by_all,
    false_distrust,
    settled_time,
    step_metrics,
)
from world.physics import components, graph, sense

# the metrics of honest agents that would read 0 in a run without any (the others are NaN
# then by their own definition): written NaN, so the table says "-"
HONEST_ONLY = ("honest_viol", "honest_excursion", "false_distrust_end", "false_distrust_max")


class HonestTracker:
    """Accumulates the per-run honest metrics over the steps of one run (see the module doc)."""

    def __init__(self, config: RunConfig) -> None:
        self.h = honest_mask(config)
        self.a = ~self.h
        self.d_min = np.array([a.d_min for a in config.agents])[self.h][:, None]
        self.d_max = np.array([a.d_max for a in config.agents])[self.h][:, None]
        self.viol = 0
        self.excursion = 0.0
        self.closest = math.inf
        self.last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        # honest settling (max honest speed < 0.05 m/s, honest-only graph one component, to
        # the end) and the trust extension's metrics (w: NaN rows where trust is off), as the
        # times of the steps given (a recording's t, which may skip steps, not row x ts)
        self.ok_from: float | None = None
        self.speed_end = math.nan
        self.false_max = 0
        self.false_end = 0
        self.adv_ids = [int(j) for j in np.flatnonzero(self.a)]
        self.distrust_t: dict[int, float] = {}

    def update(
        self,
        t: float,
        s: np.ndarray,
        dist: np.ndarray,
        d: np.ndarray,
        dhat: np.ndarray,
        v: np.ndarray | None = None,
        w: np.ndarray | None = None,
    ) -> None:
        """The step at time ``t``: its sensing S, distances D and memories d, dhat (NaN where
        never seen); with ``v`` the honest settling, with ``w`` (trust, NaN where none) the
        trust metrics."""
        if v is not None and self.h.any():
            self.speed_end = float(norm(v[self.h]).max())
            hh = np.ix_(self.h, self.h)
            ok = self.speed_end < 0.05 and len(components(graph(s)[hh])) == 1
            if not ok:
                self.ok_from = None
            elif self.ok_from is None:
                self.ok_from = t
        if w is not None:
            self.false_end = false_distrust(w, self.h)
            self.false_max = max(self.false_max, self.false_end)
            for j in self.adv_ids:
                if j not in self.distrust_t and distrusted_by_all(w, s, self.h, j):
                    self.distrust_t[j] = t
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
        """The run's honest metrics (study.results.METRIC_COLS); NaN (an empty cell, "-" in
        the table) for those of honest agents when the run has none: 0 violations or 0
        false distrust would read as a result about honest agents that are not there."""
        out: dict[str, Any] = {
            "honest_viol": self.viol,
            "honest_excursion": self.excursion,
            "closest_adv": self.closest if math.isfinite(self.closest) else math.nan,
            "honest_components": math.nan,
            "honest_sep_error": math.nan,
            "honest_settled_time": math.nan if self.ok_from is None else self.ok_from,
            "honest_speed_end": self.speed_end,
            "false_distrust_end": self.false_end,
            "false_distrust_max": self.false_max,
            "distrust_time": (
                max(self.distrust_t[j] for j in self.adv_ids)
                if self.adv_ids and len(self.distrust_t) == len(self.adv_ids)
                else math.nan
            ),
        }
        if not self.h.any():
            out.update(dict.fromkeys(HONEST_ONLY, math.nan))
        if self.last is not None and self.h.any():
            s, d, dhat = self.last
            hh = np.ix_(self.h, self.h)
            out["honest_components"] = len(components(graph(s)[hh]))
            err = (dhat - d)[self.h][s[self.h]]
            err = err[~np.isnan(err)]
            out["honest_sep_error"] = float(np.abs(err).mean()) if err.size else math.nan
        return out


def flock_metrics(t: np.ndarray, mets: np.ndarray) -> dict[str, Any]:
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
    trust: np.ndarray | None = None,
) -> dict[str, Any]:
    """The per-run metrics from a run's export arrays (world/export.py), e.g. of a recording
    (``trust``: the export's (K+1, n, n) trust, when the run has it).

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
        tracker.update(
            float(t[k]), s, dist, d[k], dhat[k], v[k], None if trust is None else trust[k]
        )
    env = run_environment_metrics(config.environment, np.asarray(t), np.asarray(x), config.dim)
    return {**flock_metrics(np.asarray(t), mets), **tracker.result(), **env}
