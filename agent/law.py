"""The flocking law of one agent, pure: no I/O, no transport.

Implements steps 5-7 of the model in ``docs/model.md`` (paper sections III and IV): cohesion
(eq:lj), alignment (eq:Va, eq:align1), pinned navigation (eq:dVn), the neighbour-separation
filter (eq:filter) and the bump-weighted negotiation of d_ij (eq:bump, eq:d_c, eq:dij_feedback).
Equations are named by their labels in ``agree_to_disagree.tex``.  The same :class:`Agent` runs
in-process (``world.runner``) and inside an agent process (``agent.__main__``), so both give
identical numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.config import AgentParams


def norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis, the one formula every module uses for distances."""
    return np.sqrt(np.sum(v * v, axis=-1))


def sigma(z: np.ndarray | float, eps: float) -> np.ndarray | float:
    """sigma-norm of a distance: sigma(z) = (sqrt(1 + eps z^2) - 1) / eps.

    The paper's ||.||_epsilon (below eq:Va) as the spec writes it; see docs/model.md.
    """
    return (np.sqrt(1.0 + eps * np.square(z)) - 1.0) / eps


def rho(a: np.ndarray, h: float) -> np.ndarray:
    """Alignment weight rho_h(a) (paper eq:align1, beta = h).

    1 for a < h; (1 + cos(pi (a - h) / (1 - h))) / 2 for h <= a <= 1; 0 otherwise.
    """
    a = np.asarray(a, dtype=float)
    a1 = a.reshape(-1)
    out = 0.5 * (1.0 + np.cos(np.pi * (a1 - h) / (1.0 - h)))
    out[a1 < h] = 1.0
    out[a1 > 1.0] = 0.0
    return out.reshape(a.shape)


def bump(s: np.ndarray, d_min: float, d_max: float, p: float) -> np.ndarray:
    """Bump function V_i^b(s) (paper eq:bump, with the sign inside the power as in the spec).

    exp(-(lam^2 / (1 - lam^2))^p) for d_min < s < d_max, else 0, with
    lam = 2 (s - (d_min + d_max) / 2) / (d_max - d_min).
    """
    s = np.asarray(s, dtype=float)
    s1 = s.reshape(-1)
    outside = ~((s1 > d_min) & (s1 < d_max))
    lam = 2.0 * (s1 - 0.5 * (d_min + d_max)) / (d_max - d_min)
    lam2 = lam * lam
    lam2[outside] = 0.0  # keeps the power finite where the bump is 0 anyway
    out = np.exp(-((lam2 / (1.0 - lam2)) ** p))
    out[outside] = 0.0
    return out.reshape(s.shape)


def bump_gradient(s: np.ndarray, d_min: float, d_max: float, p: float) -> np.ndarray:
    """dV_i^b / ds (paper eq:bumpgrad), 0 outside (d_min, d_max); used by the review figures."""
    s = np.asarray(s, dtype=float)
    inside = (s > d_min) & (s < d_max)
    lam = np.where(inside, 2.0 * (s - 0.5 * (d_min + d_max)) / (d_max - d_min), 0.0)
    q = lam * lam / (1.0 - lam * lam)
    g = -4.0 * lam * p * q ** (p - 1.0) / ((1.0 - lam * lam) ** 2 * (d_max - d_min))
    return np.where(inside, bump(s, d_min, d_max, p) * g, 0.0)


def cohesion(d: np.ndarray, dist: np.ndarray, rel: np.ndarray, k_c: float) -> np.ndarray:
    """Cohesion terms, one row per neighbour (minus the gradient of paper eq:lj).

    6 k_c (d_ij^6 / D^13 - 1 / D^7) (x_i - x_j) / D: zero at D = d_ij, along x_i - x_j
    (repulsive) below it, towards x_j (attractive) above it.
    """
    mag = 6.0 * k_c * (d**6 / dist**13 - 1.0 / dist**7)
    return (mag / dist)[:, None] * rel


@dataclass
class Observation:
    """What the world tells agent i at step k (model step 4), and nothing else."""

    step: int
    x: np.ndarray  # (dim,)
    v: np.ndarray  # (dim,)
    pinned: bool
    ids: list[int]  # neighbour ids, ascending
    xs: np.ndarray  # (m, dim)
    vs: np.ndarray  # (m, dim)


class Agent:
    """Agent i's law and its per-neighbour memory (d_ij, dhat_ji), model steps 5-7."""

    def __init__(self, agent_id: int, params: AgentParams, ts: float) -> None:
        self.id = agent_id
        self.params = params
        self.ts = ts
        self.d: dict[int, float] = {}  # d_ij, by neighbour id
        self.dhat: dict[int, float] = {}  # dhat_ji, by neighbour id
        p = params
        self._sigma_r = float(sigma(p.r, p.eps))
        self._x_r = np.asarray(p.x_r, dtype=float)
        self._v_r = np.asarray(p.v_r, dtype=float)

    def desired(self, ids: list[int]) -> np.ndarray:
        """d_ij for the given neighbours, remembering d0_i for any never seen (model step 5)."""
        d0 = self.params.d0
        for j in ids:
            if j not in self.d:
                self.d[j] = d0
                self.dhat[j] = d0
        return np.array([self.d[j] for j in ids], dtype=float)

    def step(self, obs: Observation) -> np.ndarray:
        """Command u_i for this observation (model step 6), then negotiation (model step 7)."""
        p = self.params
        u = np.zeros_like(obs.x)
        if obs.ids:
            d = self.desired(obs.ids)
            rel = obs.x - obs.xs
            dist = norm(rel)
            u = u + self.interaction(d, dist, rel, obs.vs - obs.v).sum(axis=0)
            if p.negotiate:
                self.negotiate(obs.ids, d, dist)
        if obs.pinned:
            u = u - (p.k_nx * (obs.x - self._x_r) + p.k_nv * (obs.v - self._v_r))
        return u

    def interaction(
        self, d: np.ndarray, dist: np.ndarray, rel: np.ndarray, dv: np.ndarray
    ) -> np.ndarray:
        """Per-neighbour cohesion plus alignment k_a rho_h(sigma(D)/sigma(r_i)) (v_j - v_i)."""
        p = self.params
        w = p.k_a * rho(sigma(dist, p.eps) / self._sigma_r, p.h)
        return cohesion(d, dist, rel, p.k_c) + w[:, None] * dv

    def negotiate(self, ids: list[int], d: np.ndarray, dist: np.ndarray) -> None:
        """Filter (eq:filter), then bump-weighted descent of d_ij (eq:d_c, eq:dij_feedback).

        dhat_ji += (ts / tau)(D - dhat_ji);  d_ij -= ts k_d V_b(dhat_ji) (d_ij - dhat_ji).
        """
        p = self.params
        dhat = np.array([self.dhat[j] for j in ids], dtype=float)
        dhat = dhat + (self.ts / p.tau) * (dist - dhat)
        vb = bump(dhat, p.d_min, p.d_max, p.p) if p.bump else np.ones_like(dhat)
        d = d - self.ts * p.k_d * vb * (d - dhat)
        for j, dj, hj in zip(ids, d.tolist(), dhat.tolist(), strict=True):
            self.d[j] = dj
            self.dhat[j] = hj

    def memory_rows(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(d_i., dhat_.i) as rows of length n, NaN for never-seen neighbours (export format)."""
        d = np.full(n, math.nan)
        dh = np.full(n, math.nan)
        for j, val in self.d.items():
            if j < n:
                d[j] = val
                dh[j] = self.dhat[j]
        return d, dh
