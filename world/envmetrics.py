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
