"""``drift``: honest-looking at first, then its separation drifts out of the honest bounds."""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.config import ConfigError, param
from runconfig.kinds.base import Kind


@dataclass(frozen=True)
class Drift(Kind):
    """``drift``: ``start`` until ``delay``, then moves at ``rate`` to ``final`` and stays.

    s(t) = start for t < delay, then start + sign(final - start) min(rate (t - delay),
    |final - start|).  Defaults: 9 m (inside every bundled honest bound), from 10 s at 0.5 m/s
    down to 3 m: it leaves [5, 7] from below between 14 s and 18 s and is at 3 m from 22 s.
    """

    name = "drift"
    color = (148, 103, 189)  # purple
    start: float = param(9.0, "s_0", "m", "drift adversary's separation until the delay")
    delay: float = param(10.0, "t_0", "s", "time at which the drift adversary starts to drift")
    rate: float = param(
        0.5, "ds/dt", "m/s", "speed at which the drift adversary's separation moves"
    )
    final: float = param(3.0, "s_1", "m", "separation the drift adversary ends at and keeps")

    def check(self) -> None:
        self.positive("start", "rate", "final")
        if self.delay < 0:
            raise ConfigError(f"adversary drift: delay must be >= 0, got {self.delay}")

    def at(self, t: float, seed: int, agent_id: int) -> float:
        if t < self.delay:
            return self.start
        span = self.final - self.start
        moved = min(self.rate * (t - self.delay), abs(span))
        return self.start + math.copysign(moved, span)

    def promises(self, lo: float, hi: float, r: float) -> list[str]:
        if lo <= self.final <= hi:
            return [f"final {self.final} m within honest [{lo}, {hi}]"]
        return []
