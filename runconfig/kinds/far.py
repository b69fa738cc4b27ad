"""``far``: a fixed separation above every honest d_i,max but inside the sensing range."""

from __future__ import annotations

from dataclasses import dataclass

from protocol.config import param
from runconfig.kinds.base import Kind


@dataclass(frozen=True)
class Far(Kind):
    """``far``: s(t) = separation, default 12.8 m (above most honest d_max, inside r = 13 m)."""

    name = "far"
    color = (255, 127, 14)  # orange
    separation: float = param(12.8, "s", "m", "fixed desired separation d_ij of a far adversary")

    def check(self) -> None:
        self.positive("separation")

    def at(self, t: float, seed: int, agent_id: int) -> float:
        return self.separation

    def promises(self, lo: float, hi: float, r: float) -> list[str]:
        out = []
        if not self.separation > hi:
            out.append(f"separation {self.separation} m <= honest d_max {hi}")
        if not self.separation < r:
            out.append(f"separation {self.separation} m >= its range r {r}")
        return out
