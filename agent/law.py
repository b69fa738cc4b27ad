"""The flocking law of one agent, pure: no I/O, no transport.

Implements steps 5-7 of the model in ``docs/model.md`` (paper sections II and III): cohesion
(eq:lj), alignment (eq:Va, eq:align1), pinned navigation (eq:dVn), the neighbour-separation
filter (eq. filter) and the bump-weighted negotiation of d_ij (eq:bump, eq:d_c, eq:dij_feedback).
Equations are named by their labels in ``agree_to_disagree.tex``.  The same :class:`Agent` runs
in-process (``engine.runner``) and inside an agent process (``agent.process``), so both give
identical numbers.  The order in which every formula is evaluated is part of the model (it
fixes the bits): ``docs/model.md``, "Evaluation order".
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from agent.norms import rho, rho1, sigma, sigma1  # noqa: F401 (the law's names too)
from agent.obstacles import add_beta_terms
from protocol.config import AgentParams
from protocol.observation import Observation

# The law's formulas, in two forms: one scalar function each (``sigma1``, ...), which the agent
# evaluates per neighbour with Python floats (a few neighbours make numpy's per-call overhead
# dominate), and the array form of the same name without the 1 (``sigma``, ...), for the
# batched engine (``engine.batch``), analysis and figures.  Both evaluate in the same order
# ("Evaluation order" in docs/model.md); numpy's pow, exp and cos may differ from the C
# library's in the last bit, so the two forms agree to ~1e-15 relative, not in every bit.


def bump1(s: float, d_min: float, d_max: float, p: float) -> float:
    """Bump function V_i^b(s) (paper eq:bump, with the minus sign outside the power:
    docs/model.md, "Differences from the paper").

    exp(-(lam^2 / (1 - lam^2))^p) for d_min < s < d_max, else 0, with
    lam = 2 (s - (d_min + d_max) / 2) / (d_max - d_min).  Where rounding makes lam^2 = 1
    just inside a bound, or (lam^2 / (1 - lam^2))^p would overflow, it is 0, the limit (and
    what :func:`bump` gives), instead of an exception.
    """
    if not d_min < s < d_max:
        return 0.0
    lam = 2.0 * (s - 0.5 * (d_min + d_max)) / (d_max - d_min)
    lam2 = lam * lam
    den = 1.0 - lam2
    if den <= 0.0:  # s an ulp or so inside a bound, lam rounded to +-1: the limit, 0
        return 0.0
    q = lam2 / den
    if q > 1.0 and p * math.log(q) > 709.0:  # q ** p would overflow; exp(-q ** p) is 0 anyway
        return 0.0
    return math.exp(-(q**p))


def cohesion1(d: float, dist: float, k_c: float) -> float:
    """Cohesion factor over D: minus the gradient the paper states after eq:lj (not eq:lj's
    own gradient: docs/model.md, "Differences from the paper"), divided by D; signed.

    6 k_c (d_ij^6 / D^13 - 1 / D^7) / D, to multiply by x_i - x_j: zero at D = d_ij, along
    x_i - x_j (repulsive) below it, towards x_j (attractive) above it.
    """
    return 6.0 * k_c * (d**6 / dist**13 - 1.0 / dist**7) / dist


def bump(
    s: np.ndarray | float,
    d_min: np.ndarray | float,
    d_max: np.ndarray | float,
    p: np.ndarray | float,
) -> np.ndarray:
    """:func:`bump1` on arrays: V_i^b(s) (paper eq:bump), 0 at and outside the bounds, and
    0 where rounding makes lam^2 >= 1 just inside a bound, as :func:`bump1` (a negative
    1 - lam^2 to a non-integer p was NaN, which the negotiation then kept in d_ij for good)."""
    s = np.asarray(s, dtype=float)
    lam = 2.0 * (s - 0.5 * (d_min + d_max)) / (d_max - d_min)
    lam2 = lam * lam
    den = 1.0 - lam2
    inside = (d_min < s) & (s < d_max) & (den > 0.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        val = np.exp(-((lam2 / den) ** p))  # overflow: exp(-inf) = 0, bump1's 0
    return np.where(inside, val, 0.0)


def bump_gradient(s: np.ndarray, d_min: float, d_max: float, p: float) -> np.ndarray:
    """dV_i^b / ds (paper eq:bumpgrad), 0 outside (d_min, d_max); used by the review figures."""
    s = np.asarray(s, dtype=float)
    inside = (s > d_min) & (s < d_max)
    lam = np.where(inside, 2.0 * (s - 0.5 * (d_min + d_max)) / (d_max - d_min), 0.0)
    q = lam * lam / (1.0 - lam * lam)
    g = -4.0 * lam * p * q ** (p - 1.0) / ((1.0 - lam * lam) ** 2 * (d_max - d_min))
    return np.where(inside, bump(s, d_min, d_max, p) * g, 0.0)


def cohesion_factor(d: np.ndarray, dist: np.ndarray, k_c: np.ndarray | float) -> np.ndarray:
    """:func:`cohesion1` on arrays: 6 k_c (d_ij^6 / D^13 - 1 / D^7) / D, minus the gradient the
    paper states after eq:lj, divided by D (docs/model.md, "Differences from the paper")."""
    return 6.0 * k_c * (d**6 / dist**13 - 1.0 / dist**7) / dist


def cohesion(
    d: np.ndarray, dist: np.ndarray, rel: np.ndarray, k_c: np.ndarray | float
) -> np.ndarray:
    """Cohesion terms (eq:lj, model step 6), one row per neighbour: :func:`cohesion1` times
    x_i - x_j, i.e. minus the gradient of V_i^c stated after eq:lj."""
    return np.asarray(cohesion_factor(d, dist, k_c))[:, None] * rel


def interaction_terms(
    d: np.ndarray,
    dist: np.ndarray,
    rel: np.ndarray,
    dv: np.ndarray,
    k_c: np.ndarray | float,
    k_a: np.ndarray | float,
    eps: np.ndarray | float,
    sigma_r: np.ndarray | float,
    h: np.ndarray | float,
) -> np.ndarray:
    """Array form of the loop body of :meth:`Agent.interaction`, one row per pair (i, j):
    cohesion1(d_ij, D) (x_i - x_j) + k_a rho_h(sigma(D) / sigma(r_i)) (v_j - v_i) (model
    step 6; eq:lj, eq:Va, eq:align1), added per component as one term, as the scalar form.

    ``rel`` = x_i - x_j and ``dv`` = v_j - v_i, (P, dim); the rest (P,) or scalars.  Pairs
    at D = 0 must be left out by the caller (docs/model.md, "D = 0").  Further per-pair
    terms (an obstacle term, a trust weight) are added to these rows by the caller.
    """
    f = cohesion_factor(d, dist, k_c)
    w = k_a * rho(sigma(dist, eps) / sigma_r, h)
    return f[:, None] * rel + w[:, None] * dv


def navigation(
    x: np.ndarray,
    v: np.ndarray,
    x_r: np.ndarray,
    v_r: np.ndarray,
    k_nx: np.ndarray | float,
    k_nv: np.ndarray | float,
) -> np.ndarray:
    """Array form of the pinned agent's navigation (eq:dVn, model step 6), one row per agent:
    k_nx (x_i - x_r) + k_nv (v_i - v_r), which a pinned agent subtracts from u_i."""
    return k_nx * (x - x_r) + k_nv * (v - v_r)


def filtered(dhat: np.ndarray, dist: np.ndarray, a: np.ndarray | float) -> np.ndarray:
    """Array form of the filter eq. filter (model step 7): dhat_ji + (ts / tau)(D - dhat_ji)."""
    return dhat + a * (dist - dhat)


def negotiated(
    d: np.ndarray, dh: np.ndarray, g: np.ndarray | float, vb: np.ndarray | float
) -> np.ndarray:
    """Array form of the explicit Euler step of eq:d_c with the gradient eq:dij_feedback (model
    step 7): d_ij - ts k_d V_b (d_ij - dhat_ji), with the filtered dhat_ji ``dh`` and ``vb``
    the bump of it (eq:bump; 1 with the bump off)."""
    return d - g * vb * (d - dh)


class Agent:
    """Agent i's law and its per-neighbour memory (d_ij, dhat_ji), model steps 5-7."""

    def __init__(self, agent_id: int, params: AgentParams, ts: float) -> None:
        self.id = agent_id
        self.params = params
        self.ts = ts
        self.d: dict[int, float] = {}  # d_ij, by neighbour id
        self.dhat: dict[int, float] = {}  # dhat_ji, by neighbour id
        p = params
        self._sigma_r = sigma1(p.r, p.eps)
        self._x_r = [float(c) for c in p.x_r]
        self._v_r = [float(c) for c in p.v_r]
        self._d_beta = sigma1(p.d_obs, p.eps)  # d_beta = sigma(d') (agent/obstacles.py)

    def step(self, obs: Observation) -> list[float]:
        """Command u_i for this observation (model step 6), then negotiation (model step 7).

        u_i = sum_j [cohesion1(d_ij, D) (x_i - x_j) + k_a rho_h(sigma(D)/sigma(r_i)) (v_j - v_i)]
              - pin_i (k_nx (x_i - x_r) + k_nv (v_i - v_r)),
        summed over the neighbours in id order, component by component: minus the gradients of
        eq:lj (cohesion) and eq:Va (alignment; rho_h is eq:align1's rho_beta, beta = h), less
        eq:dVn (navigation, pin_i = kappa(i)); sensed obstacles' terms (agent/obstacles.py) are
        added before the navigation.
        """
        p = self.params
        x = [float(c) for c in obs.x]
        v = [float(c) for c in obs.v]
        dim = len(x)
        u = [0.0] * dim
        if obs.ids:
            dist = self.interaction(obs.ids, x, v, _rows(obs.xs), _rows(obs.vs), u)
            self.update_memory(obs.ids, dist)
        if obs.bx:  # obstacles sensed: Olfati-Saber's beta-agents (agent/obstacles.py)
            add_beta_terms(
                x, v, _rows(obs.bx), _rows(obs.bv), u, p.k_bx, p.k_bv, p.eps, self._d_beta, p.h_obs
            )
        if obs.pinned:
            x_r, v_r = self._x_r, self._v_r
            if obs.x_r is not None:  # a moving reference, told by the world at this step
                x_r, v_r = _row(obs.x_r), _row(obs.v_r)
            for c in range(dim):
                u[c] = u[c] - (p.k_nx * (x[c] - x_r[c]) + p.k_nv * (v[c] - v_r[c]))
        return u  # Python floats: the wire's form, and no numpy call on the agent's hot path

    def interaction(
        self,
        ids: list[int],
        x: list[float],
        v: list[float],
        xs: list[list[float]],
        vs: list[list[float]],
        u: list[float],
    ) -> list[float]:
        """Add every neighbour's cohesion (eq:lj) and alignment (eq:Va, eq:align1) terms to
        ``u`` (model step 6); returns the D_ij.

        New neighbours get d_ij := d0_i, dhat_ji := d0_i first (model step 5).  A neighbour
        at D = 0 (the same position) adds nothing: x_i - x_j has no direction.
        """
        p = self.params
        d_of, dhat_of, d0 = self.d, self.dhat, p.d0
        k_c, k_a, eps, h, sigma_r = p.k_c, p.k_a, p.eps, p.h, self._sigma_r
        dim = len(x)
        dists = []
        for j, xj, vj in zip(ids, xs, vs, strict=True):
            d = d_of.get(j)
            if d is None:
                d = d_of[j] = d0
                dhat_of[j] = d0
            rel = [x[c] - xj[c] for c in range(dim)]
            q = 0.0
            for r in rel:
                q += r * r
            dist = math.sqrt(q)
            dists.append(dist)
            if dist == 0.0:
                continue  # no direction: no term, and no negotiation (docs/model.md, D = 0)
            f = cohesion1(d, dist, k_c)
            w = k_a * rho1(sigma1(dist, eps) / sigma_r, h)
            for c in range(dim):
                u[c] += f * rel[c] + w * (vj[c] - v[c])
        return dists

    def update_memory(self, ids: list[int], dists: list[float]) -> None:
        """After the command: the negotiation of model step 7, when enabled."""
        if self.params.negotiate:
            self.negotiate(ids, dists)

    def negotiate(self, ids: list[int], dists: list[float]) -> None:
        """Filter (eq. filter), then bump-weighted descent of d_ij (eq:d_c, eq:dij_feedback).

        dhat_ji += (ts / tau)(D - dhat_ji);  d_ij -= ts k_d V_b(dhat_ji) (d_ij - dhat_ji).
        """
        p = self.params
        a = self.ts / p.tau
        g = self.ts * p.k_d
        d_min, d_max, pw, use_bump = p.d_min, p.d_max, p.p, p.bump
        d_of, dhat_of = self.d, self.dhat
        for j, dist in zip(ids, dists, strict=True):
            if dist == 0.0:
                continue  # skipped, as in the command (docs/model.md, D = 0)
            dh = dhat_of[j]
            dh = dh + a * (dist - dh)
            vb = bump1(dh, d_min, d_max, pw) if use_bump else 1.0
            d = d_of[j]
            d_of[j] = d - g * vb * (d - dh)
            dhat_of[j] = dh

    def memory_rows(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(d_i., dhat_.i) as rows of length n, NaN for never-seen neighbours (export format)."""
        d = np.full(n, math.nan)
        dh = np.full(n, math.nan)
        for j, val in self.d.items():
            if j < n:
                d[j] = val
                dh[j] = self.dhat[j]
        return d, dh


def _row(a: Any) -> list[float]:
    """One vector as a list of Python floats."""
    return a.tolist() if isinstance(a, np.ndarray) else [float(c) for c in a]


def _rows(a: Any) -> list[list[float]]:
    """Rows as lists of Python floats (from a numpy array or nested lists)."""
    return a.tolist() if isinstance(a, np.ndarray) else a
