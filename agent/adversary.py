"""Adversarial agents for semi-trust trials: the same law, their own separation.

An adversary is indistinguishable from an honest agent to the world: it receives the same
observation (model step 4), runs the same command (model step 6: cohesion eq:lj, alignment
eq:Va / eq:align1 and pinned navigation eq:dVn, inherited from :class:`agent.law.Agent`) and
moves under the same physics.  The one difference is its desired separation: instead of
negotiating d_ij (eq:d_c, eq:dij_feedback) it sets d_ij := s(t) for every neighbour j, where
s(t) is its kind's separation schedule (``runconfig/kinds/``: one file per kind).  Against the
honest bounds [d_i,min, d_i,max], ``close`` keeps below every bundled d_i,min and ``far`` above
most d_i,max; by design ``erratic`` (uniform in 3 to 12.8 m) and ``drift`` (9 m, then down to
3 m) are inside them part of the time.  It still runs the observation filter
(eq. filter), so its dhat_ji are those of a real observer; it never moves d_ij towards them.

Which agents are adversaries is part of the run's configuration (``runconfig.roles``), never
something an agent says about itself.
"""

from __future__ import annotations

from agent.law import Agent
from agent.trust import TrustAgent
from protocol.config import AgentParams
from protocol.observation import Observation
from runconfig.kinds import HONEST, Kind, kind_params
from runconfig.run import RunConfig


class Adversary(Agent):
    """An agent that runs the law of :class:`agent.law.Agent` with d_ij := s(t) for every j.

    Same interface as ``Agent`` (``id``, ``params``, ``step(obs) -> u``, ``memory_rows(n)``,
    ``d``, ``dhat``); ``kind`` and ``behaviour`` say what it is, ``separation(t)`` its s(t).
    """

    def __init__(
        self,
        agent_id: int,
        params: AgentParams,
        ts: float,
        behaviour: Kind,
        seed: int = 0,
    ) -> None:
        super().__init__(agent_id, params, ts)
        self.behaviour = behaviour
        self.kind = behaviour.name
        self.seed = seed
        self._sep = behaviour.at(0.0, seed, agent_id)

    def separation(self, t: float) -> float:
        """s(t), the desired separation this adversary keeps to every neighbour at time t."""
        return self.behaviour.at(t, self.seed, self.id)

    def step(self, obs: Observation) -> list[float]:
        """Command u_i of model step 6 (eq:lj, eq:Va, eq:align1, eq:dVn) with d_ij = s(k ts);
        filter only (eq. filter), no negotiation (no eq:d_c)."""
        s = self._sep = self.separation(obs.step * self.ts)
        for j in obs.ids:
            if j not in self.dhat:
                self.dhat[j] = s  # dhat_ji starts at s(t) when first seen
            self.d[j] = s
        return super().step(obs)

    def update_memory(self, ids: list[int], dists: list[float]) -> None:
        """The observation filter eq. filter only: dhat_ji += (ts / tau)(D - dhat_ji)."""
        a = self.ts / self.params.tau
        for j, dj in zip(ids, dists, strict=True):
            if dj != 0.0:  # a neighbour at D = 0 is skipped (docs/model.md)
                self.dhat[j] += a * (dj - self.dhat[j])


def law_for(
    agent_id: int,
    params: AgentParams,
    ts: float,
    role: str = HONEST,
    adversary: dict | None = None,
    seed: int = 0,
) -> Agent:
    """The law of one agent: an honest :class:`Agent` (a :class:`agent.trust.TrustAgent`
    with ``trust`` on), or the :class:`Adversary` its role names (``adversary`` the kind's
    parameters; an adversary ignores ``trust``)."""
    if role == HONEST:
        if params.trust:  # the trust extension (agent/trust.py), opt-in
            return TrustAgent(agent_id, params, ts)
        return Agent(agent_id, params, ts)
    return Adversary(agent_id, params, ts, kind_params(role, adversary), seed=seed)


def make_agent(i: int, config: RunConfig) -> Agent:
    """Agent i of the run: an honest :class:`Agent` or an :class:`Adversary`, by its role."""
    return law_for(
        i,
        config.agents[i],
        config.world.ts,
        config.role(i),
        config.adversary_params(i),
        config.seed,
    )


def make_agents(config: RunConfig) -> list[Agent]:
    """Every agent of the run, ids 0..n-1, each by its role."""
    return [make_agent(i, config) for i in range(config.n)]
