"""The batched engine's environment (``engine.batch``): obstacles, the moving reference and
per-agent limits as arrays over every agent of every flock (issue 16).

The same model as the reference (``world.physics.World.observe`` and ``integrate``,
``agent.law.Agent.step``): each obstacle in the run's order gives every agent its beta-agent
(``protocol.environment.beta_agents``), sensed within the agent's own r_i, whose term
(``agent.obstacles.beta_terms``) is added to u_i after the neighbours' terms, obstacle by
obstacle; a target trajectory replaces x_r, v_r for the pinned agents; u_max_i, v_max_i bound
each row in ``world.physics.integrate_rows``.  Every flock of a batch has the same environment
(trials run one scenario over seeds).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from agent.norms import sigma1
from agent.obstacles import beta_terms
from protocol.config import ConfigError
from protocol.environment import beta_agents
from protocol.geometry import norm
from runconfig.run import RunConfig


class BatchEnvironment:
    """Arrays of the environment of B flocks of n agents (rows flock by flock)."""

    def __init__(self, configs: Sequence[RunConfig]) -> None:
        env = configs[0].environment
        if any(c.environment != env for c in configs[1:]):
            raise ConfigError("every run of a batch must have the same obstacles and target")
        self.env = env
        self.n, self.dim, self.ts = configs[0].n, configs[0].dim, configs[0].world.ts
        agents = [a for c in configs for a in c.agents]

        def col(name: str) -> np.ndarray:
            return np.array([getattr(a, name) for a in agents], dtype=float)

        self.r = col("r")
        self.k_bx, self.k_bv, self.eps, self.h_obs = (
            col(name) for name in ("k_bx", "k_bv", "eps", "h_obs")
        )
        self.d_beta = np.array([sigma1(a.d_obs, a.eps) for a in agents])  # the agent's bits
        u_lim, v_lim = col("u_max_i"), col("v_max_i")
        self.u_lim = None if np.isinf(u_lim).all() else u_lim
        self.v_lim = None if np.isinf(v_lim).all() else v_lim

    def add_beta_terms(
        self, u: np.ndarray, x: np.ndarray, v: np.ndarray, sensed: list | None = None
    ) -> np.ndarray:
        """u (N, dim) plus every sensed beta-agent's term: the beta-agents of every obstacle
        (``sensed``: :meth:`sensed` of this x, v, when the caller has it already), one pass of
        the term per obstacle, added to u obstacle by obstacle in the run's order, as the
        reference adds them ((u + t_1) + t_2, not u + (t_1 + t_2)); the two then differ only
        where numpy's functions differ from the C library's, in the last bits."""
        for seen, qh, ph, _ in self.sensed(x, v) if sensed is None else sensed:
            t = beta_terms(
                qh[seen] - x[seen], ph[seen] - v[seen], self.k_bx[seen], self.k_bv[seen],
                self.eps[seen], self.d_beta[seen], self.h_obs[seen],
            )  # fmt: skip
            u[seen] = u[seen] + t
        return u

    def sensed(self, x: np.ndarray, v: np.ndarray) -> list[tuple[np.ndarray, ...]]:
        """Per obstacle in the run's order with some agent sensing it: (rows that sense its
        beta-agent within their r_i, its beta-agents' positions, their velocities (N, dim),
        those rows' distances to it)."""
        out = []
        for ob in self.env.obstacles:
            qh, ph, ok = beta_agents(ob, x, v)
            dist = norm(qh - x)
            seen = np.flatnonzero(ok & (dist < self.r))
            if seen.size:
                out.append((seen, qh, ph, dist[seen]))
        return out

    def nearest(self, rows: int, sensed: list) -> np.ndarray:
        """(rows,) each agent's distance to its nearest sensed beta-agent (``sensed``:
        :meth:`sensed`, whose distances it reuses), inf where none (the trust extension's
        ``agent.trust.nearest1`` for every row)."""
        near = np.full(rows, np.inf)
        for seen, _, _, dist in sensed:
            near[seen] = np.minimum(near[seen], dist)
        return near

    def reference(self, k: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(x_r, v_r) at step k, (dim,) each, or None without a target trajectory."""
        ref = self.env.reference(k * self.ts, self.dim)
        return None if ref is None else (np.asarray(ref[0]), np.asarray(ref[1]))

    def metrics(self, x: np.ndarray, k: int) -> np.ndarray:
        """(B, len(ENV_METRIC_NAMES)): ``world.envmetrics.environment_metrics`` of every
        flock, all rows at once (the clearance per row, then per flock)."""
        clear = self.env.clearance(x).reshape(-1, self.n)
        out = np.empty((clear.shape[0], 3))
        out[:, 0] = clear.min(axis=1)
        out[:, 1] = np.sum(clear < 0.0, axis=1)
        ref = self.env.reference(k * self.ts, self.dim)
        if ref is None:
            out[:, 2] = np.nan
        else:
            centroid = x.reshape(-1, self.n, self.dim).mean(axis=1)
            out[:, 2] = norm(centroid - np.asarray(ref[0]))
        return out
