"""Adversarial agents for semi-trust trials (issue 5): the same law, their own separation.

An adversary is indistinguishable from an honest agent to the world: it receives the same
observation (model step 4), runs the same command (model step 6: cohesion eq:lj, alignment
eq:Va / eq:align1 and pinned navigation eq:dVn, inherited from :class:`agent.law.Agent`) and
moves under the same physics.  The one difference is its desired separation: instead of
negotiating d_ij (eq:d_c, eq:dij_feedback) it sets d_ij := s(t) for every neighbour j, where
s(t) is its kind's separation schedule, chosen out of the honest agents' bounds
[d_i,min, d_i,max].  It still runs the observation filter (eq:filter), so its dhat_ji are those
of a real observer; it never moves d_ij towards them.

Kinds (``KINDS``), each with its parameters as a frozen dataclass:

- ``close``: s(t) = separation, default 3 m (below every honest d_min of the bundled scenarios).
- ``far``: s(t) = separation, default 12.8 m (above most honest d_max, inside r = 13 m).
- ``drift``: s(t) = start until ``delay``, then moves at ``rate`` m/s to ``final`` and stays.
- ``erratic``: s(t) uniform in [low, high], redrawn every ``period`` s, a pure function of
  (run seed, agent id, floor(t / period)).

Which agents are adversaries is part of the run's configuration (``RunConfig.roles`` and
``RunConfig.adversary``), never something an agent says about itself: :func:`assign` marks the
**last** ``count`` ids (n - count .. n - 1) as adversaries.  Positions are drawn from the seed
before roles are assigned, so the adversaries' places are random, and a run with adversaries
has exactly the honest agents' draws of the same seed without them.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, ClassVar

import numpy as np

from agent.law import Agent, Observation
from protocol.config import AgentParams, ConfigError, RunConfig

HONEST = "honest"
ERRATIC_STREAM = 173  # tag of the erratic draws: np.random.default_rng([seed, 173, id, m])


def _p(default: float, unit: str, doc: str) -> Any:
    return field(default=default, metadata={"unit": unit, "doc": doc})


def _finite(obj: Any, kind: str) -> None:
    for f in fields(obj):
        val = getattr(obj, f.name)
        if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
            raise ConfigError(f"adversary {kind}: {f.name} must be a finite number, got {val!r}")


def _positive(obj: Any, kind: str, *names: str) -> None:
    for name in names:
        if not getattr(obj, name) > 0:
            raise ConfigError(f"adversary {kind}: {name} must be > 0, got {getattr(obj, name)}")


class KindParams:
    """Base of every kind's parameters: a separation schedule s(t) and its validation."""

    kind: ClassVar[str]

    def validate(self) -> None:  # pragma: no cover - every kind overrides it
        raise NotImplementedError

    def at(self, t: float, seed: int, agent_id: int) -> float:
        """s(t): the adversary's desired separation d_ij at time t, for every neighbour j, m."""
        raise NotImplementedError  # pragma: no cover

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> KindParams:
        """Build from a plain map (defaults for missing keys), refusing unknown keys."""
        known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        unknown = set(d) - known
        if unknown:
            raise ConfigError(
                f"adversary {cls.kind}: unknown parameter(s) {sorted(unknown)}; "
                f"known: {sorted(known)}"
            )
        kw = {}
        for name, val in d.items():
            try:
                if isinstance(val, bool):
                    raise ValueError(val)
                kw[name] = float(val)
            except (TypeError, ValueError):
                raise ConfigError(
                    f"adversary {cls.kind}: {name} has an invalid value {val!r}"
                ) from None
        out = cls(**kw)
        out.validate()
        return out


@dataclass(frozen=True)
class Close(KindParams):
    """``close``: a fixed separation below every honest d_i,min; never negotiates."""

    kind: ClassVar[str] = "close"
    separation: float = _p(3.0, "m", "fixed desired separation d_ij of a close adversary")

    def validate(self) -> None:
        _finite(self, self.kind)
        _positive(self, self.kind, "separation")

    def at(self, t: float, seed: int, agent_id: int) -> float:
        return self.separation


@dataclass(frozen=True)
class Far(KindParams):
    """``far``: a fixed separation above every honest d_i,max but inside the sensing range."""

    kind: ClassVar[str] = "far"
    separation: float = _p(12.8, "m", "fixed desired separation d_ij of a far adversary")

    def validate(self) -> None:
        _finite(self, self.kind)
        _positive(self, self.kind, "separation")

    def at(self, t: float, seed: int, agent_id: int) -> float:
        return self.separation


@dataclass(frozen=True)
class Drift(KindParams):
    """``drift``: honest-looking ``start``, then after ``delay`` moves at ``rate`` to ``final``.

    s(t) = start for t < delay, then start + sign(final - start) min(rate (t - delay),
    |final - start|).  Defaults: 9 m (inside every bundled honest bound), from 10 s at 0.5 m/s
    down to 3 m: it leaves [5, 7] from below between 14 s and 18 s and is at 3 m from 22 s.
    """

    kind: ClassVar[str] = "drift"
    start: float = _p(9.0, "m", "drift adversary's separation until the delay")
    delay: float = _p(10.0, "s", "time at which the drift adversary starts to drift")
    rate: float = _p(0.5, "m/s", "speed at which the drift adversary's separation moves")
    final: float = _p(3.0, "m", "separation the drift adversary ends at and keeps")

    def validate(self) -> None:
        _finite(self, self.kind)
        _positive(self, self.kind, "start", "rate", "final")
        if self.delay < 0:
            raise ConfigError(f"adversary drift: delay must be >= 0, got {self.delay}")

    def at(self, t: float, seed: int, agent_id: int) -> float:
        if t < self.delay:
            return self.start
        span = self.final - self.start
        moved = min(self.rate * (t - self.delay), abs(span))
        return self.start + math.copysign(moved, span)


@dataclass(frozen=True)
class Erratic(KindParams):
    """``erratic``: jumps to a new separation uniform in [low, high] every ``period`` seconds.

    Interval m = floor(t / period) has s = U(low, high) from
    ``np.random.default_rng([seed, 173, agent_id, m])``: deterministic from the run's seed and
    the agent's id, and the same whatever order the times are asked in.
    """

    kind: ClassVar[str] = "erratic"
    low: float = _p(3.0, "m", "lowest separation of an erratic adversary")
    high: float = _p(12.8, "m", "highest separation of an erratic adversary")
    period: float = _p(3.0, "s", "time between the erratic adversary's jumps")

    def validate(self) -> None:
        _finite(self, self.kind)
        _positive(self, self.kind, "low", "high", "period")
        if not self.low < self.high:
            raise ConfigError(f"adversary erratic: low ({self.low}) must be < high ({self.high})")

    def at(self, t: float, seed: int, agent_id: int) -> float:
        m = math.floor(t / self.period + 1e-9)
        rng = np.random.default_rng([seed, ERRATIC_STREAM, agent_id, max(m, 0)])
        return float(rng.uniform(self.low, self.high))


KINDS: dict[str, type[KindParams]] = {k.kind: k for k in (Close, Far, Drift, Erratic)}


def kind_params(kind: str, params: Mapping[str, Any] | None = None) -> KindParams:
    """The validated parameters of ``kind`` (defaults for anything not in ``params``)."""
    if kind not in KINDS:
        raise ConfigError(f"adversary kind must be one of {', '.join(KINDS)}, got {kind!r}")
    return KINDS[kind].from_dict(dict(params or {}))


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
        behaviour: KindParams,
        seed: int = 0,
    ) -> None:
        super().__init__(agent_id, params, ts)
        self.behaviour = behaviour
        self.kind = behaviour.kind
        self.seed = seed
        self._sep = behaviour.at(0.0, seed, agent_id)

    def separation(self, t: float) -> float:
        """s(t), the desired separation this adversary keeps to every neighbour at time t."""
        return self.behaviour.at(t, self.seed, self.id)

    def step(self, obs: Observation) -> list[float]:
        """Command u_i of model step 6 with d_ij = s(k ts); filter only, no negotiation."""
        s = self._sep = self.separation(obs.step * self.ts)
        for j in obs.ids:
            if j not in self.dhat:
                self.dhat[j] = s  # dhat_ji starts at s(t) when first seen
            self.d[j] = s
        return super().step(obs)

    def update_memory(self, ids: list[int], dists: list[float]) -> None:
        """The observation filter eq:filter only: dhat_ji += (ts / tau)(D - dhat_ji)."""
        a = self.ts / self.params.tau
        for j, dj in zip(ids, dists, strict=True):
            self.dhat[j] += a * (dj - self.dhat[j])


def make_agent(i: int, config: RunConfig) -> Agent:
    """Agent i of the run: an honest :class:`Agent` or an :class:`Adversary`, by its role."""
    role = config.role(i)
    a = config.agents[i]
    if role == HONEST:
        return Agent(i, a, config.world.ts)
    behaviour = kind_params(role, config.adversary_params(i))
    return Adversary(i, a, config.world.ts, behaviour, seed=config.seed)


def make_agents(config: RunConfig) -> list[Agent]:
    """Every agent of the run, ids 0..n-1 (for ``world.runner.run(config, agents=...)``)."""
    return [make_agent(i, config) for i in range(config.n)]


def adversary_ids(config: RunConfig) -> list[int]:
    """Ids whose role is not honest, ascending."""
    return [i for i in range(config.n) if config.role(i) != HONEST]


def honest_mask(config: RunConfig) -> np.ndarray:
    """(n,) bool: True for honest agents."""
    return np.array([config.role(i) == HONEST for i in range(config.n)], dtype=bool)


def role_array(config: RunConfig) -> np.ndarray:
    """The export's ``role`` array, (n,) of strings: ``honest`` or the adversary's kind."""
    roles = [config.role(i) for i in range(config.n)]
    return np.array(roles, dtype=f"<U{max([len(r) for r in roles] + [len(HONEST)])}")


def assign(
    config: RunConfig,
    count: int,
    kind: str,
    params: Mapping[str, Any] | None = None,
) -> RunConfig:
    """Make the last ``count`` ids (n - count .. n - 1) adversaries of ``kind``; rest honest.

    ``params`` are the kind's parameters (defaults for any missing); the resolved, complete map
    is stored per adversary in ``RunConfig.adversary`` so the run is self-describing.
    ``count = 0`` gives an all-honest run (roles all ``honest``).
    """
    if isinstance(count, bool) or int(count) != count:
        raise ConfigError(f"adversaries must be an integer, got {count!r}")
    count = int(count)
    if not 0 <= count <= config.n:
        raise ConfigError(f"adversaries must be in [0, n = {config.n}], got {count}")
    behaviour = kind_params(kind, params)
    first = config.n - count
    roles = tuple(HONEST if i < first else kind for i in range(config.n))
    adv = tuple({} if i < first else behaviour.to_dict() for i in range(config.n))
    return replace(config, roles=roles, adversary=adv)


def validate_roles(config: RunConfig) -> None:
    """Refuse unknown roles and invalid adversary parameters, naming the agent."""
    for i in range(config.n):
        role = config.role(i)
        if role == HONEST:
            continue
        try:
            kind_params(role, config.adversary_params(i))
        except ConfigError as e:
            raise ConfigError(f"agent {i}: {e}") from None


def bounds_warnings(config: RunConfig) -> list[str]:
    """Where an adversary's separation is not out of every honest agent's bounds as its kind
    promises (``close`` below every honest d_min, ``far`` above every honest d_max and inside
    its own r; ``drift`` final and ``erratic`` range likewise), one message each."""
    honest = [config.agents[i] for i in range(config.n) if config.role(i) == HONEST]
    if not honest:
        return []
    lo = min(a.d_min for a in honest)
    hi = max(a.d_max for a in honest)
    out = []
    for i in adversary_ids(config):
        b = kind_params(config.role(i), config.adversary_params(i))
        r = config.agents[i].r
        if isinstance(b, Close) and not b.separation < lo:
            out.append(f"agent {i} (close): separation {b.separation} m >= honest d_min {lo}")
        if isinstance(b, Far):
            if not b.separation > hi:
                out.append(f"agent {i} (far): separation {b.separation} m <= honest d_max {hi}")
            if not b.separation < r:
                out.append(f"agent {i} (far): separation {b.separation} m >= its range r {r}")
        if isinstance(b, Drift) and lo <= b.final <= hi:
            out.append(f"agent {i} (drift): final {b.final} m within honest [{lo}, {hi}]")
    return out


# ---- command line ---------------------------------------------------------------------------


def _flag(name: str) -> str:
    return "--adv-" + name.replace("_", "-")


def _dest(name: str) -> str:
    return "adv_" + name


def kind_flags() -> dict[str, tuple[str, str, list[tuple[str, str, float, str]]]]:
    """flag -> (dest, unit, [(kind, field, default, doc)]) of every kind's parameters."""
    out: dict[str, tuple[str, str, list[tuple[str, str, float, str]]]] = {}
    for kind, cls in KINDS.items():
        for f in fields(cls):  # type: ignore[arg-type]
            fl = _flag(f.name)
            entry = out.setdefault(fl, (_dest(f.name), f.metadata["unit"], []))
            entry[2].append((kind, f.name, f.default, f.metadata["doc"]))
    return out


def add_cli_args(parser: argparse.ArgumentParser, selection: bool = True) -> None:
    """Add ``--adversaries N``, ``--adversary-kind KIND`` and one flag per kind parameter.

    ``selection=False`` adds only the parameter flags (``--adv-separation`` etc.), for tools
    such as ``tools/trials.py`` that choose counts and kinds themselves.
    """
    g = parser.add_argument_group("adversaries (agent/adversary.py)")
    if selection:
        g.add_argument(
            "--adversaries",
            type=int,
            default=0,
            metavar="N",
            help="make the last N agents adversaries (default: %(default)s)",
        )
        g.add_argument(
            "--adversary-kind",
            choices=list(KINDS),
            default="close",
            help="kind of the adversaries (default: %(default)s)",
        )
    for fl, (dest, unit, uses) in kind_flags().items():
        text = "; ".join(f"{kind}: {doc}, default {default:g}" for kind, _, default, doc in uses)
        g.add_argument(fl, dest=dest, type=float, metavar=unit.upper(), help=f"[{unit}] {text}")


def params_from_args(kind: str, args: argparse.Namespace) -> dict[str, float]:
    """The parameters of ``kind`` given as ``--adv-*`` flags (only those that were given)."""
    out: dict[str, float] = {}
    for _, (dest, _, uses) in kind_flags().items():
        val = getattr(args, dest, None)
        if val is None:
            continue
        for k, name, _, _ in uses:
            if k == kind:
                out[name] = coerce_float(name, val)
    return out


def unused_flags(kinds: list[str], args: argparse.Namespace) -> list[str]:
    """``--adv-*`` flags given on the command line that apply to none of ``kinds``."""
    bad = []
    for fl, (dest, _, uses) in kind_flags().items():
        if getattr(args, dest, None) is not None and not any(k in kinds for k, *_ in uses):
            bad.append(fl)
    return bad


def coerce_float(name: str, val: Any) -> float:
    try:
        return float(val)
    except (TypeError, ValueError):
        raise ConfigError(f"adversary: {name} has an invalid value {val!r}") from None


def apply_args(config: RunConfig, args: argparse.Namespace) -> RunConfig:
    """Apply ``--adversaries`` / ``--adversary-kind`` / ``--adv-*`` to a resolved run.

    With ``--adversaries 0`` (the default) the run is returned unchanged, unless ``--adv-*``
    flags were given, which is refused as a likely mistake.
    """
    count = getattr(args, "adversaries", 0) or 0
    kind = getattr(args, "adversary_kind", "close") or "close"
    bad = unused_flags([kind] if count else [], args)
    if bad:
        why = f"kind {kind}" if count else "no --adversaries"
        raise ConfigError(f"{', '.join(bad)} do(es) not apply with {why}")
    if not count:
        return config
    return assign(config, count, kind, params_from_args(kind, args))


# ---- scenario files -------------------------------------------------------------------------

TABLE = "adversaries"


def from_scenario_table(config: RunConfig, table: Mapping[str, Any] | None) -> RunConfig:
    """Apply a scenario file's ``[adversaries]`` table to a resolved run.

    Shape: ``count`` (int, default 0), ``kind`` (default ``close``) and that kind's parameters
    by their field names, e.g. ``[adversaries]`` ``count = 2``, ``kind = "close"``,
    ``separation = 3.0``.  Unknown keys, or parameters of another kind, are refused.
    """
    if not table:
        return config
    if not isinstance(table, Mapping):
        raise ConfigError(f"scenario [{TABLE}]: expected a table")
    rest = dict(table)
    count = rest.pop("count", 0)
    kind = rest.pop("kind", "close")
    if not isinstance(kind, str):
        raise ConfigError(f"scenario [{TABLE}]: kind must be a string, got {kind!r}")
    if isinstance(count, bool) or not isinstance(count, int):
        raise ConfigError(f"scenario [{TABLE}]: count must be an integer, got {count!r}")
    try:
        behaviour = kind_params(kind, rest)
    except ConfigError as e:
        raise ConfigError(f"scenario [{TABLE}]: {e}") from None
    if not count:
        if rest:
            raise ConfigError(f"scenario [{TABLE}]: parameters given but count = 0")
        return config
    return assign(config, count, kind, behaviour.to_dict())
