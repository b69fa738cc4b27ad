"""The world, pure: sensing, graph, pins and the double integrator (model steps 1-4 and 8).

No I/O and no transport: the in-process runner and the world process both drive :class:`World`.
Agents are addressed by integer id; the world holds only the live ones, so agents can join and
leave between steps.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from agent.law import Observation, norm
from protocol.config import WorldParams


def sense(x: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S, D): S[i, j] iff j != i and D_ij < r_i (eq:connectivity, model step 1); D distances."""
    dist = norm(x[:, None, :] - x[None, :, :])
    s = dist < r[:, None]
    np.fill_diagonal(s, False)
    return s, dist


def graph(s: np.ndarray) -> np.ndarray:
    """Adjacency A: an edge {i, j} iff i senses j and j senses i (model step 2)."""
    return s & s.T


def components(adj: np.ndarray) -> list[list[int]]:
    """Connected components of ``adj`` as sorted index lists, ordered by their smallest index."""
    n = adj.shape[0]
    seen = np.zeros(n, dtype=bool)
    out: list[list[int]] = []
    for start in range(n):
        if seen[start]:
            continue
        comp = [start]
        seen[start] = True
        stack = [start]
        while stack:
            i = stack.pop()
            for j in np.flatnonzero(adj[i] & ~seen).tolist():
                seen[j] = True
                comp.append(j)
                stack.append(j)
        out.append(sorted(comp))
    return out


def select_pins(adj: np.ndarray) -> np.ndarray:
    """Pin set P = P_d u P_l (paper section II.C, model step 3), as a boolean array.

    In each component the vertex of largest degree (ties: the smallest index; a lone vertex is
    pinned), plus every vertex of degree exactly 1.
    """
    deg = adj.sum(axis=1)
    pins = deg == 1
    for comp in components(adj):
        best = comp[int(np.argmax(deg[comp]))]  # argmax returns the first, i.e. smallest id
        pins[best] = True
    return pins


def limit(vec: np.ndarray, bound: float) -> np.ndarray:
    """vec * min(1, bound / ||vec||) (model step 8), a no-op when ||vec|| <= bound."""
    n = float(norm(vec))
    if n > bound:
        return vec * (bound / n)
    return vec


class World:
    """True state of every live agent, with the sensor model and physics of the spec."""

    def __init__(self, params: WorldParams) -> None:
        self.params = params
        self.k = 0
        self.x: dict[int, np.ndarray] = {}
        self.v: dict[int, np.ndarray] = {}
        self.r: dict[int, float] = {}
        self.pins: set[int] = set()

    def add(self, i: int, x: Iterable[float], v: Iterable[float], r: float) -> None:
        """Add agent i (it is sensed from the next observation on)."""
        xa = np.asarray(x, dtype=float)
        va = np.asarray(v, dtype=float)
        if xa.shape != (self.params.dim,) or va.shape != (self.params.dim,):
            raise ValueError(f"agent {i}: x and v must have {self.params.dim} components")
        self.x[i], self.v[i], self.r[i] = xa, va, float(r)

    def remove(self, i: int) -> None:
        """Remove agent i: nobody senses it from the next observation on."""
        self.x.pop(i, None)
        self.v.pop(i, None)
        self.r.pop(i, None)
        self.pins.discard(i)

    @property
    def ids(self) -> list[int]:
        return sorted(self.x)

    def arrays(self) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray]:
        """(ids, x, v, r) of the live agents, rows in ascending id."""
        ids = self.ids
        dim = self.params.dim
        if not ids:
            return ids, np.zeros((0, dim)), np.zeros((0, dim)), np.zeros(0)
        x = np.stack([self.x[i] for i in ids])
        v = np.stack([self.v[i] for i in ids])
        r = np.array([self.r[i] for i in ids])
        return ids, x, v, r

    def observe(self) -> tuple[dict[int, Observation], np.ndarray, np.ndarray]:
        """Model steps 1-4 at the current step k: every live agent's observation.

        Returns (observations by id, sensing matrix S, distances D), rows in ascending id.
        Pins are recomputed when k % pin_period == 0, otherwise kept.
        """
        ids, x, v, r = self.arrays()
        s, dist = sense(x, r)
        if self.k % self.params.pin_period == 0:
            pins = select_pins(graph(s))
            self.pins = {ids[a] for a in np.flatnonzero(pins).tolist()}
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
        return obs, s, dist

    def integrate(self, commands: Mapping[int, np.ndarray]) -> None:
        """Model step 8 for every live agent, then k += 1; a missing command counts as zero."""
        ts = self.params.ts
        u_max, v_max = self.params.u_max, self.params.v_max
        for i in self.ids:
            u = commands.get(i)
            u = np.zeros(self.params.dim) if u is None else np.asarray(u, dtype=float)
            if not math.isinf(u_max):
                u = limit(u, u_max)
            self.x[i] = self.x[i] + ts * self.v[i]
            self.v[i] = limit(self.v[i] + ts * u, v_max)
        self.k += 1
