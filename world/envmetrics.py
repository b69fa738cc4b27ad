"""Metrics of a run with an environment (obstacles, a moving target), defined once.

Per step, on the state at the start of step k (as ``world.metrics``):

- ``obstacle_dist``: the smallest signed distance of any agent to any obstacle's boundary
  (m; < 0 inside an obstacle; inf without obstacles);
- ``collisions``: the number of agents inside an obstacle (signed distance < 0);
- ``track_error``: ||mean x - x_r(k ts)||, the centroid's distance to the target trajectory
  (NaN without a target trajectory).

Kept apart from ``world.metrics.METRIC_NAMES``, whose columns every open-space run, recording
and results file has: these are extra columns of runs with an environment
(``RunResult.extra``, the trials' results).
"""

from __future__ import annotations

import math

import numpy as np

from protocol.environment import Environment
from protocol.geometry import norm

ENV_METRIC_NAMES = ("obstacle_dist", "collisions", "track_error")


def environment_metrics(
    env: Environment, x: np.ndarray, t: float, dim: int
) -> tuple[float, float, float]:
    """(obstacle_dist, collisions, track_error) of the positions ``x`` (n, dim) at time t."""
    if len(x) == 0:
        return (math.inf, 0.0, math.nan)
    clear = env.clearance(x)
    ref = env.reference(t, dim)
    track = math.nan
    if ref is not None:
        track = float(norm(x.mean(axis=0) - np.asarray(ref[0])))
    return (float(clear.min()), float(np.sum(clear < 0.0)), track)


RUN_ENV_COLUMNS = ("obstacle_min", "collisions_max", "track_mean")  # trials' results columns


def environment_series(
    env: Environment, t: np.ndarray, x: np.ndarray, dim: int
) -> dict[str, np.ndarray]:
    """Each step's metrics by name (:data:`ENV_METRIC_NAMES`) of x (K+1, n, dim) at the times
    t; an agent not in the flock at a step (a NaN row, as in a recording) is left out."""
    rows = [
        environment_metrics(env, xk[~np.isnan(xk[:, 0])], float(tk), dim)
        for xk, tk in zip(x, t, strict=True)
    ]
    cols = np.array(rows, dtype=float).reshape(len(rows), len(ENV_METRIC_NAMES))
    return {name: cols[:, c] for c, name in enumerate(ENV_METRIC_NAMES)}


def run_environment_metrics(
    env: Environment, t: np.ndarray, x: np.ndarray, dim: int
) -> dict[str, float]:
    """Over a run (x (K+1, n, dim) at the times t): the smallest obstacle clearance, the most
    agents inside obstacles at once and the mean tracking error over the steps where it is
    defined; NaN where not defined at any step."""
    return summarise(environment_series(env, t, x, dim) if len(t) else {})


def summarise(extra: dict[str, np.ndarray]) -> dict[str, float]:
    """The run's :data:`RUN_ENV_COLUMNS` from its per-step ``extra`` arrays (a RunResult's).

    ``track_mean`` is the mean over the steps with a tracking error (a step without a live
    agent has none, NaN): one such step must not make the whole run's mean NaN."""
    od = extra.get("obstacle_dist")
    col = extra.get("collisions")
    tr = extra.get("track_error")
    obstacles = od is not None and np.isfinite(od).any()
    tracked = np.asarray(tr, dtype=float)[np.isfinite(tr)] if tr is not None else np.zeros(0)
    return {
        "obstacle_min": float(np.min(od)) if obstacles else math.nan,
        "collisions_max": float(np.max(col)) if obstacles else math.nan,
        "track_mean": float(np.mean(tracked)) if tracked.size else math.nan,
    }
