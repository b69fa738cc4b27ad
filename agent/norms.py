"""The sigma-norm and the weight rho_h, shared by the law (``agent.law``, which re-exports
them) and its obstacle term (``agent.obstacles``), in two forms: the scalar one (``sigma1``,
``rho1``) on Python floats and the array one (``sigma``, ``rho``), in the same order of
operations (docs/model.md, "Evaluation order").  Pure.
"""

from __future__ import annotations

import math

import numpy as np


def sigma1(z: float, eps: float) -> float:
    """sigma-norm of a distance: sigma(z) = (sqrt(1 + eps z^2) - 1) / eps.

    The paper's ||.||_epsilon (below eq:Va) as the spec writes it; see docs/model.md.
    """
    return (math.sqrt(1.0 + eps * (z * z)) - 1.0) / eps


def rho1(a: float, h: float) -> float:
    """Alignment weight rho_h(a) (paper eq:align1, beta = h).

    1 for a < h; (1 + cos(pi (a - h) / (1 - h))) / 2 for h <= a <= 1; 0 otherwise.
    """
    if a < h:
        return 1.0
    if a <= 1.0:
        return 0.5 * (1.0 + math.cos(math.pi * (a - h) / (1.0 - h)))
    return 0.0


def sigma(z: np.ndarray | float, eps: np.ndarray | float) -> np.ndarray:
    """:func:`sigma1` on arrays (numpy broadcasting), in the same order of operations: the
    sigma-norm standing for the paper's ||.||_epsilon (below eq:Va, unlabelled)."""
    z = np.asarray(z, dtype=float)
    return (np.sqrt(1.0 + eps * (z * z)) - 1.0) / eps


def rho(a: np.ndarray | float, h: np.ndarray | float) -> np.ndarray:
    """:func:`rho1` on arrays: rho_h(a) (paper eq:align1), the same three branches."""
    a = np.asarray(a, dtype=float)
    cos_branch = 0.5 * (1.0 + np.cos(np.pi * (a - h) / (1.0 - h)))
    return np.where(a < h, 1.0, np.where(a <= 1.0, cos_branch, 0.0))
