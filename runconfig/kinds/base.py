"""What an adversary kind is, and the registry every kind joins by being declared.

A kind is one file in this folder (``runconfig/kinds/<name>.py``): a frozen dataclass that
subclasses :class:`Kind` and declares, in one place,

- ``name`` (the role written in a run's configuration, ``--adversary-kind NAME``),
- ``color`` (the viewer's and the review figures' colour of its agents),
- its parameters, each a :func:`protocol.config.param` (default, symbol, unit, doc), which
  become ``--adv-<field>`` flags and ``[adversaries]`` keys of a scenario file,
- ``check()`` (validation beyond "every parameter is a finite number"),
- ``at(t, seed, agent_id)``: its behaviour, the separation s(t) it keeps to every neighbour
  instead of a negotiated d_ij (``agent.adversary.Adversary`` runs the law with it),
- ``promises(lo, hi, r)``: where its separation is not out of the honest bounds as it claims.

Declaring the class registers it (``__init_subclass__``); ``runconfig.kinds`` imports every
module of this folder, so a new file is a new kind and nothing else changes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, fields
from typing import Any, ClassVar

from protocol.config import ConfigError

HONEST = "honest"  # the role of every agent that is not an adversary
HONEST_COLOR = (31, 119, 180)  # blue
OTHER_COLOR = (127, 127, 127)  # a role this version does not know
DEFAULT_KIND = "close"  # --adversary-kind, a scenario's [adversaries] kind, trials' --kinds

KINDS: dict[str, type[Kind]] = {}  # name -> kind, filled as the kinds are declared


class Kind:
    """Base of every kind's parameters; subclasses are frozen dataclasses (see the module)."""

    name: ClassVar[str] = ""
    color: ClassVar[tuple[int, int, int]] = OTHER_COLOR

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        name = cls.__dict__.get("name")
        if name:
            if name in KINDS or name == HONEST:
                raise TypeError(f"adversary kind {name!r} is declared twice")
            KINDS[name] = cls

    def check(self) -> None:
        """Refuse invalid combinations (``validate`` has checked every value is finite)."""

    def at(self, t: float, seed: int, agent_id: int) -> float:
        """s(t): the adversary's desired separation d_ij at time t, for every neighbour j, m."""
        raise NotImplementedError  # pragma: no cover - every kind overrides it

    def promises(self, lo: float, hi: float, r: float) -> list[str]:
        """Where s(t) is not out of the honest bounds [lo, hi] (the smallest honest d_min, the
        largest honest d_max) as this kind promises; ``r`` is the adversary's own range."""
        return []

    def validate(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            val = getattr(self, f.name)
            if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
                raise ConfigError(
                    f"adversary {self.name}: {f.name} must be a finite number, got {val!r}"
                )
        self.check()

    def positive(self, *names: str) -> None:
        """Refuse a parameter that is not > 0 (for :meth:`check`)."""
        for n in names:
            if not getattr(self, n) > 0:
                raise ConfigError(f"adversary {self.name}: {n} must be > 0, got {getattr(self, n)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Kind:
        """Build from a plain map (defaults for missing keys), refusing unknown keys."""
        known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        unknown = set(d) - known
        if unknown:
            raise ConfigError(
                f"adversary {cls.name}: unknown parameter(s) {sorted(unknown)}; "
                f"known: {sorted(known)}"
            )
        kw = {}
        for key, val in d.items():
            try:
                if isinstance(val, bool):
                    raise ValueError(val)
                kw[key] = float(val)
            except (TypeError, ValueError):
                raise ConfigError(
                    f"adversary {cls.name}: {key} has an invalid value {val!r}"
                ) from None
        out = cls(**kw)
        out.validate()
        return out


def kind_params(kind: str, params: Mapping[str, Any] | None = None) -> Kind:
    """The validated parameters of ``kind`` (defaults for anything not in ``params``)."""
    if kind not in KINDS:
        raise ConfigError(f"adversary kind must be one of {', '.join(KINDS)}, got {kind!r}")
    return KINDS[kind].from_dict(dict(params or {}))


def color(role: str) -> tuple[int, int, int]:
    """Colour of an agent's role (``honest`` or a kind) in the viewer and the figures."""
    if role == HONEST:
        return HONEST_COLOR
    kind = KINDS.get(role)
    return kind.color if kind is not None else OTHER_COLOR
