"""The world, pure: sensing, graph, pins and the double integrator (model steps 1-4 and 8).

No I/O and no transport: the in-process runner and the world process both drive :class:`World`.
Agents are addressed by integer id; the world holds only the live ones, so agents can join and
leave between steps.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from protocol.config import WorldParams
from protocol.environment import Environment
from protocol.geometry import norm, pair_distances
from protocol.observation import Observation


def sense(x: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S, D): S[i, j] iff j != i and D_ij < r_i (eq:connectivity, model step 1); D distances.

    ``x`` (n, dim), or (B, n, dim) for B steps of the same agents: (B, n, n) each."""
    dist = pair_distances(x)
    s = dist < r[:, None]
    if s.ndim == 2:
        np.fill_diagonal(s, False)
    else:
        diag = np.arange(s.shape[-1])
        s[:, diag, diag] = False
    return s, dist


def graph(s: np.ndarray) -> np.ndarray:
    """Adjacency A (paper sec:con, unlabelled; A_ij = 1 iff an edge): an edge {i, j} iff i
    senses j and j senses i (eq:connectivity both ways, model step 2)."""
    return s & s.T


def neighbours(s: np.ndarray) -> list[list[int]]:
    """Row indices of the True entries of each row of ``s``, ascending (adjacency lists)."""
    n = s.shape[0]
    rows, cols = np.nonzero(s)
    counts = np.bincount(rows, minlength=n).tolist()
    flat = cols.tolist()
    out, at = [], 0
    for c in counts:
        out.append(flat[at : at + c])
        at += c
    return out


def components(adj: np.ndarray) -> list[list[int]]:
    """Connected components of ``adj`` as sorted index lists, ordered by their smallest index."""
    nbrs = neighbours(adj)
    seen = [False] * len(nbrs)
    out: list[list[int]] = []
    for start in range(len(nbrs)):
        if seen[start]:
            continue
        comp = [start]
        seen[start] = True
        stack = [start]
        while stack:
            for j in nbrs[stack.pop()]:
                if not seen[j]:
                    seen[j] = True
                    comp.append(j)
                    stack.append(j)
        out.append(sorted(comp))
    return out


def select_pins(adj: np.ndarray) -> np.ndarray:
    """Pin set P = P_d u P_l (paper section II.C, unlabelled; model step 3), as a boolean array.

    In each component the vertex of largest degree Delta_i (eq:degcentrality; ties: the smallest
    index; a lone vertex is pinned), plus every vertex of degree exactly 1.
    """
    deg = adj.sum(axis=1)
    pins = deg == 1
    for comp in components(adj):
        best = comp[int(np.argmax(deg[comp]))]  # argmax returns the first, i.e. smallest id
        pins[best] = True
    return pins


def limit(vec: np.ndarray, bound: float) -> np.ndarray:
    """vec * min(1, bound / ||vec||) (model step 8), a no-op when ||vec|| <= bound: the u_max,
    v_max limits, which are not in the paper (docs/model.md, "Differences from the paper")."""
    n = float(norm(vec))
    if n > bound:
        return vec * (bound / n)
    return vec


class World:
    """True state of every live agent, with the sensor model and physics of the spec.

    State is held as arrays with rows in ascending id (``ids``, ``x``, ``v``, ``r``); agents
    join and leave between steps with :meth:`add` and :meth:`remove`.
    """

    def __init__(self, params: WorldParams, environment: Environment | None = None) -> None:
        self.params = params
        self.environment = environment if environment is not None else Environment()
        self.k = 0
        dim = params.dim
        self._ids: list[int] = []
        self._x = np.zeros((0, dim))
        self._v = np.zeros((0, dim))
        self._r = np.zeros(0)
        # per-agent limits u_max_i, v_max_i (robots that differ); inf: the world's alone
        self._u_lim = np.zeros(0)
        self._v_lim = np.zeros(0)
        self._u_bound = self._v_bound = None  # _bounds of them, set as agents come and go
        self.pins: set[int] = set()

    def __contains__(self, i: int) -> bool:
        return i in self._ids

    def add(
        self,
        i: int,
        x: Iterable[float],
        v: Iterable[float],
        r: float,
        u_max: float = math.inf,
        v_max: float = math.inf,
    ) -> None:
        """Add agent i (it is sensed from the next observation on); ``u_max``, ``v_max`` are
        its own limits u_max_i, v_max_i (the world's u_max, v_max hold as well)."""
        dim = self.params.dim
        xa = np.asarray(x, dtype=float)
        va = np.asarray(v, dtype=float)
        if xa.shape != (dim,) or va.shape != (dim,):
            raise ValueError(f"agent {i}: x and v must have {dim} components")
        if i in self._ids:
            raise ValueError(f"agent {i} is already in the world")
        a = int(np.searchsorted(np.array(self._ids, dtype=int), i))
        self._ids.insert(a, i)
        self._x = np.insert(self._x, a, xa, axis=0)
        self._v = np.insert(self._v, a, va, axis=0)
        self._r = np.insert(self._r, a, float(r))
        self._u_lim = np.insert(self._u_lim, a, float(u_max))
        self._v_lim = np.insert(self._v_lim, a, float(v_max))
        self._u_bound, self._v_bound = _bounds(self._u_lim), _bounds(self._v_lim)

    def remove(self, i: int) -> None:
        """Remove agent i: nobody senses it from the next observation on."""
        if i in self._ids:
            a = self._ids.index(i)
            del self._ids[a]
            self._x = np.delete(self._x, a, axis=0)
            self._v = np.delete(self._v, a, axis=0)
            self._r = np.delete(self._r, a)
            self._u_lim = np.delete(self._u_lim, a)
            self._v_lim = np.delete(self._v_lim, a)
            self._u_bound, self._v_bound = _bounds(self._u_lim), _bounds(self._v_lim)
        self.pins.discard(i)

    @property
    def ids(self) -> list[int]:
        return list(self._ids)

    def arrays(self) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray]:
        """(ids, x, v, r) of the live agents, rows in ascending id (do not modify them)."""
        return list(self._ids), self._x, self._v, self._r

    def sense_step(self) -> tuple[np.ndarray, np.ndarray]:
        """Model steps 1-3 at the current step k: (S, D), and pins recomputed when due.

        Pins are recomputed when k % pin_period == 0, otherwise kept.
        """
        s, dist = sense(self._x, self._r)
        if self.k % self.params.pin_period == 0:
            pins = select_pins(graph(s))
            self.pins = {self._ids[a] for a in np.flatnonzero(pins).tolist()}
        return s, dist

    def observe(self) -> tuple[dict[int, Observation], np.ndarray, np.ndarray]:
        """Model steps 1-4 at the current step k: every live agent's observation.

        Returns (observations by id, sensing matrix S, distances D), rows in ascending id.
        """
        ids, x, v = self._ids, self._x, self._v
        s, dist = self.sense_step()
        obs: dict[int, Observation] = {}
        for a, i in enumerate(ids):
            nb = np.flatnonzero(s[a])
            obs[i] = Observation(
                step=self.k,
                x=x[a],
                v=v[a],
                pinned=i in self.pins,
                ids=[ids[b] for b in nb.tolist()],
                xs=x[nb],
                vs=v[nb],
            )
        if self.environment:
            for i, (bx, bv, ref) in self.surroundings().items():
                o = obs[i]
                o.bx, o.bv = bx, bv
                if ref is not None:
                    o.x_r, o.v_r = ref
        return obs, s, dist

    def surroundings(self) -> dict[int, tuple[list, list, tuple[list, list] | None]]:
        """Per live agent at step k: (bx, bv, reference), its beta-agents (the obstacles
        within its r_i, ``protocol.environment.Environment.sense``) and (x_r(k ts),
        v_r(k ts)) when the run has a target trajectory (else None)."""
        env = self.environment
        bx, bv = env.sense(self._x, self._v, self._r)
        ref = env.reference(self.k * self.params.ts, self.params.dim)
        return {i: (bx[a], bv[a], ref) for a, i in enumerate(self._ids)}

    def integrate(self, commands: Mapping[int, Any]) -> None:
        """Model step 8 for every live agent, then k += 1; a missing command counts as zero.

        Explicit Euler step of eq:dyn (x_i' = v_i, v_i' = u_i), with the limits of :func:`limit`:
        u_i := u_i min(1, u_max / ||u_i||);  x_i += ts v_i;  v_i += ts u_i;
        v_i := v_i min(1, v_max / ||v_i||).  Row-wise, so the same numbers as one at a time.
        """
        ids, dim = self._ids, self.params.dim
        zero = (0.0,) * dim
        got = [c if (c := commands.get(i)) is not None else zero for i in ids]
        u = np.array(got, dtype=float).reshape(len(ids), dim)  # one row per agent, in id order
        self._x, self._v = integrate_rows(
            self._x, self._v, u, self.params, self._u_bound, self._v_bound
        )
        self.k += 1


def integrate_rows(
    x: np.ndarray,
    v: np.ndarray,
    u: np.ndarray,
    p: WorldParams,
    u_lim: np.ndarray | None = None,
    v_lim: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Model step 8 on rows (one per agent): the new (x, v), by the explicit Euler step of
    eq:dyn (x_i' = v_i, v_i' = u_i) with the limits of :func:`limit`.

    u_i := u_i min(1, u_max / ||u_i||);  x_i += ts v_i;  v_i += ts u_i;
    v_i := v_i min(1, v_max / ||v_i||).  Row-wise, so the same numbers as one at a time.
    ``u_lim``, ``v_lim`` (rows): per-agent limits u_max_i, v_max_i; the bound of row i is
    min(u_max, u_max_i) (and likewise v), the world's alone where they are inf.
    """
    u_max: float | np.ndarray = p.u_max
    v_max: float | np.ndarray = p.v_max
    if u_lim is not None and not np.isinf(u_lim).all():
        u_max = np.minimum(p.u_max, u_lim)
    if v_lim is not None and not np.isinf(v_lim).all():
        v_max = np.minimum(p.v_max, v_lim)
    if not (math.isinf(u_max) if isinstance(u_max, float) else np.isinf(u_max).all()):
        u = _limit_rows(u, u_max)
    return x + p.ts * v, _limit_rows(v + p.ts * u, v_max)


def _bounds(lim: np.ndarray) -> np.ndarray | None:
    """Per-agent limits for :func:`integrate_rows`, None when every one is inf (the common
    case: the world's limits alone)."""
    return None if not lim.size or lim.min() == math.inf else lim


def _limit_rows(vec: np.ndarray, bound: float | np.ndarray) -> np.ndarray:
    """:func:`limit` applied to every row (``bound`` one for all, or one per row)."""
    n = norm(vec)
    over = n > bound
    if over.any():
        vec = vec.copy()
        b = bound[over] if isinstance(bound, np.ndarray) else bound
        vec[over] = vec[over] * (b / n[over])[:, None]
    return vec


# -- the array form, for many agents (and many flocks) at once: engine.batch ---------------
#
# Agents are rows 0..N-1 in blocks of n, one block per flock (flock f holds rows f n ..
# f n + n - 1, local ids 0..n-1); pairs never cross blocks, so flocks never sense each other.
# A sensed pair (i, j) is a row of the arrays ``i``, ``j`` (global rows), sorted by (i, j): the
# order in which agent i visits its neighbours (ascending id), so sums over j are in that order.

DENSE_MAX_N = 40  # flocks up to this n test every pair; larger ones a k-d tree (measured)


def pair_geometry(x: np.ndarray, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x_i - x_j, D_ij) for the pairs (i, j): :func:`protocol.geometry.norm`, the same bits
    as :func:`sense` and the agent's own distance."""
    rel = np.take(x, i, axis=0) - np.take(x, j, axis=0)  # take: 3x a fancy index's speed
    return rel, norm(rel)


def block_geometry(x: np.ndarray, n: int) -> tuple[list[np.ndarray], np.ndarray]:
    """(rel, D) of every ordered pair within each block of n rows: rel[c][f, a, b] is
    component c of x_a - x_b, one contiguous (B, n, n) array per component, and D (B, n, n)
    the squares summed in component order and rooted, as :func:`protocol.geometry.norm` (the
    same bits as :func:`pair_geometry`), by broadcasting instead of a gather per pair."""
    xb = x.reshape(-1, n, x.shape[1])
    rel = [xb[:, :, None, c] - xb[:, None, :, c] for c in range(x.shape[1])]
    q = rel[0] * rel[0]
    for r in rel[1:]:
        q = q + r * r
    return rel, np.sqrt(q)


def all_pairs(n: int, flocks: int) -> tuple[np.ndarray, np.ndarray]:
    """Every ordered pair (i, j), i != j, within each block of n rows, sorted by (i, j)."""
    a, b = np.nonzero(~np.eye(n, dtype=bool))
    off = (np.arange(flocks, dtype=np.int64) * n)[:, None]
    return (off + a).ravel(), (off + b).ravel()


def candidate_pairs(
    x: np.ndarray, r: np.ndarray, n: int, skin: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Ordered pairs (i, j) within each block with D_ij <= max r of the block + ``skin`` (and
    a little more), sorted by (i, j): a superset of the sensed pairs, from one k-d tree per
    flock (``scipy.spatial.cKDTree.query_pairs``).  The exact test D_ij < r_i is the
    caller's; the list stays a superset while no agent has moved more than skin / 2."""
    from scipy.spatial import cKDTree

    out_i, out_j = [], []
    for f in range(x.shape[0] // n):
        lo = f * n
        xf = x[lo : lo + n]
        reach = float(r[lo : lo + n].max()) + skin
        reach = reach * (1.0 + 1e-9) + 1e-9  # the tree's own distance may round the other way
        pr = cKDTree(xf).query_pairs(reach, output_type="ndarray").astype(np.int64)
        keys = np.sort(np.concatenate([pr[:, 0] * n + pr[:, 1], pr[:, 1] * n + pr[:, 0]]))
        out_i.append(keys // n + lo)
        out_j.append(keys % n + lo)
    if not out_i:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_i), np.concatenate(out_j)


def mutual(dist: np.ndarray, r_j: np.ndarray) -> np.ndarray:
    """(P,) bool: the sensed pair (i, j) is a graph edge (A_ij = 1, the adjacency of sec:con,
    unlabelled), j also senses i (model step 2):
    D_ji < r_j, and D_ji is D_ij in every bit (x_j - x_i is -(x_i - x_j) exactly)."""
    return dist < r_j


def pair_components(i: np.ndarray, j: np.ndarray, rows: int, small: bool) -> np.ndarray:
    """(rows,) the smallest row of every agent's component in the graph of the edges (i, j)
    (both directions listed).  ``small`` (flocks of a few agents, short paths): min-label
    propagation with pointer jumping in numpy; otherwise
    ``scipy.sparse.csgraph.connected_components`` (a few ms for 10,000 agents)."""
    rows_ = np.arange(rows)
    if small:
        lab = rows_.copy()
        while True:
            new = lab.copy()
            np.minimum.at(new, i, lab[j])
            new = new[new]
            if np.array_equal(new, lab):
                return lab
            lab = new
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(i.size, dtype=np.int8), (i, j)), shape=(rows, rows)).tocsr()
    ncomp, lab = connected_components(g, directed=False)
    low = np.full(ncomp, rows)
    np.minimum.at(low, lab, rows_)
    return low[lab]


def select_pins_rows(deg: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Array form of :func:`select_pins` (paper section II.C, unlabelled; model step 3), from
    each agent's degree Delta_i (eq:degcentrality) and component label: in each component the
    largest degree (ties: the smallest row, which is the smallest id), a lone agent included,
    plus every agent of degree exactly 1."""
    rows = np.arange(deg.size)
    order = np.lexsort((rows, -deg, labels))
    first = np.ones(order.size, dtype=bool)
    first[1:] = labels[order][1:] != labels[order][:-1]
    pins = deg == 1
    pins[order[first]] = True
    return pins
