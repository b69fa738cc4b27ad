"""Scenarios are data (one TOML file each, bundled ones in ``runconfig/scenarios/``); this
module reads them and resolves them into runs.

A scenario has a name, n, dim, duration, spread, seed, base ``[agent]`` and ``[world]``
parameters, per-agent ``[draw]`` rules and an optional ``[adversaries]`` table.
:func:`resolve` turns it, plus any overrides, into a :class:`runconfig.run.RunConfig`: initial
positions and every agent's parameters, all drawn from the one seed (``runconfig.draws``), and
the roles (``runconfig.roles``).  See ``docs/model.md`` for the exact drawing order.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from protocol.config import AgentParams, ConfigError, WorldParams, with_dim
from protocol.environment import Environment
from runconfig import classes, roles
from runconfig.draws import draw_params, extra_params, place_all, rngs
from runconfig.run import MAX_SEED, RunConfig

SCENARIO_DIR = Path(__file__).parent / "scenarios"
TOP_FIELDS = ("n", "dim", "duration", "spread", "seed", "steps")
FILE_ONLY = ("spread_for_n",)  # top-level keys of a file that are not overrides
ENV_FIELDS = ("obstacles", "target")  # the environment's tables (protocol/environment.py)
CLASS_FIELD = "classes"  # robot classes ([[classes]], runconfig/classes.py)
AGENT_FIELDS = tuple(f.name for f in fields(AgentParams))
WORLD_FIELDS = tuple(f.name for f in fields(WorldParams) if f.name != "dim")


@dataclass
class Scenario:
    """A scenario file's content, before drawing."""

    name: str
    n: int = 7
    dim: int = 2
    duration: float = 60.0
    spread: float = 20.0
    seed: int = 0
    steps: int | None = None  # overrides duration when set
    # the n the spread is meant for: another n scales the side by (n / spread_for_n)^(1/dim),
    # keeping the density (an explicit spread override is taken as it is)
    spread_for_n: int | None = None
    agent: dict[str, Any] = field(default_factory=dict)
    world: dict[str, Any] = field(default_factory=dict)
    draw: dict[str, dict[str, Any]] = field(default_factory=dict)
    adversaries: dict[str, Any] = field(default_factory=dict)  # see runconfig/roles.py
    # [[obstacles]] and [target] (protocol/environment.py), checked when resolved
    environment: dict[str, Any] = field(default_factory=dict)
    # [[classes]]: robot classes by id (runconfig/classes.py)
    classes: list[dict[str, Any]] = field(default_factory=list)


def available() -> list[str]:
    """Names of the bundled scenarios."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load(name_or_path: str) -> Scenario:
    """Load a bundled scenario by name, or a TOML file by path."""
    path = Path(name_or_path)
    if not path.suffix and "/" not in name_or_path:  # a name (a path has a folder or a suffix)
        path = SCENARIO_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        # a bare name is a bundled scenario's, even with a file of that name here
        mine = f" (the file here: ./{name_or_path})" if Path(name_or_path).is_file() else ""
        raise ConfigError(
            f"no scenario {name_or_path!r}{mine}: give a TOML file or one of "
            f"{', '.join(available())}"
        )
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return from_dict(data, default_name=path.stem)


def from_dict(data: dict[str, Any], default_name: str = "custom") -> Scenario:
    """Build a Scenario from a parsed TOML map, refusing unknown keys."""
    known = set(TOP_FIELDS) | set(FILE_ONLY) | {"name", "agent", "world", "draw", "adversaries"}
    known |= set(ENV_FIELDS) | {CLASS_FIELD}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"scenario: unknown key(s) {sorted(unknown)}")
    for section in ("agent", "world", "draw", "adversaries"):
        if not isinstance(data.get(section, {}), dict):
            raise ConfigError(f"scenario: {section} must be a table ([{section}])")
    if not isinstance(data.get("name", ""), str):
        raise ConfigError(f"scenario: name must be a string, got {data['name']!r}")
    for section, allowed in (
        ("agent", AGENT_FIELDS),
        ("world", WORLD_FIELDS),
        ("draw", AGENT_FIELDS),
    ):
        bad = set(data.get(section, {})) - set(allowed)
        if bad:
            raise ConfigError(f"scenario [{section}]: unknown parameter(s) {sorted(bad)}")
    both = set(data.get("agent", {})) & set(data.get("draw", {}))
    if both:
        raise ConfigError(f"scenario: {sorted(both)} both in [agent] and [draw]")
    for name, rule in data.get("draw", {}).items():
        if not isinstance(rule, dict) or set(rule) - {"uniform", "clip"} or "uniform" not in rule:
            raise ConfigError(f"scenario [draw] {name}: expected {{ uniform = [lo, hi] }}")
        lo_hi = rule["uniform"]
        if not (
            isinstance(lo_hi, list)
            and len(lo_hi) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in lo_hi)
            and all(math.isfinite(v) for v in lo_hi)
        ):
            raise ConfigError(f"scenario [draw] {name}: uniform needs two finite numbers")
        if lo_hi[0] > lo_hi[1]:
            raise ConfigError(f"scenario [draw] {name}: uniform lower bound above upper bound")
        clip = rule.get("clip")
        if clip is not None and not (
            isinstance(clip, list) and len(clip) == 2 and all(c in AGENT_FIELDS for c in clip)
        ):
            raise ConfigError(f"scenario [draw] {name}: clip names two agent parameters")
    sc = Scenario(
        name=str(data.get("name", default_name)),
        agent=dict(data.get("agent", {})),
        world=dict(data.get("world", {})),
        draw=dict(data.get("draw", {})),
        adversaries=dict(data.get("adversaries", {})),
        environment={k: data[k] for k in ENV_FIELDS if k in data},
        classes=classes.check(data.get(CLASS_FIELD, []), AGENT_FIELDS, set(data.get("draw", {}))),
    )
    sc = override(sc, {k: data[k] for k in TOP_FIELDS if k in data})
    if "spread_for_n" in data:
        val = data["spread_for_n"]
        if isinstance(val, bool) or not isinstance(val, int) or val < 1:
            raise ConfigError(f"scenario: spread_for_n must be an integer >= 1, got {val!r}")
        sc.spread_for_n = val
    return sc


def override(sc: Scenario, values: dict[str, Any]) -> Scenario:
    """Apply overrides: top-level fields, or any agent or world parameter by name.

    An agent parameter given here is the same for every agent and replaces its draw (the
    draw is still made, so every other draw is unchanged).
    """
    sc = replace(
        sc,
        agent=dict(sc.agent),
        world=dict(sc.world),
        draw=dict(sc.draw),
        adversaries=dict(sc.adversaries),
    )
    for key, val in values.items():
        if val is None:
            continue
        if key in ("n", "dim", "seed", "steps"):
            try:
                if isinstance(val, bool):  # TOML's true is not 1 agent
                    raise ValueError
                iv = int(val)
                if iv != float(val):
                    raise ValueError
            except (TypeError, ValueError, OverflowError):
                raise ConfigError(f"scenario: {key} must be an integer, got {val!r}") from None
            setattr(sc, key, iv)
        elif key in ("duration", "spread"):
            if key == "spread":
                sc.spread_for_n = None  # an explicit side is taken as it is
            else:
                sc.steps = None  # a duration given now replaces a file's steps (a later steps wins)
            try:
                if isinstance(val, bool):
                    raise ValueError
                setattr(sc, key, float(val))
            except (TypeError, ValueError):
                raise ConfigError(f"scenario: {key} must be a number, got {val!r}") from None
        elif key in AGENT_FIELDS:
            sc.agent[key] = val  # a drawn field is still drawn (same stream), then replaced
            # the same for every agent: a robot class's value of it too
            sc.classes = [{k: v for k, v in t.items() if k != key} for t in sc.classes]
        elif key in WORLD_FIELDS:
            sc.world[key] = val
        elif key == "adversaries":
            if not isinstance(val, dict):
                raise ConfigError(
                    f"scenario: adversaries must be a table (count, kind, ...), got {val!r}"
                )
            sc.adversaries = dict(val)
        else:
            raise ConfigError(f"scenario: unknown field {key!r}")
    return sc


def _check_top(sc: Scenario) -> None:
    if sc.n < 1:
        raise ConfigError(f"scenario: n must be >= 1, got {sc.n}")
    if not (math.isfinite(sc.duration) and sc.duration >= 0):
        raise ConfigError(f"scenario: duration must be finite and >= 0, got {sc.duration}")
    if not (math.isfinite(sc.spread) and sc.spread > 0):
        raise ConfigError(f"scenario: spread must be finite and > 0, got {sc.spread}")
    if sc.steps is not None and sc.steps < 0:
        raise ConfigError(f"scenario: steps must be >= 0, got {sc.steps}")
    if not 0 <= sc.seed < MAX_SEED:
        raise ConfigError(f"scenario: seed must be >= 0 and < 2^63, got {sc.seed}")


def resolve(sc: Scenario) -> RunConfig:
    """Draw positions and per-agent parameters; validate everything; return the run."""
    _check_top(sc)
    world = WorldParams.from_dict({**sc.world, "dim": sc.dim})
    world.validate()
    steps = sc.steps
    if steps is None:
        if not math.isfinite(sc.duration / world.ts):
            raise ConfigError(f"scenario: duration {sc.duration} s is not a number of ts steps")
        steps = int(round(sc.duration / world.ts))
    base = with_dim(AgentParams.from_dict(sc.agent), sc.dim)
    rng_pos, rng_par = rngs(sc.seed)
    spread = sc.spread
    if sc.spread_for_n is not None:  # keep the file's density at another n
        spread = sc.spread * (sc.n / sc.spread_for_n) ** (1.0 / sc.dim)
    x0 = place_all(rng_pos, sc.n, spread, sc.dim)
    agents = [draw_params(sc, base, rng_par) for _ in range(sc.n)]
    if sc.classes:
        agents = classes.apply(sc.classes, agents)
    run = RunConfig(
        name=sc.name,
        seed=sc.seed,
        steps=steps,
        spread=spread,
        world=world,
        agents=tuple(agents),
        x0=tuple(tuple(r) for r in x0.tolist()),
        v0=tuple((0.0,) * sc.dim for _ in range(sc.n)),
        environment=Environment.from_dict(sc.environment, sc.dim),
    )
    run.validate()  # every agent outside the obstacles, too
    first = 0
    for c, table in enumerate(sc.classes):  # a class beyond n is the joiners' with its ids
        if first >= sc.n:
            extra_params(sc, first).validate(world.ts, sc.dim, who=f"scenario class {c}")
        first += table["count"]
    if sc.adversaries:
        run = roles.from_scenario_table(run, sc.adversaries)
        run.validate()
    return run


def of_config(config: RunConfig) -> Scenario:
    """The scenario a resolved run stands for when it came without one (``--config``): its
    name, n, dim, spread, seed and steps, with no draws (late joiners get the defaults)."""
    return Scenario(
        name=config.name,
        n=config.n,
        dim=config.dim,
        spread=config.spread,
        seed=config.seed,
        steps=config.steps,
    )
