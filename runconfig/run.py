"""A resolved run: everything needed to replay it, as stored in exports and recordings.

:class:`RunConfig` is what ``runconfig.scenario.resolve`` makes of a scenario and its
overrides, and what ``--config JSON`` reads back; it travels once on the wire, in the world's
``lifecycle/start`` (``docs/protocol.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from protocol.config import AgentParams, ConfigError, WorldParams
from protocol.environment import Environment

MAX_SEED = 2**63  # seeds are below: the wire (msgpack) and Rerun's properties take int64


@dataclass(frozen=True)
class RunConfig:
    """A resolved run: everything needed to replay it, as stored in exports and recordings."""

    name: str
    seed: int
    steps: int
    spread: float
    world: WorldParams
    agents: tuple[AgentParams, ...]
    x0: tuple[tuple[float, ...], ...]
    v0: tuple[tuple[float, ...], ...]
    # per agent: "honest", or an adversary kind (agent/adversary.py); empty means all honest
    roles: tuple[str, ...] = ()
    # per agent: the adversary's parameters (empty map for honest agents); empty means none
    adversary: tuple[dict[str, Any], ...] = ()
    # obstacles and the target trajectory (protocol/environment.py); empty: open space
    environment: Environment = field(default_factory=Environment)

    def role(self, i: int) -> str:
        return self.roles[i] if self.roles else "honest"

    def adversary_params(self, i: int) -> dict[str, Any]:
        return dict(self.adversary[i]) if self.adversary else {}

    @property
    def n(self) -> int:
        return len(self.agents)

    @property
    def dim(self) -> int:
        return self.world.dim

    @property
    def duration(self) -> float:
        return self.steps * self.world.ts

    def validate(self) -> None:
        self.world.validate()
        if self.steps < 0:
            raise ConfigError(f"steps must be >= 0, got {self.steps}")
        if not 0 <= self.seed < MAX_SEED:
            raise ConfigError(f"seed must be >= 0 and < 2^63, got {self.seed}")
        if not (math.isfinite(self.spread) and self.spread > 0):  # late joiners are placed in it
            raise ConfigError(f"spread must be finite and > 0, got {self.spread}")
        if len(self.x0) != self.n or len(self.v0) != self.n:
            raise ConfigError("x0 and v0 must have one row per agent")
        for what, rows in (("x0", self.x0), ("v0", self.v0)):
            for i, r in enumerate(rows):
                if len(r) != self.dim or not all(math.isfinite(c) for c in r):
                    raise ConfigError(
                        f"{what} of agent {i} must be {self.dim} finite numbers, got {list(r)}"
                    )
        for i, a in enumerate(self.agents):
            a.validate(self.world.ts, self.world.dim, who=f"agent {i}")
        self._check_clear()
        if self.roles and len(self.roles) != self.n:
            raise ConfigError("roles must have one entry per agent")
        if self.adversary and len(self.adversary) != self.n:
            raise ConfigError("adversary must have one entry per agent")

    def _check_clear(self) -> None:
        """Refuse a run whose agents start inside an obstacle (a scenario's box overlaps one,
        or a ``--config`` says so): the obstacle term would push such an agent further in."""
        if not self.environment.obstacles:
            return
        import numpy as np

        from protocol.environment import signed_distance

        x0 = np.array(self.x0, dtype=float)
        for k, ob in enumerate(self.environment.obstacles):
            inside = np.flatnonzero(signed_distance(ob, x0) < 0.0)
            if inside.size:
                raise ConfigError(
                    f"agent {int(inside[0])} starts inside obstacle {k} ({ob.kind}); move the "
                    "obstacle out of the initial box (side spread, centred at 0)"
                )

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "seed": self.seed,
            "steps": self.steps,
            "spread": self.spread,
            "world": self.world.to_dict(),
            "agents": [a.to_dict() for a in self.agents],
            "x0": [list(r) for r in self.x0],
            "v0": [list(r) for r in self.v0],
            "roles": [self.role(i) for i in range(self.n)],
            "adversary": [self.adversary_params(i) for i in range(self.n)],
            **({"environment": self.environment.to_dict()} if self.environment else {}),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunConfig:
        if not isinstance(d, dict):
            raise ConfigError(
                f"run configuration: expected a map (the 'config' of an export or recording), "
                f"got {type(d).__name__}"
            )
        try:
            return cls(
                name=str(d["name"]),
                seed=int(d["seed"]),
                steps=int(d["steps"]),
                spread=float(d["spread"]),
                world=WorldParams.from_dict(d["world"]),
                agents=tuple(AgentParams.from_dict(a) for a in d["agents"]),
                x0=tuple(tuple(float(c) for c in r) for r in d["x0"]),
                v0=tuple(tuple(float(c) for c in r) for r in d["v0"]),
                roles=_roles(d.get("roles", ())),
                adversary=_adversary(d.get("adversary", ())),
                environment=Environment.from_dict(
                    d.get("environment"), int(d["world"].get("dim", 2))
                ),
            )
        except KeyError as e:
            raise ConfigError(f"run configuration is incomplete: no {e} in it") from None
        except ConfigError:
            raise
        except (TypeError, AttributeError, ValueError) as e:
            raise ConfigError(f"run configuration is malformed: {e}") from None


def _roles(roles: Any) -> tuple[str, ...]:
    """Roles as stored: empty when every agent is honest (so maps round-trip exactly)."""
    out = tuple(str(r) for r in roles)
    return () if all(r == "honest" for r in out) else out


def _adversary(params: Any) -> tuple[dict[str, Any], ...]:
    out = tuple(dict(a) for a in params)
    return () if all(not a for a in out) else out


def _plain(value: Any) -> Any:
    """A to_dict value as it comes off the wire (msgpack: tuples are lists)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def config_differences(mine: RunConfig, theirs: dict[str, Any]) -> list[str]:
    """What differs between ``mine`` and another process's ``to_dict()`` (the world's, from
    ``lifecycle/start``), one entry per top-level key, short enough for one log line."""
    own = _plain(mine.to_dict())
    other = _plain(theirs)
    out = []
    for key in sorted(set(own) | set(other)):
        a, b = own.get(key), other.get(key)
        if a == b:
            continue
        if key == "agents" and isinstance(b, list) and len(a) != len(b):
            out.append(f"n: {len(a)} here, {len(b)} in the world's")
        elif key == "agents" and isinstance(b, list):
            first = next(i for i, (p, q) in enumerate(zip(a, b, strict=True)) if p != q)
            out.append(f"agent {first}'s parameters (and maybe others')")
        elif isinstance(a, str | int | float | None) and isinstance(b, str | int | float | None):
            out.append(f"{key}: {a!r} here, {b!r} in the world's")
        else:
            out.append(f"{key}")
    return out
