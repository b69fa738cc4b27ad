"""Every random draw of a run, from its one seed (numpy's ``default_rng``; ``docs/model.md``,
"Scenarios and randomness"): initial positions, per-agent parameters, late joiners.

The world's join reply carries an agent's resolved parameters (``docs/protocol.md``), so an
agent in another language needs none of this; :func:`params_for` is the one source of them.
"""

from __future__ import annotations

import itertools
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from protocol.config import AgentParams, ConfigError, coerce, with_dim
from protocol.geometry import norm
from runconfig import classes
from runconfig.run import RunConfig

if TYPE_CHECKING:  # only for the annotations: scenario imports this module
    from runconfig.scenario import Scenario

MIN_GAP = 2.0  # m: initial positions are redrawn until every pair is at least this far apart
MAX_TRIES = 10_000  # redraws of one agent's position before the spread is declared too small


def place(rng: np.random.Generator, others: np.ndarray, spread: float, dim: int) -> np.ndarray:
    """One position uniform in [-spread/2, spread/2]^dim, redrawn until >= MIN_GAP from others."""
    for _ in range(MAX_TRIES):
        x = rng.uniform(-spread / 2, spread / 2, size=dim)
        if len(others) == 0 or float(np.min(norm(others - x))) >= MIN_GAP:
            return x
    raise ConfigError(
        f"scenario: spread {spread} is too small to place {len(others) + 1} agents "
        f"at least {MIN_GAP} m apart"
    )


def place_all(rng: np.random.Generator, n: int, spread: float, dim: int) -> np.ndarray:
    """(n, dim) initial positions: :func:`place` for each agent in id order against the
    earlier ones (the same draws, the same numbers), with a grid of MIN_GAP cells so each
    check measures only the agents in the neighbouring cells (any other is at least MIN_GAP
    away): about n checks of a few agents, not n^2 / 2, for flocks of 100,000."""
    x0 = np.zeros((n, dim))
    cells: dict[tuple[int, ...], list[int]] = {}
    offsets = list(itertools.product((-1, 0, 1), repeat=dim))
    for a in range(n):
        for _ in range(MAX_TRIES):
            x = rng.uniform(-spread / 2, spread / 2, size=dim)
            key = tuple(int(c) for c in np.floor(x / MIN_GAP).tolist())
            near = [
                b
                for o in offsets
                for b in cells.get(tuple(k + d for k, d in zip(key, o, strict=True)), ())
            ]
            if not near or float(np.min(norm(x0[near] - x))) >= MIN_GAP:
                break
        else:
            raise ConfigError(
                f"scenario: spread {spread} is too small for {n} agents at least {MIN_GAP} m "
                f"apart (agent {a} found no room in {MAX_TRIES:,} draws): give a larger --spread "
                "(3 x sqrt(n) m is enough in 2D), or a scenario whose side grows with n "
                "(large, large-heterogeneous)"
            )
        x0[a] = x
        cells.setdefault(key, []).append(a)
    return x0


def rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(positions, parameters) generators, both from the run's one seed."""
    return np.random.default_rng([seed, 0]), np.random.default_rng([seed, 1])


def joiner_rng(seed: int, agent_id: int) -> np.random.Generator:
    """Generator that places agent ``agent_id`` joining late (derived from the run's seed)."""
    return np.random.default_rng([seed, 2, agent_id])


def draw_params(sc: Scenario, base: AgentParams, rng: np.random.Generator) -> AgentParams:
    """One agent's parameters: base, then the [draw] rules in order, then their clips.

    A drawn field that is also set in ``sc.agent`` (an override) is drawn all the same, so the
    other draws stay as they were, and then replaced by the override before clipping.
    """
    vals = {name: float(rng.uniform(*rule["uniform"])) for name, rule in sc.draw.items()}
    vals = {k: v for k, v in vals.items() if k not in sc.agent}
    a = base
    if vals:
        a = replace(a, **{k: coerce(AgentParams, k, v) for k, v in vals.items()})
    for name, rule in sc.draw.items():
        if "clip" in rule:
            lo, hi = (getattr(a, c) for c in rule["clip"])
            a = replace(a, **{name: float(min(max(getattr(a, name), lo), hi))})
    return a


def extra_params(sc: Scenario, agent_id: int) -> AgentParams:
    """Parameters of an agent beyond the scenario's n (joining late), drawn from the seed,
    with its robot class's values when its id is in one (``runconfig.classes``)."""
    base = with_dim(AgentParams.from_dict(sc.agent), sc.dim)
    drawn = draw_params(sc, base, np.random.default_rng([sc.seed, 3, agent_id]))
    return classes.apply_one(sc.classes, agent_id, drawn)


def params_for(sc: Scenario, config: RunConfig, agent_id: int) -> AgentParams:
    """Agent ``agent_id``'s parameters: the run's for ids < n, else :func:`extra_params`."""
    if agent_id < config.n:
        return config.agents[agent_id]
    return extra_params(sc, agent_id)


def joiner_position(config: RunConfig, agent_id: int, others: np.ndarray) -> np.ndarray:
    """Where agent ``agent_id`` enters when it joins late (or beyond n): drawn from
    :func:`joiner_rng`, at least MIN_GAP from ``others`` (the live agents), at rest; in a run
    with obstacles, redrawn (from the same generator) until outside every obstacle."""
    rng = joiner_rng(config.seed, agent_id)
    for _ in range(MAX_TRIES):
        x = place(rng, others, config.spread, config.dim)
        if not config.environment.obstacles or config.environment.clearance(x[None])[0] >= 0:
            return x
    raise ConfigError(f"agent {agent_id}: no place outside the obstacles in the initial box")
