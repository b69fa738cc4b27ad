"""The trust extension of the law (beyond the paper): agent i weights each neighbour j by a
trust w_ij in [0, 1], driven only by i's own observation, memory and parameters.

``docs/model.md``, section "Trust (beyond the paper)", states the model; in short, at step k,
before the command (model step 6) and with the observation of steps k - 1 and k:

- **evidence** e_ij in [0, 1], the larger of two, each with its own switch. With
  ``trust_residual`` on (the default), from the *motion residual*: j's observed acceleration a_j
  = (v_j(k) - v_j(k-1)) / ts is compared with every acceleration an honest neighbour following
  i's own law could have had at step k - 1, seen from i: the sum over the agents l that i saw at
  k - 1 (and i itself) within r_i of j of c_l (x_j - x_l) + k_a rho_h(sigma(D_jl) / sigma(r_i))
  (v_l - v_j), where c_l ranges over [min(cohesion1(d_lo, D_jl), f_s), max(cohesion1(d_hi,
  D_jl), f_s)] (i's own bounds, :func:`bounds_of`, stand in for j's unknown d_jl: cohesion1
  increases with d; f_s = :func:`safety1`, the repulsion j keeps to a neighbour it distrusts),
  with or without j's pinned navigation. The residual res_ij is the distance from a_j to that
  set (:func:`residual1`, a box-constrained least squares solved approximately, by SWEEPS = 3
  coordinate-descent sweeps: an upper bound, docs/model.md "What it guarantees"); e = clip(res
  / a_0 - 1, 0, 1). A neighbour at the speed limit v_w (``trust_speed``, a parameter of its own,
  not read from the world's v_max) had its velocity clipped: then v_j(k-1) + ts u_j = lam v_j(k)
  with lam >= 1, and the set gains that ray. With ``trust_distance`` on (the default), from the
  *distance*: e = clip((d_min_i - delta - dhat_ji) / delta, 0, 1), none while j keeps at least
  d_min_i - delta (:func:`distance_evidence1`, docs/model.md T0b; dhat_ji moves only with the
  negotiation: with ``negotiate`` off it stays d0_i and this evidence never fires). Where j was
  not seen at k - 1 (or may have felt an obstacle, T4) the residual is not computed and only
  the distance counts.
- **trust** (eq. T1 of docs/model.md): w <- clip(w + ts ((1 - e)(1 - w) / T_r - e w / T_d), 0, 1);
  w = 1 on first sight, kept by neighbour id and never forgotten; unchanged while there is no
  evidence to compute (no residual and the distance evidence off).
- **command** (eq. T2): with omega_ij = max(0, 2 w_ij - 1) (:func:`gate1`), each neighbour's
  cohesion and alignment are scaled by omega_ij, and (1 - omega_ij) times a repulsion-only
  cohesion at the safety distance d_s is added (zero for D >= d_s), so distrust never removes
  the repulsion that prevents collisions.
- **negotiation** (eq. T3): d_ij -= ts k_d V_b omega_ij (d_ij - dhat_ji): untrusted neighbours
  leave the negotiation; d_ij stays a convex combination, inside [d_min_i, d_max_i].

Each formula has a scalar form (``...1``, Python floats, what :class:`TrustAgent` runs) and an
array form of the same name without the 1 (what ``engine.batch`` runs), in the same order.
"""

from __future__ import annotations

import math

import numpy as np

from agent.law import Agent, _rows, bump1, cohesion1, rho1, sigma1
from protocol.config import AgentParams
from protocol.geometry import norm
from protocol.observation import Observation

SWEEPS = 3  # coordinate-descent sweeps of the residual's box-constrained least squares
W0 = 1.0  # trust on first sight
CLIPPED = 1.0 - 1e-9  # a neighbour at this fraction of v_w is taken as clipped to v_w


# -- scalar forms --------------------------------------------------------------------------


def evidence1(res: float, tol: float) -> float:
    """Evidence e in [0, 1] from a residual: clip(res / a_0 - 1, 0, 1) (docs/model.md, T0)."""
    return min(1.0, max(0.0, res / tol - 1.0))


def distance_evidence1(dh: float, d_min: float, delta: float) -> float:
    """Distance evidence: clip((d_min_i - delta - dhat_ji) / delta, 0, 1): none while j is
    at least d_min_i - delta away, full from d_min_i - 2 delta (j stays too close)."""
    return min(1.0, max(0.0, (d_min - delta - dh) / delta))


def trust_update1(w: float, e: float, a_r: float, a_d: float) -> float:
    """eq. T1: w + (1 - e)(1 - w) a_r - e w a_d, clipped to [0, 1] (a_r = ts / T_r,
    a_d = ts / T_d)."""
    return min(1.0, max(0.0, w + ((1.0 - e) * (1.0 - w) * a_r - e * w * a_d)))


def gate1(w: float) -> float:
    """The weight the law gives a neighbour of trust w: omega = max(0, 2 w - 1) (eq. T2), so
    a distrusted neighbour (w < 0.5) is ignored but for the safety repulsion."""
    return max(0.0, 2.0 * w - 1.0)


def safety1(dist: float, d_s: float, k_c: float) -> float:
    """Repulsion-only cohesion factor at the safety distance: cohesion1(d_s, D) for D < d_s,
    else 0 (it is >= 0 there: along x_i - x_j)."""
    return cohesion1(d_s, dist, k_c) if dist < d_s else 0.0


def residual1(
    target: list[float], es: list[list[float]], lo: list[float], hi: list[float]
) -> float:
    """min over c_l in [lo_l, hi_l] of ||target - sum_l c_l e_l||, by SWEEPS coordinate-descent
    sweeps from c_l = clip(0, lo_l, hi_l), l in order (an upper bound of the minimum)."""
    dim = len(target)
    res = list(target)
    cs = []
    for e, a, b in zip(es, lo, hi, strict=True):
        c = min(b, max(a, 0.0))
        cs.append(c)
        for k in range(dim):
            res[k] = res[k] - c * e[k]
    for _ in range(SWEEPS):
        for m, e in enumerate(es):
            q = 0.0
            g = 0.0
            for k in range(dim):
                q += e[k] * e[k]
                g += res[k] * e[k]
            if q == 0.0:
                continue  # a zero column (equal velocities): nothing to move
            c = cs[m]
            cn = min(hi[m], max(lo[m], c + g / q))
            dc = cn - c
            for k in range(dim):
                res[k] = res[k] - dc * e[k]
            cs[m] = cn
    s = 0.0
    for r in res:
        s += r * r
    return math.sqrt(s)


def dist1(a: list[float], b: list[float]) -> float:
    """||a - b||: sqrt of the squares summed in component order (``protocol.geometry.norm``'s
    bits, with Python floats)."""
    q = 0.0
    for c in range(len(a)):
        r = a[c] - b[c]
        q += r * r
    return math.sqrt(q)


def nearest1(x: list[float], bx: list[list[float]]) -> float:
    """Distance from x to the nearest of the beta-agents ``bx`` (inf without any): i's nearest
    sensed obstacle."""
    return min((dist1(b, x) for b in bx), default=math.inf)


def obstacle_near1(xi: list[float], xj: list[float], b_near: float, d_obs: float) -> bool:
    """Could j have felt an obstacle at step k - 1 (docs/model.md, T4)?  True while i's
    nearest sensed obstacle was closer than D_ij + d' (i's d' standing in for j's): every
    obstacle within d' of j is within D_ij + d' of i.  j's beta term is not in the residual's
    honest set, so no residual evidence is taken about j then."""
    return b_near < dist1(xi, xj) + d_obs  # False for inf: no obstacle sensed


def bounds_of(p: AgentParams) -> tuple[float, float]:
    """(d_lo, d_hi) = (d_min_i, d_max_i): i's bounds, the stand-in for a neighbour's d_jl."""
    return p.d_min, p.d_max


# -- array forms ---------------------------------------------------------------------------


def evidence(res: np.ndarray, tol: np.ndarray | float) -> np.ndarray:
    """:func:`evidence1` on arrays."""
    return np.minimum(1.0, np.maximum(0.0, res / tol - 1.0))


def distance_evidence(
    dh: np.ndarray, d_min: np.ndarray | float, delta: np.ndarray | float
) -> np.ndarray:
    """:func:`distance_evidence1` on arrays."""
    return np.minimum(1.0, np.maximum(0.0, (d_min - delta - dh) / delta))


def trust_update(
    w: np.ndarray, e: np.ndarray, a_r: np.ndarray | float, a_d: np.ndarray | float
) -> np.ndarray:
    """:func:`trust_update1` on arrays (eq. T1)."""
    return np.minimum(1.0, np.maximum(0.0, w + ((1.0 - e) * (1.0 - w) * a_r - e * w * a_d)))


def obstacle_near(
    xi: np.ndarray, xj: np.ndarray, b_near: np.ndarray, d_obs: np.ndarray | float
) -> np.ndarray:
    """:func:`obstacle_near1` on arrays: xi, xj (P, dim) at k - 1, b_near (P,) (inf: none)."""
    return b_near < norm(xi - xj) + d_obs


def gate(w: np.ndarray) -> np.ndarray:
    """:func:`gate1` on arrays."""
    return np.maximum(0.0, 2.0 * w - 1.0)


def safety(dist: np.ndarray, d_s: np.ndarray | float, k_c: np.ndarray | float) -> np.ndarray:
    """:func:`safety1` on arrays."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        f = 6.0 * k_c * (d_s**6 / dist**13 - 1.0 / dist**7) / dist
    return np.where(dist < d_s, f, 0.0)


# -- the agent -----------------------------------------------------------------------------


class TrustAgent(Agent):
    """:class:`agent.law.Agent` with a trust w_ij per neighbour (the module's doc).

    Keeps, besides d_ij and dhat_ji, ``w`` (w_ij by neighbour id, never forgotten: an id seen
    again, or taken by a newcomer, has the w it had) and the previous step's observation (its
    own state and its neighbours'), which the residual needs.
    """

    def __init__(self, agent_id: int, params: AgentParams, ts: float) -> None:
        super().__init__(agent_id, params, ts)
        self.w: dict[int, float] = {}
        # step k - 1: (k - 1, {id: (x, v)} with our own, distance to our nearest obstacle)
        self._prev: tuple[int, dict[int, tuple[list[float], list[float]]], float] | None = None
        self._wk: list[float] = []

    def step(self, obs: Observation) -> list[float]:
        """Trust update (eq. T1) from this and the previous observation, then the command
        (eq. T2) and the negotiation (eq. T3) with the new weights.

        All or nothing for the trust state: when the step raises (an ArithmeticError on
        nonsense input, which ``agent.process`` catches and rejects the step for), ``w`` and
        the remembered step k - 1 are left as they were before it, so the next step runs as
        if this one had never come (d_ij and dhat_ji as :class:`agent.law.Agent` leaves them).
        """
        x = [float(c) for c in obs.x]
        v = [float(c) for c in obs.v]
        xs = [[float(c) for c in r] for r in _rows(obs.xs)]
        vs = [[float(c) for c in r] for r in _rows(obs.vs)]
        w_before, prev_before = self.w, self._prev
        try:
            self.update_trust(obs.step, obs.ids, x, v, xs, vs)
            snap = {j: (xj, vj) for j, xj, vj in zip(obs.ids, xs, vs, strict=True)}
            snap[self.id] = (x, v)
            self._prev = (obs.step, snap, nearest1(x, _rows(obs.bx)) if obs.bx else math.inf)
            return super().step(obs)
        except Exception:
            self.w, self._prev = w_before, prev_before  # update_trust made a new dict
            raise

    def update_trust(
        self,
        k: int,
        ids: list[int],
        x: list[float],
        v: list[float],
        xs: list[list[float]],
        vs: list[list[float]],
    ) -> None:
        """eq. T1 for every neighbour with evidence this step (new neighbours: w = 1).

        Computed into a new dict, which replaces ``w`` only once every neighbour's is done: a
        residual that raises leaves ``w`` as it was (no w_ij for a neighbour without dhat_ji).
        """
        p = self.params
        a_r, a_d = self.ts / p.trust_recover, self.ts / p.trust_decay
        prev, b_near = None, math.inf
        if self._prev is not None and self._prev[0] == k - 1:
            _, prev, b_near = self._prev
        w_new = dict(self.w)
        for j, vj in zip(ids, vs, strict=True):
            w = w_new.get(j)
            if w is None:
                w_new[j] = W0
                continue
            e = -1.0  # no evidence computed
            if p.trust_distance:
                e = distance_evidence1(self.dhat[j], p.d_min, p.trust_margin)
            if (
                p.trust_residual
                and prev is not None
                and j in prev
                and not obstacle_near1(prev[self.id][0], prev[j][0], b_near, p.d_obs)
            ):
                e = max(e, evidence1(self.residual(j, vj, prev), p.trust_tol))
            if e >= 0.0:
                w_new[j] = trust_update1(w, e, a_r, a_d)
        self.w = w_new

    def residual(
        self, j: int, vj: list[float], prev: dict[int, tuple[list[float], list[float]]]
    ) -> float:
        """res_ij: distance from j's observed acceleration to the set an honest neighbour
        under i's law could produce at step k - 1 (with and without navigation: the min)."""
        p = self.params
        d_lo, d_hi = bounds_of(p)
        xj, vjp = prev[j]
        dim = len(xj)
        target = [(vj[c] - vjp[c]) / self.ts for c in range(dim)]
        es: list[list[float]] = []
        lo: list[float] = []
        hi: list[float] = []
        for m in sorted(prev):
            if m == j:
                continue
            xl, vl = prev[m]
            rel = [xj[c] - xl[c] for c in range(dim)]
            q = 0.0
            for r in rel:
                q += r * r
            dist = math.sqrt(q)
            if dist == 0.0 or dist >= p.r:
                continue
            al = p.k_a * rho1(sigma1(dist, p.eps) / self._sigma_r, p.h)
            fs = safety1(dist, p.trust_safe, p.k_c)
            es.append(rel)  # cohesion along x_j - x_l: w c + (1 - w) f_s, c in [lo, hi]
            lo.append(min(cohesion1(d_lo, dist, p.k_c), fs))
            hi.append(max(cohesion1(d_hi, dist, p.k_c), fs))
            es.append([vl[c] - vjp[c] for c in range(dim)])  # alignment, times w in [0, 1]
            lo.append(0.0)
            hi.append(al)
        q = 0.0
        for c in vj:
            q += c * c
        if math.sqrt(q) >= CLIPPED * p.trust_speed:  # v_j was clipped: v + ts u = lam v_j
            es.append([-c / self.ts for c in vj])  # u = (v_j - v_j(k-1)) / ts + mu v_j / ts
            lo.append(0.0)
            hi.append(math.inf)
        free = residual1(target, es, lo, hi)
        x_r, v_r = self._x_r, self._v_r
        nav = [
            target[c] + (p.k_nx * (xj[c] - x_r[c]) + p.k_nv * (vjp[c] - v_r[c])) for c in range(dim)
        ]
        return min(free, residual1(nav, es, lo, hi))

    def interaction(
        self,
        ids: list[int],
        x: list[float],
        v: list[float],
        xs: list[list[float]],
        vs: list[list[float]],
        u: list[float],
    ) -> list[float]:
        """eq. T2: omega_ij (cohesion + alignment) + (1 - omega_ij) safety repulsion, per
        neighbour, with omega_ij = :func:`gate1` (w_ij) = max(0, 2 w_ij - 1)."""
        p = self.params
        d_of, dhat_of, d0, w_of = self.d, self.dhat, p.d0, self.w
        k_c, k_a, eps, h, sigma_r, d_s = p.k_c, p.k_a, p.eps, p.h, self._sigma_r, p.trust_safe
        dim = len(x)
        dists = []
        self._wk = []
        for j, xj, vj in zip(ids, xs, vs, strict=True):
            d = d_of.get(j)
            if d is None:
                d = d_of[j] = d0
                dhat_of[j] = d0
            wt = gate1(w_of[j])
            self._wk.append(wt)
            rel = [x[c] - xj[c] for c in range(dim)]
            q = 0.0
            for r in rel:
                q += r * r
            dist = math.sqrt(q)
            dists.append(dist)
            if dist == 0.0:
                continue
            f = cohesion1(d, dist, k_c)
            al = k_a * rho1(sigma1(dist, eps) / sigma_r, h)
            fs = safety1(dist, d_s, k_c)
            for c in range(dim):
                u[c] += wt * (f * rel[c] + al * (vj[c] - v[c])) + (1.0 - wt) * (fs * rel[c])
        return dists

    def negotiate(self, ids: list[int], dists: list[float]) -> None:
        """eq. T3: the filter, then d_ij -= ts k_d V_b omega_ij (d_ij - dhat_ji), with the
        omega_ij = :func:`gate1` (w_ij) of this step's command."""
        p = self.params
        a = self.ts / p.tau
        g = self.ts * p.k_d
        d_min, d_max, pw, use_bump = p.d_min, p.d_max, p.p, p.bump
        d_of, dhat_of = self.d, self.dhat
        for j, dist, wt in zip(ids, dists, self._wk, strict=True):
            if dist == 0.0:
                continue
            dh = dhat_of[j]
            dh = dh + a * (dist - dh)
            vb = bump1(dh, d_min, d_max, pw) if use_bump else 1.0
            d = d_of[j]
            d_of[j] = d - g * (vb * wt) * (d - dh)
            dhat_of[j] = dh

    def trust_row(self, n: int) -> np.ndarray:
        """w_i. as a row of length n, NaN for never-seen neighbours (the export's ``trust``)."""
        row = np.full(n, math.nan)
        for j, val in self.w.items():
            if j < n:
                row[j] = val
        return row
