"""The typed parameters of the law and the world: every parameter, its paper symbol and unit,
defined once.

Every process reads its parameters from here: the world its :class:`WorldParams`, each agent its
:class:`AgentParams`, the recorder both (they travel on the wire as plain maps, see
``docs/protocol.md``: the world's join reply gives an agent its own).  Invalid values are
refused when a configuration is built, with a message that names the parameter, never deep
inside a step.  A whole run (every agent's parameters, positions, roles) is
``runconfig.run.RunConfig``, one layer up.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any


class ConfigError(ValueError):
    """A parameter has an invalid value; the message names it."""


def param(default: Any, symbol: str, unit: str, doc: str) -> Any:
    """A typed parameter: its default, paper symbol, unit and one-line doc (for --help and docs)."""
    return field(default=default, metadata={"symbol": symbol, "unit": unit, "doc": doc})


@dataclass(frozen=True)
class AgentParams:
    """Parameters of one agent's law (paper sections II-IV).  One instance per agent."""

    r: float = param(
        13.0, "r_i", "m", "sensing range: j is sensed iff ||x_i - x_j|| < r_i (eq:connectivity)"
    )
    d0: float = param(10.0, "d_ij(0)", "m", "initial desired separation to every new neighbour")
    d_min: float = param(5.0, "d_i,min", "m", "lower bound of the negotiated separation")
    d_max: float = param(15.0, "d_i,max", "m", "upper bound of the negotiated separation")
    k_c: float = param(
        1e5,
        "k_c",
        "m^8/s^2",
        "cohesion gain of the Lennard-Jones-like term (eq:lj and its gradient)",
    )
    k_a: float = param(2.0, "k_a", "1/s", "alignment gain (eq:Va); the author's code's value")
    eps: float = param(0.1, "epsilon", "-", "sigma-norm parameter of the alignment term")
    h: float = param(0.2, "beta", "-", "plateau of the alignment weight rho_h (eq:align1)")
    k_nx: float = param(2.0, "k_n,x", "1/s^2", "navigation position gain (eq:dVn)")
    k_nv: float = param(4.5, "k_n,v", "1/s", "navigation velocity gain (eq:dVn)")
    x_r: tuple[float, ...] = param((0.0, 0.0), "x_r", "m", "navigation target position")
    v_r: tuple[float, ...] = param((0.0, 0.0), "v_r", "m/s", "navigation target velocity")
    tau: float = param(
        0.5, "tau", "s", "time constant of the neighbour-separation filter (eq. filter)"
    )
    p: float = param(4.0, "p", "-", "flatness of the bump function (eq:bump), p > 1")
    k_d: float = param(
        10.0, "k_d", "1/s", "negotiation gain (eq:Vd_PF, eq:dij_feedback); 0.2 per 0.02 s step"
    )
    negotiate: bool = param(
        True, "-", "-", "run the negotiation (eq. filter, eq:d_c); off: d_ij fixed"
    )
    bump: bool = param(True, "V_i^b", "-", "weight the negotiation by the bump; off: V_b = 1")
    # obstacles (Olfati-Saber 2006, Algorithm 3; agent/obstacles.py): zero without obstacles
    k_bx: float = param(
        30.0, "c_1^beta", "m/s^2", "obstacle repulsion gain (beta-agents, Olfati-Saber 2006)"
    )
    k_bv: float = param(10.0, "c_2^beta", "1/s", "obstacle velocity-alignment gain (beta-agents)")
    d_obs: float = param(
        3.0, "d'", "m", "obstacle safety distance: the repulsion acts within d' of the boundary"
    )
    h_obs: float = param(0.9, "h_beta", "-", "plateau of the obstacle weight rho_h (Olfati-Saber)")
    # robots that differ: per-agent limits, applied by the world with the world's own
    u_max_i: float = param(
        math.inf, "u_max,i", "m/s^2", "this robot's actuator limit (the world's u_max also holds)"
    )
    v_max_i: float = param(
        math.inf, "v_max,i", "m/s", "this robot's speed limit (the world's v_max also holds)"
    )
    # The trust extension (agent/trust.py, docs/model.md "Trust"): off by default, the paper's law.
    trust: bool = param(
        False, "-", "-", "weight each neighbour by a trust w_ij in [0, 1] (agent/trust.py)"
    )
    trust_residual: bool = param(
        True, "-", "-", "trust evidence from the motion residual (j's acceleration vs i's law)"
    )
    trust_distance: bool = param(
        True,
        "-",
        "-",
        "trust evidence from the distance (dhat_ji below d_min_i - delta; never with negotiate "
        "off)",
    )
    trust_tol: float = param(
        4.0, "a_0", "m/s^2", "residual tolerance: no evidence below a_0, full evidence at 2 a_0"
    )
    trust_margin: float = param(
        2.0, "delta", "m", "distance evidence from d_min_i - delta, full at d_min_i - 2 delta"
    )
    trust_decay: float = param(2.0, "T_d", "s", "time constant of the loss of trust under evidence")
    trust_recover: float = param(
        600.0, "T_r", "s", "time constant of the recovery of trust without evidence"
    )
    trust_safe: float = param(
        2.5, "d_s", "m", "safety distance: an untrusted neighbour is still repelled below it"
    )
    trust_speed: float = param(
        5.0,
        "v_w",
        "m/s",
        "the neighbours' speed limit the residual allows for (its own value: set it to the "
        "world's v_max)",
    )

    def validate(self, ts: float, dim: int, who: str = "agent") -> None:
        """Refuse invalid values; ``ts`` and ``dim`` come from the world."""
        _check_finite(self, who, allow_inf=AGENT_LIMITS)
        _positive(self, "r", who)
        _positive(self, "tau", who)
        if ts / self.tau > 1:
            raise ConfigError(
                f"{who}: ts / tau = {ts / self.tau} > 1 makes the dhat filter overshoot (tau < ts)"
            )
        if not self.d_min < self.d_max:
            raise ConfigError(f"{who}: d_min ({self.d_min}) must be < d_max ({self.d_max})")
        if self.d_min <= 0:
            raise ConfigError(f"{who}: d_min must be > 0, got {self.d_min}")
        if self.d0 <= 0:
            raise ConfigError(f"{who}: d0 must be > 0, got {self.d0}")
        if not self.p > 1:
            raise ConfigError(f"{who}: p must be > 1, got {self.p}")
        for name in ("k_c", "k_a", "k_nx", "k_nv", "k_d", "eps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{who}: {name} must be >= 0, got {getattr(self, name)}")
        if self.eps == 0:
            raise ConfigError(f"{who}: eps must be > 0 (sigma-norm divides by it)")
        for name in ("r", "d_obs"):  # sigma(z) = (sqrt(1 + eps z^2) - 1) / eps rounds to 0
            z = getattr(self, name)
            # sqrt may round 1 + eps z^2 back to 1 even when the sum is a step above it
            if math.isfinite(z) and z > 0 and math.sqrt(1.0 + self.eps * (z * z)) == 1.0:
                raise ConfigError(
                    f"{who}: eps = {self.eps} is too small for {name} = {z}: the sigma-norm of "
                    f"{name} rounds to 0, and the law divides by it"
                )
        if not 0 <= self.h < 1:
            raise ConfigError(f"{who}: h must be in [0, 1), got {self.h}")
        if ts * self.k_d > 1:
            raise ConfigError(
                f"{who}: ts * k_d = {ts * self.k_d} > 1 makes the d_ij update overshoot its target"
            )
        if self.trust:
            for name in (
                "trust_tol",
                "trust_decay",
                "trust_recover",
                "trust_speed",
                "trust_margin",
            ):
                _positive(self, name, who)
            if not 0 <= self.trust_safe < self.d_min:
                raise ConfigError(
                    f"{who}: trust_safe must be >= 0 and below d_min ({self.d_min}), got "
                    f"{self.trust_safe} (d_s at or above d_min widens the honest set past the "
                    "bounds, and hides a close adversary)"
                )
            for name in ("trust_decay", "trust_recover"):
                if ts / getattr(self, name) > 1:
                    raise ConfigError(f"{who}: ts / {name} > 1 makes the trust update overshoot")
        for name in ("x_r", "v_r"):
            if len(getattr(self, name)) != dim:
                raise ConfigError(f"{who}: {name} must have {dim} components (dim = {dim})")
        for name in ("k_bx", "k_bv"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{who}: {name} must be >= 0, got {getattr(self, name)}")
        for name in ("d_obs", *AGENT_LIMITS):
            _positive(self, name, who)
        if not 0 <= self.h_obs < 1:
            raise ConfigError(f"{who}: h_obs must be in [0, 1), got {self.h_obs}")

    def to_dict(self) -> dict[str, Any]:
        """Plain map; an unlimited u_max_i or v_max_i is None, so the map is strict JSON."""
        d = asdict(self)
        d["x_r"] = list(self.x_r)
        d["v_r"] = list(self.v_r)
        for name in AGENT_LIMITS:
            if math.isinf(d[name]):
                d[name] = None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AgentParams:
        d = {k: (math.inf if v is None and k in AGENT_LIMITS else v) for k, v in d.items()}
        return from_dict(cls, d)


AGENT_LIMITS = ("u_max_i", "v_max_i")  # per-agent limits that may be unlimited (inf)


@dataclass(frozen=True)
class WorldParams:
    """Parameters of the world: physics (eq:dyn), actuator and speed limits, pin selection."""

    ts: float = param(0.02, "t_s", "s", "sample time: one step is ts seconds")
    dim: int = param(2, "-", "-", "dimension of positions and velocities (2 or 3)")
    v_max: float = param(5.0, "-", "m/s", "speed limit applied after integration")
    u_max: float = param(math.inf, "-", "m/s^2", "actuator limit applied to each command")
    pin_period: int = param(10, "-", "steps", "pins are recomputed when k % pin_period == 0")

    def validate(self) -> None:
        _check_finite(self, "world", allow_inf=("u_max", "v_max"))
        _positive(self, "ts", "world")
        _positive(self, "v_max", "world")
        _positive(self, "u_max", "world")
        if self.dim not in (2, 3):
            raise ConfigError(f"world: dim must be 2 or 3, got {self.dim}")
        if int(self.pin_period) != self.pin_period or self.pin_period < 1:
            raise ConfigError(f"world: pin_period must be an integer >= 1, got {self.pin_period}")

    def to_dict(self) -> dict[str, Any]:
        """Plain map; an unlimited u_max or v_max is None, so the map is strict JSON."""
        d = asdict(self)
        for name in ("u_max", "v_max"):
            if math.isinf(d[name]):
                d[name] = None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WorldParams:
        d = {k: (math.inf if v is None and k in ("u_max", "v_max") else v) for k, v in d.items()}
        return from_dict(cls, d)


def _check_finite(obj: Any, who: str, allow_inf: tuple[str, ...] = ()) -> None:
    for f in fields(obj):
        val = getattr(obj, f.name)
        vals = val if isinstance(val, tuple) else (val,)
        for x in vals:
            if isinstance(x, bool):
                continue
            if not isinstance(x, int | float):
                raise ConfigError(f"{who}: {f.name} must be a number, got {x!r}")
            if math.isnan(x) or (math.isinf(x) and f.name not in allow_inf):
                raise ConfigError(f"{who}: {f.name} must be finite, got {x!r}")


def _positive(obj: Any, name: str, who: str) -> None:
    if not getattr(obj, name) > 0:
        raise ConfigError(f"{who}: {name} must be > 0, got {getattr(obj, name)}")


def field_docs(cls: type) -> list[tuple[str, str, str, Any, str]]:
    """(name, symbol, unit, default, doc) of every parameter of ``cls``, for --help and docs."""
    return [
        (f.name, f.metadata["symbol"], f.metadata["unit"], f.default, f.metadata["doc"])
        for f in fields(cls)
    ]


def from_dict(cls: type, d: dict[str, Any]) -> Any:
    """Build ``cls`` from a plain map, refusing unknown keys and coercing numbers."""
    known = {f.name: f for f in fields(cls)}
    unknown = set(d) - set(known)
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown parameter(s) {sorted(unknown)}")
    kw: dict[str, Any] = {}
    for name, val in d.items():
        kw[name] = coerce(cls, name, val)
    return cls(**kw)


def coerce(cls: type, name: str, val: Any) -> Any:
    """Convert ``val`` to the type of field ``name`` of ``cls``, or raise ConfigError."""
    f = {f.name: f for f in fields(cls)}[name]
    default = f.default
    try:
        if isinstance(default, bool):
            if isinstance(val, str):
                if val.lower() in ("1", "true", "yes", "on"):
                    return True
                if val.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError(val)
            if not isinstance(val, bool):
                raise ValueError(val)
            return val
        if isinstance(default, tuple):
            if isinstance(val, str):
                val = [float(s) for s in val.split(",")]
            return tuple(float(x) for x in val)
        if isinstance(default, int):
            fv = float(val)
            if fv != int(fv):
                raise ValueError(val)
            return int(fv)
        if isinstance(val, bool):
            raise ValueError(val)
        return float(val)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{cls.__name__}: {name} has an invalid value {val!r}") from None


def with_dim(a: AgentParams, dim: int) -> AgentParams:
    """Resize the default all-zero targets to ``dim`` components (an explicit target is kept)."""
    out = a
    for name in ("x_r", "v_r"):
        val = getattr(a, name)
        if len(val) != dim and all(x == 0 for x in val):
            out = replace(out, **{name: (0.0,) * dim})
    return out
