"""``erratic``: jumps to a new separation, uniform in [low, high], every ``period`` seconds."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from protocol.config import ConfigError, param
from runconfig.kinds.base import Kind

STREAM = 173  # tag of the erratic draws: np.random.default_rng([seed, 173, id, m])


@dataclass(frozen=True)
class Erratic(Kind):
    """``erratic``: interval m = max(0, floor(t / period + 1e-9)) has s = U(low, high) drawn
    from ``np.random.default_rng([seed, 173, agent_id, m])``: deterministic from the run's seed
    and the agent's id, and the same whatever order the times are asked in.  The 1e-9 puts a t
    that rounding leaves just below a multiple of the period in the next interval
    (docs/model.md)."""

    name = "erratic"
    color = (44, 160, 44)  # green
    low: float = param(3.0, "s_lo", "m", "lowest separation of an erratic adversary")
    high: float = param(12.8, "s_hi", "m", "highest separation of an erratic adversary")
    period: float = param(3.0, "T", "s", "time between the erratic adversary's jumps")

    def check(self) -> None:
        self.positive("low", "high", "period")
        if not self.low < self.high:
            raise ConfigError(f"adversary erratic: low ({self.low}) must be < high ({self.high})")

    def at(self, t: float, seed: int, agent_id: int) -> float:
        m = math.floor(t / self.period + 1e-9)
        return _draw(seed, agent_id, max(m, 0), self.low, self.high)


@functools.lru_cache(maxsize=65_536)
def _draw(seed: int, agent_id: int, m: int, low: float, high: float) -> float:
    """Interval m's separation (cached: a new generator costs about 14 us, and every step of
    an interval asks for the same draw; the batch engine asks for every adversary each step)."""
    rng = np.random.default_rng([seed, STREAM, agent_id, m])
    return float(rng.uniform(low, high))
