"""The trust extension (``agent/trust.py``) in the batched engine's array form.

:class:`BatchTrust` holds what the trust of every pair needs besides the pair memory's ``w``:
the previous step's positions, velocities and sensed pairs (what each agent saw at k - 1).
``engine.batch.Batch`` calls :meth:`BatchTrust.update` before the command, then weights the
command's pair terms (:func:`weighted_terms`) and the negotiation by omega_ij = max(0, 2 w_ij
- 1) (``agent.trust.gate``, eq. T2), as ``TrustAgent`` does.  Every formula is the array form
of the scalar one in ``agent/trust.py``, evaluated in the same order (the neighbours l of the
residual in ascending id, coordinate-descent sweeps rank by rank), so a flock's w_ij is the
reference's to ~1e-12.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from agent import law, trust
from protocol.geometry import norm

# the residuals' (pairs, columns) cells computed at once: each pair has a column block as long
# as its most-seeing agent's neighbours, so one call over every pair of a dense batch took
# memory cubic in n (361 MB at 40 flocks of n = 30); in chunks, at most about 60 MB
RESIDUAL_CELLS = 1 << 18
RESIDUAL_CELL_BYTES = 240  # the chunk's arrays per cell (measured: 50-60 MB for a full one)


class BatchTrust:
    """Trust state of a batch: rows with trust on, their parameters, and step k - 1."""

    def __init__(self, agents: list[Any], honest: np.ndarray, ts: float, dim: int) -> None:
        self.ts = ts
        self.on = np.array([bool(a.trust) for a in agents], dtype=bool) & honest
        self.residual_on = np.array([bool(a.trust_residual) for a in agents], dtype=bool)
        self.distance_on = np.array([bool(a.trust_distance) for a in agents], dtype=bool)
        self.d_min = np.array([a.d_min for a in agents], dtype=float)
        self.delta = np.array([a.trust_margin for a in agents], dtype=float)

        def col(f: Any) -> np.ndarray:
            return np.array([f(a) for a in agents], dtype=float)

        lohi = [trust.bounds_of(a) for a in agents]
        self.d_lo = np.array([b[0] for b in lohi])
        self.d_hi = np.array([b[1] for b in lohi])
        self.tol = col(lambda a: a.trust_tol)
        self.a_r = col(lambda a: ts / a.trust_recover)
        self.a_d = col(lambda a: ts / a.trust_decay)
        self.d_s = col(lambda a: a.trust_safe)
        self.v_w = col(lambda a: a.trust_speed)
        self.r = col(lambda a: a.r)
        self.k_c = col(lambda a: a.k_c)
        self.k_a = col(lambda a: a.k_a)
        self.eps = col(lambda a: a.eps)
        self.h = col(lambda a: a.h)
        self.sigma_r = col(lambda a: law.sigma1(a.r, a.eps))
        self.k_nx = col(lambda a: a.k_nx)
        self.k_nv = col(lambda a: a.k_nv)
        self.x_r = np.array([a.x_r for a in agents], dtype=float).reshape(len(agents), dim)
        self.v_r = np.array([a.v_r for a in agents], dtype=float).reshape(len(agents), dim)
        self.d_obs = col(lambda a: a.d_obs)
        self.prev: tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.near: np.ndarray | None = None  # step k - 1's distance to the nearest obstacle

    def remember(
        self,
        k: int,
        x: np.ndarray,
        v: np.ndarray,
        i: np.ndarray,
        j: np.ndarray,
        near: np.ndarray | None = None,
    ) -> None:
        """Step k's positions, velocities and sensed pairs (sorted by (i, j)), for step k + 1;
        ``near``: each row's distance to its nearest sensed obstacle (None: no obstacles)."""
        self.prev = (k, x.copy(), v.copy(), i.copy(), j.copy())
        self.near = near

    def update(
        self,
        k: int,
        v: np.ndarray,
        i: np.ndarray,
        j: np.ndarray,
        found: np.ndarray,
        slot: np.ndarray,
        state: dict[str, np.ndarray],
    ) -> None:
        """eq. T1 for the pairs (i, j) of step k (sorted) with trust on; new pairs keep w = 1.

        ``found``: remembered before this step; ``slot``: their place in ``state`` (the pair
        memory's arrays, ``w`` updated in place)."""
        sel = self.on[i] & found
        if not sel.any():
            return
        w_all = state["w"]
        e_all = np.full(i.size, -1.0)  # no evidence computed
        dist_rows = np.flatnonzero(sel & self.distance_on[i])
        if dist_rows.size:
            ip = i[dist_rows]
            e_all[dist_rows] = trust.distance_evidence(
                state["dhat"][slot[dist_rows]], self.d_min[ip], self.delta[ip]
            )
        self._residual_evidence(k, v, i, j, sel, e_all)
        upd = np.flatnonzero(e_all >= 0.0)
        if upd.size:
            ip, sp = i[upd], slot[upd]
            w_all[sp] = trust.trust_update(w_all[sp], e_all[upd], self.a_r[ip], self.a_d[ip])

    def _residual_evidence(
        self,
        k: int,
        v: np.ndarray,
        i: np.ndarray,
        j: np.ndarray,
        sel: np.ndarray,
        e_all: np.ndarray,
    ) -> None:
        """max(e, residual evidence) into ``e_all`` for the pairs seen at k - 1 too."""
        res_rows = sel & self.residual_on[i]
        if not res_rows.any() or self.prev is None or self.prev[0] != k - 1:
            return
        _, xp, vp, pi, pj = self.prev
        n_all = xp.shape[0]
        prev_keys = pi * n_all + pj  # ascending: sorted by (i, j)
        cand = np.flatnonzero(res_rows)
        ck = i[cand] * n_all + j[cand]
        pos = np.minimum(np.searchsorted(prev_keys, ck), max(prev_keys.size - 1, 0))
        seen = (prev_keys[pos] == ck) if prev_keys.size else np.zeros(ck.size, dtype=bool)
        pidx = cand[seen]
        if self.near is not None and pidx.size:  # T4: j may have felt an obstacle: no evidence
            ip = i[pidx]
            near = trust.obstacle_near(xp[ip], xp[j[pidx]], self.near[ip], self.d_obs[ip])
            pidx = pidx[~near]
        if pidx.size == 0:
            return
        # each row's result is its own (padding columns never move): chunks give the same bits
        width = 2 * int(np.bincount(pi).max(initial=0)) + 2 if pi.size else 2
        chunk = max(1, RESIDUAL_CELLS // width)
        res = np.empty(pidx.size)
        for a in range(0, pidx.size, chunk):
            p = pidx[a : a + chunk]
            res[a : a + chunk] = self.residuals(v, xp, vp, pi, pj, i[p], j[p])
        e_all[pidx] = np.maximum(e_all[pidx], trust.evidence(res, self.tol[i[pidx]]))

    def residuals(
        self,
        v: np.ndarray,
        xp: np.ndarray,
        vp: np.ndarray,
        pi: np.ndarray,
        pj: np.ndarray,
        ia: np.ndarray,
        ja: np.ndarray,
    ) -> np.ndarray:
        """res_ij of ``TrustAgent.residual`` for the pairs (ia, ja): their candidates l are
        what ia saw at k - 1 (pairs (pi, pj)) and ia itself, in ascending id."""
        ts = self.ts
        P = ia.size
        n_all = xp.shape[0]
        start = np.searchsorted(pi, np.arange(n_all))
        count = np.bincount(pi, minlength=n_all)
        cnt = count[ia] + 1  # the neighbours i saw at k - 1, and i itself
        tp = np.repeat(np.arange(P), cnt)  # triple -> pair
        off = np.arange(tp.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        own = off == count[ia][tp]  # the last of each pair's block: i itself
        idx = np.minimum(start[ia][tp] + off, max(pj.size - 1, 0))
        tl = np.where(own, ia[tp], pj[idx] if pj.size else 0)
        order = np.lexsort((tl, tp))  # l ascending within each pair
        tp, tl = tp[order], tl[order]
        ti = ia[tp]
        tj = ja[tp]
        rel = xp[tj] - xp[tl]
        dist = norm(rel)
        keep = (tl != tj) & (dist != 0.0) & (dist < self.r[ti])
        tp, tl, ti, tj, rel, dist = (a[keep] for a in (tp, tl, ti, tj, rel, dist))
        vjp = vp[ja]
        target = (v[ja] - vjp) / ts
        al = self.k_a[ti] * law.rho(law.sigma(dist, self.eps[ti]) / self.sigma_r[ti], self.h[ti])
        dv = vp[tl] - vjp[tp]
        fs = trust.safety(dist, self.d_s[ti], self.k_c[ti])
        clo = np.minimum(law.cohesion_factor(self.d_lo[ti], dist, self.k_c[ti]), fs)
        chi = np.maximum(law.cohesion_factor(self.d_hi[ti], dist, self.k_c[ti]), fs)
        # two columns per l, in the scalar form's order: cohesion e_l, then alignment dv_l
        T = tp.size
        tp = np.repeat(tp, 2)
        es = np.empty((2 * T, rel.shape[1]))
        es[0::2], es[1::2] = rel, dv
        lo, hi = np.empty(2 * T), np.empty(2 * T)
        lo[0::2], lo[1::2] = clo, 0.0
        hi[0::2], hi[1::2] = chi, al
        first = np.ones(tp.size, dtype=bool)
        first[1:] = tp[1:] != tp[:-1]
        grp = np.cumsum(first) - 1
        rank = np.arange(tp.size) - np.flatnonzero(first)[grp]
        ncol = np.bincount(tp, minlength=P)
        # a neighbour at the speed limit: the ray of larger commanded accelerations, last
        vj = v[ja]
        cp = np.flatnonzero(norm(vj) >= trust.CLIPPED * self.v_w[ia])
        R = int(max(ncol.max(initial=0), (ncol[cp] + 1).max(initial=0)))
        dim = v.shape[1]
        E = np.zeros((P, R, dim))  # every pair's columns in order, zero-padded
        LO, HI = np.zeros((P, R)), np.zeros((P, R))
        E[tp, rank], LO[tp, rank], HI[tp, rank] = es, lo, hi
        E[cp, ncol[cp]], HI[cp, ncol[cp]] = -vj[cp] / ts, math.inf
        nx = self.k_nx[ia, None] * (xp[ja] - self.x_r[ia])
        nav = target + (nx + self.k_nv[ia, None] * (vjp - self.v_r[ia]))
        both = _box_lsq(
            np.concatenate([target, nav]),
            np.concatenate([E, E]),
            np.concatenate([LO, LO]),
            np.concatenate([HI, HI]),
        )
        return np.minimum(both[:P], both[P:])


def _box_lsq(target: np.ndarray, E: np.ndarray, LO: np.ndarray, HI: np.ndarray) -> np.ndarray:
    """:func:`agent.trust.residual1` for many pairs at once: target (Q, dim), columns E
    (Q, R, dim) in order with their bounds LO, HI (Q, R); zero columns (the padding, equal
    velocities) never move, as in the scalar form."""
    res = target.copy()
    Q, R, dim = E.shape
    c = np.minimum(HI, np.maximum(LO, 0.0))
    for r in range(R):
        res = res - c[:, r, None] * E[:, r]
    zero = np.zeros(Q)
    for _ in range(trust.SWEEPS):
        for r in range(R):
            e = E[:, r]
            qq, g = zero, zero
            for k in range(dim):
                qq = qq + e[:, k] * e[:, k]
                g = g + res[:, k] * e[:, k]
            cr = c[:, r]
            with np.errstate(divide="ignore", invalid="ignore"):
                cn = np.minimum(HI[:, r], np.maximum(LO[:, r], cr + g / qq))
            cn = np.where(qq == 0.0, cr, cn)  # a zero column: nothing to move
            res = res - (cn - cr)[:, None] * e
            c[:, r] = cn
    s = zero
    for k in range(dim):
        s = s + res[:, k] * res[:, k]
    return np.sqrt(s)


def weighted_terms(
    terms: np.ndarray, w: np.ndarray, dist: np.ndarray, rel: np.ndarray, d_s: np.ndarray, k_c: Any
) -> np.ndarray:
    """eq. T2 on the pair terms of ``agent.law.interaction_terms``: omega terms + (1 - omega)
    safety, where the caller passes ``w`` = omega_ij = ``agent.trust.gate`` (w_ij), not w_ij."""
    fs = trust.safety(dist, d_s, k_c)
    return w[:, None] * terms + (1.0 - w)[:, None] * (fs[:, None] * rel)
