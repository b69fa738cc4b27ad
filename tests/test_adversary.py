"""Adversarial agents (agent/adversary.py, runconfig/kinds/, runconfig/roles.py): separation
schedules s(t), same law, honest bounds."""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import pytest

from agent.adversary import Adversary, make_agents
from agent.law import Agent
from engine.runner import run
from protocol.config import AgentParams, ConfigError
from protocol.observation import Observation
from runconfig import cli, roles, scenario
from runconfig.kinds import KINDS, kind_params
from runconfig.roles import assign
from runconfig.run import RunConfig

TS = 0.02
TIMES = np.arange(0, 60.0, 0.5)


def hetero(seed: int = 0, steps: int | None = None, **over: object) -> RunConfig:
    sc = scenario.override(scenario.load("heterogeneous"), {"seed": seed, "steps": steps, **over})
    return scenario.resolve(sc)


def honest_bounds(config: RunConfig) -> tuple[float, float, float, float]:
    """(lowest d_min, highest d_min, lowest d_max, highest d_max) over honest agents."""
    h = [config.agents[i] for i in range(config.n) if config.role(i) == "honest"]
    return (
        min(a.d_min for a in h),
        max(a.d_min for a in h),
        min(a.d_max for a in h),
        max(a.d_max for a in h),
    )


def schedule(kind: str, seed: int = 0, agent_id: int = 6, **params: float) -> np.ndarray:
    b = kind_params(kind, params)
    return np.array([b.at(float(t), seed, agent_id) for t in TIMES])


def test_close_and_far_are_fixed_and_out_of_honest_bounds() -> None:
    assert np.all(schedule("close") == 3.0)
    assert np.all(schedule("far") == 12.8)
    assert np.all(schedule("close", separation=2.5) == 2.5)
    for seed in range(10):
        lo_min, _, _, _ = honest_bounds(assign(hetero(seed), 2, "close"))
        assert 3.0 < lo_min  # below every honest d_min of the heterogeneous draws
    assert 12.8 < AgentParams().r


def test_drift_looks_honest_then_leaves_the_honest_bounds_after_its_delay() -> None:
    s = schedule("drift")
    b = kind_params("drift")
    assert np.all(s[TIMES < b.delay] == 9.0)
    assert np.all(np.diff(s) <= 0)  # moves steadily one way
    assert s[-1] == b.final == 3.0
    for seed in range(10):
        lo_min, hi_min, lo_max, _ = honest_bounds(assign(hetero(seed), 1, "drift"))
        assert hi_min < 9.0 < lo_max  # inside every honest bound before the delay
        left = TIMES[s < lo_min]
        assert left.size and b.delay < left[0] < 60.0
    up = schedule("drift", start=8.0, final=14.0, rate=1.0, delay=5.0)
    assert up[TIMES < 5.0].max() == 8.0 and up[-1] == 14.0 and np.all(np.diff(up) >= 0)


def test_erratic_jumps_within_its_range_deterministically() -> None:
    s = schedule("erratic", seed=3, agent_id=5)
    b = kind_params("erratic")
    assert np.all((s >= b.low) & (s <= b.high))
    per = (TIMES // b.period).astype(int)
    for m in np.unique(per):
        assert np.unique(s[per == m]).size == 1  # constant within a period
    assert np.unique(s).size >= len(np.unique(per)) - 1  # jumps every period
    assert np.array_equal(s, schedule("erratic", seed=3, agent_id=5))
    assert not np.array_equal(s, schedule("erratic", seed=3, agent_id=6))
    assert not np.array_equal(s, schedule("erratic", seed=4, agent_id=5))
    narrow = schedule("erratic", low=4.0, high=4.5, period=1.0)
    assert np.all((narrow >= 4.0) & (narrow <= 4.5))


@pytest.mark.parametrize(
    "kind, params, name",
    [
        ("close", {"separation": 0.0}, "separation"),
        ("far", {"separation": float("nan")}, "separation"),
        ("drift", {"delay": -1.0}, "delay"),
        ("drift", {"rate": 0.0}, "rate"),
        ("erratic", {"low": 9.0, "high": 4.0}, "low"),
        ("erratic", {"period": 0.0}, "period"),
        ("close", {"speed": 1.0}, "speed"),
        ("close", {"separation": "x"}, "separation"),
    ],
)
def test_invalid_parameters_are_refused_by_name(kind: str, params: dict, name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        kind_params(kind, params)


def test_unknown_kind_is_refused() -> None:
    with pytest.raises(ConfigError, match="kind"):
        kind_params("sneaky")
    with pytest.raises(ConfigError, match="agent 1"):
        roles.validate_roles(replace(hetero(steps=1), roles=("honest", "sneaky") + ("honest",) * 5))


def obs(step: int = 0) -> Observation:
    return Observation(
        step=step,
        x=np.array([0.0, 0.0]),
        v=np.array([0.1, 0.0]),
        pinned=True,
        ids=[1, 2],
        xs=np.array([[4.0, 0.0], [0.0, 7.0]]),
        vs=np.array([[0.0, 0.5], [0.2, 0.0]]),
    )


@pytest.mark.parametrize("kind", list(KINDS))
def test_adversary_runs_the_honest_law_with_its_own_separation(kind: str) -> None:
    b = kind_params(kind)
    adv = Adversary(0, AgentParams(), TS, b, seed=1)
    for step in (0, 700, 2000):
        s = b.at(step * TS, 1, 0)
        # an honest agent whose d_ij is s and that does not negotiate gives the same command
        ref = Agent(0, AgentParams(d0=s, negotiate=False), TS)
        u = adv.step(obs(step))
        assert np.allclose(u, ref.step(obs(step)))
        d, dhat = adv.memory_rows(3)
        assert d[1] == d[2] == s and np.isnan(d[0])
        assert np.all(np.isfinite(dhat[1:]))  # it observes (eq. filter) ...
    assert adv.kind == kind  # ... but never negotiates: d_ij is always its own s(t)


def test_assign_marks_the_last_ids_and_roles_travel_with_the_config() -> None:
    base = hetero(steps=1)
    cfg = assign(base, 2, "far", {"separation": 12.5})
    assert cfg.roles == ("honest",) * 5 + ("far", "far")
    assert cfg.adversary_params(6) == {"separation": 12.5}
    assert cfg.adversary_params(0) == {}
    assert list(roles.role_array(cfg)) == ["honest"] * 5 + ["far"] * 2
    assert roles.adversary_ids(cfg) == [5, 6]
    assert cfg.agents == base.agents and cfg.x0 == base.x0  # honest draws unchanged
    back = RunConfig.from_dict(cfg.to_dict())
    assert back.roles == cfg.roles and back.adversary_params(5) == {"separation": 12.5}
    agents = make_agents(cfg)
    assert [type(a) for a in agents] == [Agent] * 5 + [Adversary] * 2
    assert assign(base, 0, "close").roles == ("honest",) * 7
    assert list(roles.role_array(base)) == ["honest"] * 7
    with pytest.raises(ConfigError, match="adversaries"):
        assign(base, 8, "close")
    with pytest.raises(ConfigError, match="adversaries"):
        assign(base, -1, "close")


def test_bounds_warnings() -> None:
    base = hetero(steps=1)
    assert roles.bounds_warnings(assign(base, 1, "close")) == []
    assert roles.bounds_warnings(assign(base, 1, "close", {"separation": 6.5}))
    assert roles.bounds_warnings(assign(base, 1, "far", {"separation": 13.5}))


def test_scenario_table() -> None:
    base = hetero(steps=1)
    cfg = roles.from_scenario_table(base, {"count": 2, "kind": "close", "separation": 2.0})
    assert cfg.roles[-2:] == ("close", "close") and cfg.adversary_params(5) == {"separation": 2.0}
    assert roles.from_scenario_table(base, {}) is base
    assert roles.from_scenario_table(base, {"count": 0}) is base
    with pytest.raises(ConfigError, match="rate"):
        roles.from_scenario_table(base, {"count": 1, "kind": "close", "rate": 1.0})
    with pytest.raises(ConfigError, match="count"):
        roles.from_scenario_table(base, {"count": 1.5})


def test_cli_args() -> None:
    p = argparse.ArgumentParser()
    cli.add_scenario_args(p)

    def resolve(*argv: str) -> RunConfig:
        return cli.resolve_args(p.parse_args(["--steps", "1", *argv]))[1]

    base = hetero(steps=1)
    cfg = resolve("--adversaries", "2", "--adversary-kind", "drift", "--adv-rate", "1")
    assert cfg.roles[-2:] == ("drift", "drift") and cfg.adversary_params(6)["rate"] == 1.0
    assert resolve() == base
    with pytest.raises(ConfigError, match="--adv-separation"):
        resolve("--adversaries", "1", "--adversary-kind", "drift", "--adv-separation", "3")
    with pytest.raises(ConfigError, match="--adv-rate"):
        resolve("--adv-rate", "1")
    assert "--adv-separation" in p.format_help()


def honest_violations(config: RunConfig) -> int:
    """Steps x pairs where an honest agent's own d_ij is outside its [d_min, d_max]."""
    res = run(config, agents=make_agents(config))
    h = roles.honest_mask(config)
    lo = np.array([a.d_min for a in config.agents])[h][None, :, None]
    hi = np.array([a.d_max for a in config.agents])[h][None, :, None]
    d = res.d[:, h, :]
    return int(np.sum((d < lo) | (d > hi)))


@pytest.mark.parametrize("kind", list(KINDS))
def test_the_bump_keeps_honest_agents_within_their_bounds(kind: str) -> None:
    cfg = assign(hetero(seed=1, steps=1000), 2, kind)
    assert honest_violations(cfg) == 0


def test_without_the_bump_honest_agents_leave_their_bounds() -> None:
    cfg = assign(hetero(seed=0, steps=1000, bump=False), 2, "close")
    assert honest_violations(cfg) > 0
