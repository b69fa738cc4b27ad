"""Distances, defined once: every module (world, agents, metrics, scenarios) measures with these.

Pure (numpy only).  The agent's law measures per neighbour with Python floats in the same order
(``agent.law``), so both give the same bits: sqrt of the squares summed in component order.
"""

from __future__ import annotations

import numpy as np


def norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis: sqrt of the squares summed in component order.

    A column at a time (numpy reduces a short axis slowly), so a Python loop over the
    components gives the same bits.
    """
    v = np.asarray(v)
    q = v[..., 0] * v[..., 0]
    for c in range(1, v.shape[-1]):
        q = q + v[..., c] * v[..., c]
    return np.sqrt(q)


def pair_distances(x: np.ndarray) -> np.ndarray:
    """(n, n) D_ij = ||x_i - x_j||: :func:`norm` of every difference, the same bits, built a
    column at a time without the (n, n, dim) array of differences.  ``x`` (n, dim), or
    (B, n, dim) for B steps at once: (B, n, n), each step's own bits."""
    dc = x[..., :, None, 0] - x[..., None, :, 0]
    q = dc * dc
    for c in range(1, x.shape[-1]):
        dc = x[..., :, None, c] - x[..., None, :, c]
        q = q + dc * dc
    return np.sqrt(q)
