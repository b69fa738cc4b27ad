"""What the world tells agent i at step k (model step 4), and nothing else.

It sits below both the world (which builds it) and the agent (which reads it); on the wire it
is the ``beacon`` message of ``docs/protocol.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass
class Observation:
    """Agent i's observation at step k: its own state, its pin flag and its neighbours."""

    step: int
    x: Any  # (dim,): a numpy array, or a list of floats as decoded from the wire
    v: Any  # (dim,)
    pinned: bool
    ids: list[int]  # neighbour ids, ascending
    xs: Any  # (m, dim)
    vs: Any  # (m, dim)
