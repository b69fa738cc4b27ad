"""``close``: a fixed separation below every honest d_i,min; never negotiates."""

from __future__ import annotations

from dataclasses import dataclass

from protocol.config import param
from runconfig.kinds.base import Kind


@dataclass(frozen=True)
class Close(Kind):
    """``close``: s(t) = separation, default 3 m (below every honest d_min of the bundled
    scenarios)."""

    name = "close"
    color = (214, 39, 40)  # red
    separation: float = param(3.0, "s", "m", "fixed desired separation d_ij of a close adversary")

    def check(self) -> None:
        self.positive("separation")

    def at(self, t: float, seed: int, agent_id: int) -> float:
        return self.separation

    def promises(self, lo: float, hi: float, r: float) -> list[str]:
        if not self.separation < lo:
            return [f"separation {self.separation} m >= honest d_min {lo}"]
        return []
