"""What the world tells agent i at step k (model step 4), and nothing else.

It sits below both the world (which builds it) and the agent (which reads it); on the wire it
is the ``beacon`` message of ``docs/protocol.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class Observation:
    """Agent i's observation at step k: its own state, its pin flag, its neighbours, the
    obstacles it senses (as beta-agents) and the navigation reference (when it moves)."""

    step: int
    x: Any  # (dim,): a numpy array, or a list of floats as decoded from the wire
    v: Any  # (dim,)
    pinned: bool
    ids: list[int]  # neighbour ids, ascending
    xs: Any  # (m, dim)
    vs: Any  # (m, dim)
    # beta-agents (protocol.environment.beta_agents): the obstacles this agent senses, in the
    # run's obstacle order, positions qhat_ik and velocities phat_ik; empty in open space
    bx: Any = field(default_factory=list)  # (b, dim)
    bv: Any = field(default_factory=list)  # (b, dim)
    # the navigation reference at this step, when the run has a target trajectory; None: the
    # agent's own fixed x_r, v_r (docs/model.md, "Obstacles and targets")
    x_r: Any = None  # (dim,) or None
    v_r: Any = None  # (dim,) or None
