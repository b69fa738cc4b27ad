"""The batched engine: B independent flocks of n agents each, stepped as arrays.

The same model as the reference runner (``engine.runner``, ``docs/model.md`` steps 1-8), with
the array form of the law (``agent.law``: ``interaction_terms``, ``navigation``, ``filtered``,
``negotiated``, ``bump``) and of the world (``world.physics``: ``candidate_pairs``,
``pair_geometry``, ``mutual``, ``pair_components``, ``select_pins_rows``, ``integrate_rows``).
All B n agents are rows of one array, flock by flock; pairs never cross flocks.  Sensed pairs
are rows sorted by (i, j), so every sum over neighbours runs in the reference's order.  The
per-pair memory (d_ij, dhat_ji) is kept only for pairs ever seen (:class:`PairMemory`).

The numbers are the reference's to ~1e-12 (numpy's pow, exp and cos may differ from the C
library's in the last bit); ``tests/test_batch.py`` checks every step.  Where it covers the
batch, :func:`run_batch` runs the same step compiled instead (``engine.compiled``, numba:
the scalar law per pair, many steps a call); these methods are the fallback for the rest.
"""

from __future__ import annotations

import math
import mmap
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent import law
from agent.trust import W0
from agent.trust import gate as trust_gate
from engine.environment import BatchEnvironment
from engine.runner import PROGRESS_SECONDS, Progress, ProgressClock, RunResult, StepState
from engine.trust_batch import RESIDUAL_CELL_BYTES, RESIDUAL_CELLS, BatchTrust, weighted_terms
from protocol.config import ConfigError
from protocol.geometry import norm, pair_distances
from runconfig.kinds import HONEST, kind_params
from runconfig.run import RunConfig
from world import physics
from world.envmetrics import ENV_METRIC_NAMES
from world.metrics import METRIC_NAMES
from world.pairs import SensedPairs, recorded, sparse, sparse_export

DENSE_MEMORY_MAX = 4_000_000  # pair slots (B n^2) up to which the memory is a flat array
PAIR_MEAN_MAX_N = 256  # pair_mean (all n(n-1)/2 pairs, n^2 per step) up to this n, else NaN
BLOCK_MIN_FLOCKS = 8  # small flocks: from this many flocks, broadcast instead of gather (CPU time)
SKIN = 2.0  # m: k-d tree candidates reach r + SKIN, reused until an agent moves SKIN / 2


class BatchTooLarge(ConfigError):
    """A batch whose arrays would not fit in the memory available (the message says both)."""


# -- per-pair memory ----------------------------------------------------------------------


class PairMemory:
    """Per-pair state (d_ij, dhat_ji; more named arrays may be added), only for pairs ever
    seen, keyed by the pair's local key (f n + a) n + b for agent a seeing b in flock f.

    Flat arrays over every possible key when B n^2 is small; otherwise sorted keys with their
    values (``np.searchsorted``), so the memory grows with the pairs seen, not with n^2.
    """

    def __init__(self, size: int, names: Sequence[str] = ("d", "dhat")) -> None:
        self.dense = size <= DENSE_MEMORY_MAX
        self.size = size
        if self.dense:
            self.seen = np.zeros(size, dtype=bool)
            self.state = {k: np.full(size, math.nan) for k in names}
        else:
            self.keys = np.zeros(0, dtype=np.int64)
            self.state = {k: np.zeros(0) for k in names}

    def find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(slots, found) of sorted ``keys``: where each is stored, and whether it is."""
        if self.dense:
            return keys, self.seen[keys]
        if self.keys.size == 0:
            return np.zeros(keys.size, dtype=np.int64), np.zeros(keys.size, dtype=bool)
        pos = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
        return pos, self.keys[pos] == keys

    def insert(self, keys: np.ndarray, values: dict[str, np.ndarray]) -> None:
        """Add sorted, new ``keys`` with their initial ``values`` (first sight, model step 5)."""
        if keys.size == 0:
            return
        if self.dense:
            self.seen[keys] = True
            for k, v in values.items():
                self.state[k][keys] = v
            return
        pos = np.searchsorted(self.keys, keys)
        self.keys = np.insert(self.keys, pos, keys)
        for k, v in values.items():
            self.state[k] = np.insert(self.state[k], pos, v)

    def count(self) -> int:
        """Pairs remembered."""
        return int(self.seen.sum()) if self.dense else int(self.keys.size)

    def rows(self, flock: int, n: int, name: str) -> np.ndarray:
        """(n, n) of one flock, NaN where never seen (the export's d and dhat)."""
        lo, hi = flock * n * n, (flock + 1) * n * n
        if self.dense:
            return self.state[name][lo:hi].reshape(n, n).copy()
        a, b = np.searchsorted(self.keys, [lo, hi])
        out = np.full(n * n, math.nan)
        out[self.keys[a:b] - lo] = self.state[name][a:b]
        return out.reshape(n, n)


# -- the agents' parameters as columns ------------------------------------------------------


@dataclass
class Columns:
    """Every agent's parameters as (N,) arrays (rows flock by flock); x_r, v_r (N, dim)."""

    r: np.ndarray
    d0: np.ndarray
    d_min: np.ndarray
    d_max: np.ndarray
    k_c: np.ndarray
    k_a: np.ndarray
    eps: np.ndarray
    h: np.ndarray
    sigma_r: np.ndarray
    k_nx: np.ndarray
    k_nv: np.ndarray
    x_r: np.ndarray
    v_r: np.ndarray
    a: np.ndarray  # ts / tau
    g: np.ndarray  # ts k_d
    p: np.ndarray
    negotiate: np.ndarray  # bool
    bump: np.ndarray  # bool
    honest: np.ndarray  # bool

    def __post_init__(self) -> None:
        self._uniform = {
            name: val[0].item()
            for name, val in vars(self).items()
            if isinstance(val, np.ndarray) and val.ndim == 1 and val.size and (val == val[0]).all()
        }

    def at(self, name: str, rows: np.ndarray) -> np.ndarray | float | bool:
        """Column ``name`` at ``rows``, or its one value when every agent has the same (a
        Python scalar: the same arithmetic, without a gather per pair)."""
        if name in self._uniform:
            return self._uniform[name]
        return getattr(self, name)[rows]

    @classmethod
    def of(cls, configs: Sequence[RunConfig]) -> Columns:
        ts = configs[0].world.ts
        agents = [a for c in configs for a in c.agents]
        roles = [c.role(i) for c in configs for i in range(c.n)]

        def col(f: Callable[..., float], dtype: type = float) -> np.ndarray:
            return np.array([f(a) for a in agents], dtype=dtype)

        return cls(
            r=col(lambda a: a.r),
            d0=col(lambda a: a.d0),
            d_min=col(lambda a: a.d_min),
            d_max=col(lambda a: a.d_max),
            k_c=col(lambda a: a.k_c),
            k_a=col(lambda a: a.k_a),
            eps=col(lambda a: a.eps),
            h=col(lambda a: a.h),
            sigma_r=col(lambda a: law.sigma1(a.r, a.eps)),  # the scalar form: the agent's bits
            k_nx=col(lambda a: a.k_nx)[:, None],
            k_nv=col(lambda a: a.k_nv)[:, None],
            x_r=np.array([a.x_r for a in agents], dtype=float),
            v_r=np.array([a.v_r for a in agents], dtype=float),
            a=col(lambda a: ts / a.tau),
            g=col(lambda a: ts * a.k_d),
            p=col(lambda a: a.p),
            negotiate=col(lambda a: a.negotiate, bool),
            bump=col(lambda a: a.bump, bool),
            honest=np.array([r == HONEST for r in roles], dtype=bool),
        )


# -- the batch --------------------------------------------------------------------------


@dataclass
class Pairs:
    """The sensed pairs of one step (model step 1), sorted by (i, j), and their geometry."""

    i: np.ndarray
    j: np.ndarray
    keys: np.ndarray  # PairMemory keys
    rel: np.ndarray  # x_i - x_j
    dist: np.ndarray  # D_ij
    edge: np.ndarray  # bool: j senses i too (model step 2)
    slot: np.ndarray  # where each pair's memory is (PairMemory.find), before this step
    found: np.ndarray  # bool: remembered (seen before this step)


class Batch:
    """B flocks of n agents (``configs``, one per flock: the same n, world and steps) and
    their state at step k; :meth:`sense` then :meth:`advance` run one step."""

    def __init__(self, configs: Sequence[RunConfig], index: str = "auto") -> None:
        check_batch(configs)
        self.configs = list(configs)
        c0 = configs[0]
        self.B, self.n, self.dim, self.world = len(configs), c0.n, c0.dim, c0.world
        self.N = self.B * self.n
        self.k = 0
        self.x = np.array([r for c in configs for r in c.x0], dtype=float).reshape(self.N, -1)
        self.v = np.array([r for c in configs for r in c.v0], dtype=float).reshape(self.N, -1)
        self.cols = Columns.of(configs)
        agents = [a for c in configs for a in c.agents]
        self.trust = (  # the trust extension (agent/trust.py), when any honest agent has it
            BatchTrust(agents, self.cols.honest, self.world.ts, self.dim)
            if any(a.trust for a in agents)
            else None
        )
        names = ("d", "dhat", "w") if self.trust is not None else ("d", "dhat")
        self.memory = PairMemory(self.B * self.n * self.n, names)
        self.pins = np.zeros(self.N, dtype=bool)
        self.labels = np.arange(self.N)
        if index not in ("auto", "dense", "kdtree"):
            raise ConfigError(f"index must be auto, dense or kdtree, got {index!r}")
        self.index = (
            index if index != "auto" else ("dense" if c0.n <= physics.DENSE_MAX_N else "kdtree")
        )
        if self.index == "dense":
            self._off_diagonal = ~np.eye(self.n, dtype=bool)
            self._all = physics.all_pairs(self.n, self.B)
            self._upper = np.flatnonzero(self._all[0] < self._all[1])  # i < j, as triu
            if self.B >= BLOCK_MIN_FLOCKS:  # the rows i, j of every key (f n + a) n + b
                keys = np.arange(self.B * self.n * self.n)
                self._key_i, self._key_j = (
                    keys // self.n,
                    (keys // self.n**2) * self.n + keys % self.n,
                )
        # pair_mean's pairs i < j, row-major as world.metrics (only where it is computed)
        self._iu = np.triu_indices(self.n if self.n <= PAIR_MEAN_MAX_N else 0, k=1)
        self._all_dist: np.ndarray | None = None  # D of every ordered pair (dense index)
        self._adversaries = self._adversary_rows()
        self._built_x: np.ndarray | None = None  # positions at the last k-d tree build
        cols = self.cols
        self._moves = cols.honest & cols.negotiate  # rows whose d_ij negotiates
        self._filters = self._moves | ~cols.honest  # rows whose dhat_ji is filtered
        self.x_r0 = self.cols.x_r[:: self.n] if self.n else np.zeros((self.B, self.dim))
        self.env = BatchEnvironment(configs)  # obstacles, moving target, per-agent limits

    def _adversary_rows(self) -> list[tuple[int, object, int, int]]:
        """(row, kind's parameters, seed, id) of every adversary."""
        out = []
        for f, c in enumerate(self.configs):
            for i in range(c.n):
                if c.role(i) != HONEST:
                    out.append(
                        (f * self.n + i, kind_params(c.role(i), c.adversary_params(i)), c.seed, i)
                    )
        return out

    def sense(self) -> Pairs:
        """Model steps 1-3 at step k: the sensed pairs and edges; pins when k % period == 0."""
        x, r, n = self.x, self.cols.r, self.n
        if self.index == "dense" and self.B >= BLOCK_MIN_FLOCKS:  # all flocks at once
            rel_all, self._dist_all = physics.block_geometry(x, n)
            keep = (self._dist_all < r.reshape(self.B, n, 1)) & self._off_diagonal
            keys = np.flatnonzero(keep)  # (f n + a) n + b, ascending: sorted by (i, j)
            i, j = np.take(self._key_i, keys), np.take(self._key_j, keys)
            rel = np.stack([np.take(c, keys) for c in rel_all], axis=1)
            dist = np.take(self._dist_all, keys)
        else:
            i, j = self._all if self.index == "dense" else self._candidates()
            rel, dist = physics.pair_geometry(x, i, j)
            self._all_dist = dist if self.index == "dense" else None
            keep = np.flatnonzero(dist < self.cols.at("r", i))
            i, j, rel, dist = (np.take(a, keep, axis=0) for a in (i, j, rel, dist))
            keys = i * n + (j - (i // n) * n)  # (f n + a) n + b
        edge = physics.mutual(dist, self.cols.at("r", j))
        e = np.flatnonzero(edge)
        ie, je = np.take(i, e), np.take(j, e)
        self.deg = np.bincount(ie, minlength=self.N)
        self.labels = physics.pair_components(ie, je, self.N, self.index == "dense")
        if self.k % self.world.pin_period == 0:
            self.pins = physics.select_pins_rows(self.deg, self.labels)
        slot, found = self.memory.find(keys)
        return Pairs(i, j, keys, rel, dist, edge, slot, found)

    def _candidates(self) -> tuple[np.ndarray, np.ndarray]:
        """The k-d tree's candidate pairs within max r_i + SKIN, rebuilt only once an agent
        has moved more than SKIN / 2 since the last build (a Verlet list: any pair within
        r_i now was within r_i + SKIN then, so the exact test sees every sensed pair)."""
        moved = self._built_x is None or float(norm(self.x - self._built_x).max()) > SKIN / 2
        if moved:
            self._cand = physics.candidate_pairs(self.x, self.cols.r, self.n, SKIN)
            self._built_x = self.x.copy()
        return self._cand

    def separations(self) -> np.ndarray:
        """(N,) s(k ts) of every adversary (NaN for honest agents)."""
        s = np.full(self.N, math.nan)
        t = self.k * self.world.ts
        for row, kind, seed, i in self._adversaries:
            s[row] = kind.at(t, seed, i)
        return s

    def advance(self, pr: Pairs) -> None:
        """Model steps 5-8 from the pairs of :meth:`sense`: memory, command, negotiation,
        integration; then k += 1."""
        c, mem = self.cols, self.memory
        i, slot, found = pr.i, pr.slot, pr.found
        s = self.separations() if self._adversaries else None
        new = ~found
        if new.any():  # model step 5: first sight, d_ij = dhat_ji = d0_i (s(t) if adversary)
            init = (
                c.d0[i[new]] if s is None else np.where(c.honest[i[new]], c.d0[i[new]], s[i[new]])
            )
            values = {"d": init, "dhat": init}
            if self.trust is not None:
                values["w"] = np.full(init.size, W0)
            mem.insert(pr.keys[new], values)
            if not mem.dense:
                slot, _ = mem.find(pr.keys)
        d_all = mem.state["d"]
        if s is not None:  # an adversary keeps d_ij := s(t) for every neighbour
            adv = ~c.honest[i]
            d_all[slot[adv]] = s[i[adv]]
        # the beta-agents sensed at step k, for the command and the trust extension's T4
        sensed = self.env.sensed(self.x, self.v) if self.env.env.obstacles else None
        if self.trust is not None:  # eq. T1 of the trust extension, before the command
            self.trust.update(self.k, self.v, i, pr.j, found, slot, mem.state)
            near = None if sensed is None else self.env.nearest(self.N, sensed)
            self.trust.remember(self.k, self.x, self.v, i, pr.j, near)
        u = self.command(pr, slot, sensed)
        self.negotiate(pr, slot)
        self.x, self.v = physics.integrate_rows(
            self.x, self.v, u, self.world, self.env.u_lim, self.env.v_lim
        )
        self.k += 1

    def command(self, pr: Pairs, slot: np.ndarray, sensed: list | None = None) -> np.ndarray:
        """Model step 6: u (N, dim), cohesion (eq:lj) and alignment (eq:Va, eq:align1) summed
        over the neighbours in id order, then the obstacles' terms (``sensed``: their
        beta-agents, when already found) and navigation (eq:dVn)."""
        c, x, v = self.cols, self.x, self.v
        i, j, dist, rel, slot = _nonzero(pr.dist, pr.i, pr.j, pr.dist, pr.rel, slot)
        d = self.memory.state["d"][slot]
        terms = law.interaction_terms(
            d, dist, rel, np.take(v, j, axis=0) - np.take(v, i, axis=0),
            c.at("k_c", i), c.at("k_a", i), c.at("eps", i), c.at("sigma_r", i), c.at("h", i),
        )  # fmt: skip
        if self.trust is not None:  # eq. T2: trusted terms, safety repulsion otherwise
            t = np.flatnonzero(self.trust.on[i])
            w = trust_gate(self.memory.state["w"][slot[t]])
            terms[t] = weighted_terms(
                terms[t], w, dist[t], rel[t], self.trust.d_s[i[t]], c.at("k_c", i[t])
            )
        u = np.empty_like(v)
        for col in range(self.dim):  # bincount adds in input order: the neighbours' order
            u[:, col] = np.bincount(i, weights=terms[:, col], minlength=self.N)
        if self.env.env.obstacles:
            u = self.env.add_beta_terms(u, x, v, sensed)
        p = np.flatnonzero(self.pins)  # rows, then take: cheaper than seven boolean masks
        if p.size:
            ref = self.env.reference(self.k)
            if ref is None:
                x_r, v_r = np.take(c.x_r, p, axis=0), np.take(c.v_r, p, axis=0)
            else:
                x_r, v_r = ref
            xp, vp, kx, kv = (np.take(a, p, axis=0) for a in (x, v, c.k_nx, c.k_nv))
            u[p] = np.take(u, p, axis=0) - law.navigation(xp, vp, x_r, v_r, kx, kv)
        return u

    def negotiate(self, pr: Pairs, slot: np.ndarray) -> None:
        """Model step 7 for the pairs with D != 0: the filter (eq. filter) for honest agents
        negotiating and for adversaries; the bump-weighted (eq:bump) d_ij update, the Euler step
        of eq:d_c with eq:dij_feedback, for honest agents negotiating."""
        c, moves, filters = self.cols, self._moves, self._filters
        i, sl, dist = _nonzero(pr.dist, pr.i, slot, pr.dist)
        if not filters.all():
            sel = filters[i]
            i, sl, dist = i[sel], sl[sel], dist[sel]
        if i.size == 0:
            return
        d_all, dh_all = self.memory.state["d"], self.memory.state["dhat"]
        dh = law.filtered(dh_all[sl], dist, c.at("a", i))
        im, dhm, slm = i, dh, sl
        if not moves.all():
            move = moves[i]
            im, dhm, slm = i[move], dh[move], sl[move]
        if im.size:
            use = c.at("bump", im)
            vb: np.ndarray | float = 1.0
            if use is not False:
                bump = law.bump(dhm, c.at("d_min", im), c.at("d_max", im), c.at("p", im))
                vb = bump if use is True else np.where(use, bump, 1.0)
            if self.trust is not None:  # eq. T3: untrusted neighbours leave the negotiation
                on = self.trust.on[im]
                w = trust_gate(self.memory.state["w"][np.where(on, slm, 0)])
                vb = vb * np.where(on, w, 1.0)
            d_all[slm] = law.negotiated(d_all[slm], dhm, c.at("g", im), vb)
        dh_all[sl] = dh

    # -- metrics (world.metrics.step_metrics, per flock) ------------------------------------

    def metrics(self, pr: Pairs) -> np.ndarray:
        """(B, len(METRIC_NAMES)): :func:`world.metrics.step_metrics` of every flock, on the
        state at the start of step k with the memories before its first sightings."""
        B, n, mem, c = self.B, self.n, self.memory, self.cols
        fi = pr.i // n
        out = np.full((B, len(METRIC_NAMES)), math.nan)
        e = np.flatnonzero(pr.edge & (pr.i < pr.j))
        ef, ed = np.take(fi, e), np.take(pr.dist, e)
        ne = np.bincount(ef, minlength=B)
        esum = np.bincount(ef, weights=ed, minlength=B)
        has = ne > 0
        emin, emax = np.full(B, math.nan), np.full(B, math.nan)
        if ed.size:  # the edges are sorted by flock: one segment each
            starts = (np.cumsum(ne) - ne)[has]
            emin[has] = np.minimum.reduceat(ed, starts)
            emax[has] = np.maximum.reduceat(ed, starts)
        seen = np.flatnonzero(pr.found)
        slot, fs = np.take(pr.slot, seen), np.take(fi, seen)
        err = np.abs(np.take(mem.state["dhat"], slot) - np.take(mem.state["d"], slot))
        nerr = np.bincount(fs, minlength=B)
        serr = np.bincount(fs, weights=err, minlength=B)
        rslot, rfound = mem.find(pr.j * n + (pr.i - fi * n))
        d_ji = np.full(rfound.size, math.nan)
        d_ji[rfound] = mem.state["d"][rslot[rfound]]
        with np.errstate(invalid="ignore"):
            outside = (d_ji < c.at("d_min", pr.i)) | (d_ji > c.at("d_max", pr.i))
        col = METRIC_NAMES.index
        out[:, col("edges")] = ne
        roots = np.flatnonzero(self.labels == np.arange(self.N))  # one per component
        out[:, col("components")] = np.bincount(roots // n, minlength=B)
        out[:, col("pins")] = self.pins.reshape(B, n).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[:, col("edge_mean")] = np.where(has, esum / ne, math.nan)
            out[:, col("sep_error")] = np.where(nerr > 0, serr / nerr, math.nan)
        out[:, col("edge_min")] = emin
        out[:, col("edge_max")] = emax
        out[:, col("pair_mean")] = self.pair_mean()
        out[:, col("violations")] = np.bincount(np.take(fi, np.flatnonzero(outside)), minlength=B)
        out[:, col("max_speed")] = norm(self.v).reshape(B, n).max(axis=1)
        # the sum over each flock's agents in id order, as world.metrics' x.sum(axis=0), with
        # the agents axis outermost (a strided reduction over a few rows is slow)
        xs = np.ascontiguousarray(self.x.reshape(B, n, self.dim).transpose(1, 0, 2)).sum(axis=0)
        out[:, col("centroid_dist")] = norm(xs / n - self.x_r0)
        return out

    def pair_mean(self) -> np.ndarray:
        """(B,) mean of D over all unordered pairs of each flock (the metric ``pair_mean``);
        NaN for n = 1 and for n > PAIR_MEAN_MAX_N (n^2 per step: left out of large flocks)."""
        B, n = self.B, self.n
        if n < 2 or n > PAIR_MEAN_MAX_N:
            return np.full(B, math.nan)
        iu = self._iu
        if self.index == "dense" and self.B >= BLOCK_MIN_FLOCKS:
            return self._dist_all[:, iu[0], iu[1]].sum(axis=1) / iu[0].size
        if self._all_dist is not None:  # every ordered pair's D from sense: those with i < j
            up = np.take(self._all_dist, self._upper).reshape(B, iu[0].size)
            return up.sum(axis=1) / iu[0].size
        x = self.x.reshape(B, n, self.dim)
        return np.array([pair_distances(x[f])[iu].sum() / iu[0].size for f in range(B)])

    # -- one flock's state, as the reference's StepState --------------------------------

    def flock_state(self, f: int, pr: Pairs, mets: np.ndarray) -> StepState:
        """Flock f's state at the start of step k as :class:`engine.runner.StepState`: dense
        (n, n) arrays up to ``world.pairs.DENSE_PAIRS_MAX_N`` agents, above it the sensed
        pairs only (``StepState.pairs``, :class:`world.pairs.SensedPairs`)."""
        n, lo = self.n, f * self.n
        x, v = self.x[lo : lo + n].copy(), self.v[lo : lo + n].copy()
        a, b = np.searchsorted(pr.i, [lo, lo + n])  # the pairs are sorted by i
        pins, mt = self.pins[lo : lo + n].copy(), tuple(float(m) for m in mets[f])
        if sparse(n):
            return StepState(
                self.k, self.k * self.world.ts, x, v, pins, None, None, None, None, mt,
                pairs=self.flock_pairs(pr, a, b, lo),
            )  # fmt: skip
        s = np.zeros((n, n), dtype=bool)
        s[pr.i[a:b] - lo, pr.j[a:b] - lo] = True
        d, dh = self.memory.rows(f, n, "d"), self.memory.rows(f, n, "dhat")
        w = self.trust_rows(f)
        return StepState(
            self.k, self.k * self.world.ts, x, v, pins, s, pair_distances(x), d, dh, mt, w=w,
        )  # fmt: skip

    def flock_pairs(self, pr: Pairs, a: int, b: int, lo: int) -> SensedPairs:
        """Pairs a:b of ``pr`` (one flock's, rows from ``lo``) with their memory before this
        step's first sightings (NaN for a pair first seen now), local ids."""
        state, found, slot = self.memory.state, pr.found[a:b], pr.slot[a:b]
        d, dh = np.full(b - a, math.nan), np.full(b - a, math.nan)
        d[found], dh[found] = state["d"][slot[found]], state["dhat"][slot[found]]
        w = None
        if self.trust is not None:  # w_ij as trust_rows: NaN where unseen or without trust
            w = np.full(b - a, math.nan)
            w[found] = state["w"][slot[found]]
            w[~self.trust.on[pr.i[a:b]]] = math.nan
        return SensedPairs(
            pr.i[a:b] - lo, pr.j[a:b] - lo, pr.dist[a:b].copy(), d, dh, pr.edge[a:b].copy(), w
        )

    def trust_rows(self, f: int) -> np.ndarray | None:
        """Flock f's (n, n) trust w_ij (NaN where never seen and in rows without trust), or
        None without the trust extension."""
        if self.trust is None:
            return None
        w = self.memory.rows(f, self.n, "w")
        w[~self.trust.on[f * self.n : (f + 1) * self.n]] = math.nan
        return w


def _nonzero(dist: np.ndarray, *arrays: np.ndarray) -> list[np.ndarray]:
    """``arrays`` at the pairs with D != 0 (docs/model.md, "D = 0": such a neighbour adds no
    term and is not negotiated with); the arrays themselves when there is none, as usual."""
    nz = dist != 0.0
    if nz.all():
        return list(arrays)
    idx = np.flatnonzero(nz)
    return [np.take(a, idx, axis=0) for a in arrays]


def check_batch(configs: Sequence[RunConfig]) -> None:
    """Refuse a batch that is empty or whose flocks differ in n, world or steps."""
    if not configs:
        raise ConfigError("a batch needs at least one run")
    c0 = configs[0]
    if c0.n < 1:
        raise ConfigError("a batch needs n >= 1")
    for c in configs[1:]:
        if c.n != c0.n or c.world != c0.world or c.steps != c0.steps:
            raise ConfigError(
                "every run of a batch must have the same n, world parameters and steps "
                f"(got n {c.n} vs {c0.n}, steps {c.steps} vs {c0.steps})"
            )


def needed_bytes(
    flocks: int,
    n: int,
    dim: int,
    steps: int,
    record: bool,
    record_every: int = 1,
    trust: bool = False,
) -> int:
    """Estimated peak memory of :func:`run_batch`, bytes: the state, the candidate pairs and
    the memory (about 20 neighbours per agent at most), plus the recorded arrays (every
    ``record_every``-th step; (n, n) d, dhat up to DENSE_PAIRS_MAX_N agents, else sparse).
    ``trust``: with the trust extension, whose w_ij is one more column of the memory and of
    the recorded arrays, and which keeps the previous step's state and pairs (eq. T1)."""
    rows = flocks * n
    cand = flocks * n * (n - 1) if n <= physics.DENSE_MAX_N else rows * 40
    work = rows * dim * 8 * 8 + cand * (dim + 6) * 8 * 3
    cols = 3 if trust else 2  # d, dhat (and w): float64 each
    dense_mem = flocks * n * n <= DENSE_MEMORY_MAX
    mem = flocks * n * n * (8 * cols + 1) if dense_mem else rows * 40 * (8 * cols + 8)
    if trust:
        work += rows * dim * 16 + cand * 16  # x, v and the pairs (i, j) of the step before
        deg = min(n - 1, 40)  # each pair's residual has a column block of 2 deg + 2
        cells = min(RESIDUAL_CELLS, flocks * n * deg * (2 * deg + 2))  # a chunk at a time
        work += cells * RESIDUAL_CELL_BYTES
    kept = steps // max(1, record_every) + 2
    # ~20 sensed pairs an agent at most
    per_pair = n * 40 * (8 * cols + 8) if sparse(n) else n * n * 8 * cols
    rec = flocks * kept * (per_pair + n * dim * 16 + n) if record else 0
    return int(work + mem + rec + flocks * (steps + 1) * len(METRIC_NAMES) * 8)


def small_pages(shape: tuple[int, ...]) -> np.ndarray:
    """``np.zeros(shape)`` in ordinary pages: numpy advises transparent huge pages for large
    arrays, and on a machine whose memory is fragmented each first touch of a huge page may
    wait for the kernel to compact memory (the 264 MB of metrics of 1,000 flocks x 3,000
    steps: 5-7 s of first touches, against 0.1-0.3 s in 4 KiB pages, measured here)."""
    size = int(np.prod(shape)) * 8
    if size < 1 << 22:
        return np.zeros(shape)
    return np.frombuffer(mmap.mmap(-1, size), dtype=float).reshape(shape)  # zeroed by the OS


def run_batch(
    configs: Sequence[RunConfig],
    record: bool = True,
    on_step: Callable[[int, Batch, Pairs, np.ndarray], None] | None = None,
    progress: Callable[[Progress], None] | None = None,
    index: str = "auto",
    memory_limit: int | None = None,
    record_every: int = 1,
    kernel: str = "auto",
    on_step_every: int = 1,
    threads: int | None = None,
) -> list[RunResult]:
    """Run B flocks (one ``RunConfig`` each) ``steps`` steps together; one RunResult each.

    ``record=False`` keeps only the metrics; ``on_step(k, batch, pairs, metrics)`` sees every
    step (``batch.flock_state(f, pairs, metrics)`` gives a flock's StepState); ``progress``
    is called about every second; ``memory_limit`` (bytes) refuses a batch whose estimate is
    above it with :class:`BatchTooLarge`, before any step.  ``record_every`` K keeps the
    arrays of every K-th step and the last (``world.pairs.recorded``; their steps in
    ``extra["k"]``, the metrics stay every step's); a large flock (``world.pairs.sparse``)
    keeps its sensed pairs (``world.pairs.sparse_export``, in ``extra``), d and dhat None.
    ``kernel``: "compiled" (``engine.compiled``: the step in numba, many steps a call),
    "numpy" (:class:`Batch`'s own methods) or "auto", compiled where it covers the batch
    (``engine.compiled.ineligible``); ``on_step_every`` K calls ``on_step`` only at the
    steps ``world.pairs.recorded(k, steps, K)`` (the compiled step runs whole in between);
    ``threads``: the compiled step's threads over the flocks (``engine.compiled.threads_for``:
    by default every CPU from 64 flocks on; the same numbers with any).
    """
    check_batch(configs)
    c0 = configs[0]
    B, n, dim, steps = len(configs), c0.n, c0.dim, c0.steps
    every = int(record_every)
    if every < 1:
        raise ConfigError(f"record_every must be >= 1, got {record_every}")
    trust = any(a.trust for c in configs for a in c.agents)
    need = needed_bytes(B, n, dim, steps, record, every, trust)
    if memory_limit is not None and need > memory_limit:
        raise BatchTooLarge(
            f"a batch of {B} flock(s) of n = {n}, {steps} steps{' recorded' if record else ''} "
            f"needs about {need / 2**30:.1f} GiB; {memory_limit / 2**30:.1f} GiB available "
            "(fewer flocks or steps, a larger record_every, or record=False / no export)"
        )
    batch = Batch(configs, index=index)
    step: Batch | Any = batch
    if kernel != "numpy":
        from engine.compiled import choose  # numba (a dependency): imported when asked for

        step = choose(batch, kernel, Pairs, threads) or batch
    ks = [k for k in range(steps + 1) if recorded(k, steps, every)] if record else []
    shape, big = len(ks), sparse(n)
    xs, vs = np.zeros((B, shape, n, dim)), np.zeros((B, shape, n, dim))
    pins = np.zeros((B, shape, n), dtype=bool)
    dn = 0 if big else n
    ds, dhs = np.zeros((B, shape, dn, dn)), np.zeros((B, shape, dn, dn))
    kept: list[list[SensedPairs]] = [[] for _ in range(B)]
    # trust w_ij a recorded step (a dense flock's: a large one's is in its pairs, pair_w)
    ws = np.zeros((B, shape, n, n)) if record and batch.trust is not None and not big else None
    mets = small_pages((B, steps + 1, len(METRIC_NAMES)))
    envm = np.zeros((B, steps + 1, len(ENV_METRIC_NAMES))) if c0.environment else None
    clock = ProgressClock(progress, steps, B)
    row = 0
    hook_every = max(1, int(on_step_every))

    def visible(k: int) -> bool:  # a step Python sees: the last, recorded or hooked
        return (
            k == steps
            or (record and recorded(k, steps, every))
            or (on_step is not None and recorded(k, steps, hook_every))
        )

    ahead = [k for k in range(steps + 1) if visible(k)] if step is not batch else []
    chunk, at, k = 8, 0, 0  # whole compiled steps a call, doubled while calls are short
    while True:
        if ahead and k < ahead[at]:  # the compiled step, up to the next step seen
            upto = min(ahead[at], k + chunk)
            c_at = time.perf_counter()
            step.run(k, upto, mets)
            if time.perf_counter() - c_at < PROGRESS_SECONDS / 4:
                chunk *= 2
            k = upto
        else:
            at += bool(ahead)
            pr = step.sense()
            mets[:, k] = m = step.metrics(pr)
            if envm is not None:
                envm[:, k] = batch.env.metrics(batch.x, k)
            if record and recorded(k, steps, every):
                xs[:, row] = batch.x.reshape(B, n, dim)
                vs[:, row] = batch.v.reshape(B, n, dim)
                pins[:, row] = batch.pins.reshape(B, n)
                for f in range(B):
                    if big:
                        lo = f * n
                        a, b = np.searchsorted(pr.i, [lo, lo + n])
                        kept[f].append(batch.flock_pairs(pr, a, b, lo).compact())
                    else:
                        ds[f, row] = batch.memory.rows(f, n, "d")
                        dhs[f, row] = batch.memory.rows(f, n, "dhat")
                        if ws is not None:
                            ws[f, row] = batch.trust_rows(f)
                row += 1
            if on_step is not None and recorded(k, steps, hook_every):
                on_step(k, batch, pr, m)
            if k == steps:
                break
            step.advance(pr)
            k += 1
        clock.step(k)
    clock.end()
    t = np.arange(steps + 1) * c0.world.ts
    out = []
    for f, c in enumerate(configs):
        extra = {"k": np.asarray(ks, dtype=np.int64)} if record and every > 1 else {}
        if envm is not None:  # per step, as the metrics (issue 16)
            extra.update({nm: envm[f, :, col] for col, nm in enumerate(ENV_METRIC_NAMES)})
        if ws is not None:
            extra["trust"] = ws[f]
        if record and big:
            extra.update(sparse_export(kept[f]))
        d, dh = (None, None) if big else (ds[f], dhs[f])
        out.append(RunResult(c, t, xs[f], vs[f], pins[f], d, dh, mets[f], extra))
    return out


def run(
    config: RunConfig,
    record: bool = True,
    on_step: Callable[[StepState], None] | None = None,
    progress: Callable[[Progress], None] | None = None,
    index: str = "auto",
    memory_limit: int | None = None,
    record_every: int = 1,
    kernel: str = "auto",
) -> RunResult:
    """One flock with the batched engine: the interface of :func:`engine.runner.run`;
    ``on_step`` sees the recorded steps (every ``record_every``-th and the last)."""

    def each(k: int, batch: Batch, pr: Pairs, m: np.ndarray) -> None:
        if on_step is not None:
            on_step(batch.flock_state(0, pr, m))

    hook = each if on_step is not None else None
    return run_batch(
        [config], record, hook, progress, index, memory_limit, record_every, kernel,
        on_step_every=record_every,
    )[0]  # fmt: skip
