"""In-process runner: N agents and one world in one process, no transport.

It drives exactly the modules the processes use (``agent.law.Agent`` and its adversaries, one
per agent by its role; ``world.physics.World``), so a lockstep multi-process run gives the same
numbers bit for bit.  This is the reference the process runtime is checked against.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent.adversary import make_agents
from agent.law import Agent
from runconfig.run import RunConfig
from world.envmetrics import ENV_METRIC_NAMES, environment_metrics
from world.metrics import METRIC_NAMES, step_metrics
from world.physics import World


@dataclass
class StepState:
    """The state at the start of step k (before its commands), as recorded and exported."""

    k: int
    t: float
    x: np.ndarray  # (n, dim)
    v: np.ndarray  # (n, dim)
    pins: np.ndarray  # (n,) bool
    s: np.ndarray  # (n, n) sensing
    dist: np.ndarray  # (n, n)
    d: np.ndarray  # (n, n), NaN where never seen
    dhat: np.ndarray  # (n, n)
    metrics: tuple[float, ...] = ()  # step_metrics(...).as_tuple(), in METRIC_NAMES order
    # a large flock (world.pairs.sparse(n)): its sensed pairs (world.pairs.SensedPairs), and
    # s, dist, d, dhat are None (no (n, n) array)
    pairs: Any = None
    w: np.ndarray | None = None  # (n, n) trust w_ij (agent/trust.py), NaN where none; None: off


PROGRESS_SECONDS = 1.0  # a progress callback at most this often (both engines)


@dataclass
class Progress:
    """What a progress callback gets: steps done of ``steps``, flocks, steps per second."""

    k: int
    steps: int
    flocks: int
    rate: float


class ProgressClock:
    """A run's ``progress`` callback (either engine's): after a step, at most every
    PROGRESS_SECONDS, and once at the end; nothing when ``progress`` is None."""

    def __init__(self, progress: Callable[[Progress], None] | None, steps: int, flocks: int):
        self.progress, self.steps, self.flocks = progress, steps, flocks
        self.t0 = self.last = time.perf_counter()

    def step(self, k: int) -> None:
        """``k`` steps done."""
        if self.progress is None:
            return
        now = time.perf_counter()
        if now - self.last >= PROGRESS_SECONDS:
            self.progress(Progress(k, self.steps, self.flocks, k / (now - self.t0)))
            self.last = now

    def end(self) -> None:
        if self.progress is not None:
            wall = max(time.perf_counter() - self.t0, 1e-9)
            self.progress(Progress(self.steps, self.steps, self.flocks, self.steps / wall))


@dataclass
class RunResult:
    """Arrays of a run, k = 0..K (see the export format in ``docs/model.md``)."""

    config: RunConfig
    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    pins: np.ndarray
    d: np.ndarray | None  # None for a large flock: its pairs are in extra (world.pairs)
    dhat: np.ndarray | None
    metrics: np.ndarray  # (K+1, len(METRIC_NAMES))
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def metric(self, name: str) -> np.ndarray:
        return self.metrics[:, METRIC_NAMES.index(name)]


def make_world(config: RunConfig) -> World:
    """The world of a run, with every agent at its initial state."""
    world = World(config.world, config.environment)
    for i, a in enumerate(config.agents):
        world.add(i, config.x0[i], config.v0[i], a.r, a.u_max_i, a.v_max_i)
    return world


def memory(agents: list[Agent], n: int) -> tuple[np.ndarray, np.ndarray]:
    """(d, dhat) matrices of every agent's memory, NaN where never seen."""
    rows = [a.memory_rows(n) for a in agents]
    return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])


def trust_matrix(agents: list[Agent], n: int) -> np.ndarray | None:
    """(n, n) w_ij of the agents with the trust extension (NaN rows for the others); None
    when no agent has it."""
    if not any(hasattr(a, "trust_row") for a in agents):
        return None
    nan = np.full(n, np.nan)
    return np.stack([a.trust_row(n) if hasattr(a, "trust_row") else nan for a in agents])


def run(
    config: RunConfig,
    record: bool = True,
    on_step: Callable[[StepState], None] | None = None,
    agents: list[Agent] | None = None,
    progress: Callable[[Progress], None] | None = None,
) -> RunResult:
    """Run ``config.steps`` steps in-process and return the arrays of k = 0..K.

    ``record=False`` keeps only metrics (for benchmarks); ``on_step`` sees every StepState;
    ``agents`` replaces the honest agents (anything with ``step(obs)`` and ``memory_rows(n)``);
    ``progress`` is called at most every PROGRESS_SECONDS, and at the end, as the batch
    engine's.
    """
    n, dim, steps = config.n, config.dim, config.steps
    world = make_world(config)
    agents = agents if agents is not None else make_agents(config)
    d_min = np.array([a.d_min for a in config.agents])
    d_max = np.array([a.d_max for a in config.agents])
    x_r = np.asarray(config.agents[0].x_r, dtype=float) if n else np.zeros(dim)
    ts = config.world.ts
    shape = (steps + 1) if record else 0
    xs = np.zeros((shape, n, dim))
    vs = np.zeros((shape, n, dim))
    pins = np.zeros((shape, n), dtype=bool)
    ds = np.zeros((shape, n, n))
    dhs = np.zeros((shape, n, n))
    mets = np.zeros((steps + 1, len(METRIC_NAMES)))
    has_trust = trust_matrix(agents, n) is not None
    ws = np.zeros((shape, n, n)) if has_trust else None
    env = config.environment
    envm = np.zeros((steps + 1, len(ENV_METRIC_NAMES))) if env else None
    clock = ProgressClock(progress, steps, 1)
    for k in range(steps + 1):
        obs, s, dist = world.observe()
        _, x, v, _ = world.arrays()
        pin = np.array([obs[i].pinned for i in range(n)], dtype=bool)
        d, dh = memory(agents, n)
        mets[k] = step_metrics(x, v, s, dist, pin, d, dh, d_min, d_max, x_r).as_tuple()
        w = trust_matrix(agents, n) if has_trust else None
        if envm is not None:
            envm[k] = environment_metrics(env, x, k * ts, dim)
        if record:
            xs[k], vs[k], pins[k], ds[k], dhs[k] = x, v, pin, d, dh
            if ws is not None:
                ws[k] = w
        if on_step is not None:
            on_step(StepState(k, k * ts, x, v, pin, s, dist, d, dh, tuple(mets[k]), w=w))
        if k == steps:
            break
        world.integrate({i: agents[i].step(obs[i]) for i in range(n)})
        clock.step(k + 1)
    clock.end()
    t = np.arange(steps + 1) * ts
    extra = {} if envm is None else {n: envm[:, c] for c, n in enumerate(ENV_METRIC_NAMES)}
    if ws is not None and record:
        extra["trust"] = ws
    return RunResult(config, t, xs, vs, pins, ds, dhs, mets, extra)
