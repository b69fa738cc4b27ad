"""Tests of the typed configuration (protocol/config.py): defaults, validation, round trips."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

from protocol.config import (
    AgentParams,
    ConfigError,
    WorldParams,
    coerce,
    field_docs,
    from_dict,
    with_dim,
)
from runconfig import scenario
from runconfig.run import RunConfig

TS = 0.02


def test_defaults_are_the_issues_table() -> None:
    a = AgentParams()
    assert (a.r, a.d0, a.d_min, a.d_max) == (13.0, 10.0, 5.0, 15.0)
    assert a.k_c == 1e5
    assert (a.k_a, a.eps, a.h) == (2.0, 0.1, 0.2)
    assert (a.k_nx, a.k_nv) == (2.0, 4.5)
    assert a.x_r == (0.0, 0.0) and a.v_r == (0.0, 0.0)
    assert (a.tau, a.p, a.k_d) == (0.5, 4.0, 10.0)
    w = WorldParams()
    assert (w.ts, w.dim, w.v_max, w.pin_period) == (0.02, 2, 5.0, 10)
    assert math.isinf(w.u_max)
    a.validate(w.ts, w.dim)
    w.validate()


def test_every_parameter_is_documented_with_symbol_and_unit() -> None:
    for cls in (AgentParams, WorldParams):
        docs = field_docs(cls)
        assert docs, cls
        for name, symbol, unit, _default, doc in docs:
            assert symbol and unit and doc, name


# --- validation ------------------------------------------------------------------------------

AGENT_BAD: list[tuple[dict[str, Any], str]] = [
    ({"eps": 1e-19}, "eps"),  # the sigma-norm of r rounds to 0: a ZeroDivisionError per step
    # 1 + eps r^2 a float step above 1, which sqrt rounds back to 1: sigma(r) = 0 all the same
    ({"eps": 2.0**-52 / 169 * 1.0000001, "d_obs": 13.0}, "eps"),
    ({"r": 0.0}, "r"),
    ({"r": -1.0}, "r"),
    ({"d_min": 10.0, "d_max": 10.0}, "d_min"),
    ({"d_min": 12.0, "d_max": 8.0}, "d_min"),
    ({"tau": 0.0}, "tau"),
    ({"tau": -0.5}, "tau"),
    ({"p": 1.0}, "p"),
    ({"p": 0.5}, "p"),
    ({"k_c": -1.0}, "k_c"),
    ({"k_a": -0.1}, "k_a"),
    ({"k_nx": -2.0}, "k_nx"),
    ({"k_nv": -4.5}, "k_nv"),
    ({"k_d": -10.0}, "k_d"),
    ({"eps": -0.1}, "eps"),
    ({"k_d": 60.0}, "k_d"),  # ts * k_d = 1.2 > 1
] + [
    ({name: math.nan}, name)
    for name in (
        "r",
        "d0",
        "d_min",
        "d_max",
        "k_c",
        "k_a",
        "eps",
        "h",
        "k_nx",
        "k_nv",
        "tau",
        "p",
        "k_d",
    )
]


@pytest.mark.parametrize(("kw", "name"), AGENT_BAD, ids=[f"{k}" for k, _ in AGENT_BAD])
def test_agent_params_refused_with_their_name(kw: dict[str, Any], name: str) -> None:
    with pytest.raises(ConfigError, match=rf"\b{name}\b"):
        AgentParams(**kw).validate(TS, 2)


def test_nan_in_a_target_component_is_refused() -> None:
    with pytest.raises(ConfigError, match="x_r"):
        AgentParams(x_r=(0.0, math.nan)).validate(TS, 2)
    with pytest.raises(ConfigError, match="v_r"):
        AgentParams(v_r=(0.0, math.nan)).validate(TS, 2)
    with pytest.raises(ConfigError, match="x_r"):
        AgentParams(x_r=(0.0, 0.0)).validate(TS, 3)  # wrong number of components


WORLD_BAD: list[tuple[dict[str, Any], str]] = [
    ({"ts": 0.0}, "ts"),
    ({"ts": -0.02}, "ts"),
    ({"ts": math.nan}, "ts"),
    ({"ts": math.inf}, "ts"),
    ({"v_max": 0.0}, "v_max"),
    ({"v_max": math.nan}, "v_max"),
    ({"u_max": -1.0}, "u_max"),
    ({"u_max": math.nan}, "u_max"),
    ({"dim": 4}, "dim"),
    ({"pin_period": 0}, "pin_period"),
]


@pytest.mark.parametrize(("kw", "name"), WORLD_BAD, ids=[f"{k}" for k, _ in WORLD_BAD])
def test_world_params_refused_with_their_name(kw: dict[str, Any], name: str) -> None:
    with pytest.raises(ConfigError, match=rf"\b{name}\b"):
        WorldParams(**kw).validate()


def test_boundary_values_accepted() -> None:
    AgentParams(k_c=0.0, k_a=0.0, k_nx=0.0, k_nv=0.0, k_d=0.0).validate(TS, 2)
    AgentParams(k_d=50.0).validate(TS, 2)  # ts * k_d = 1 exactly
    AgentParams(p=1.0001, h=0.0).validate(TS, 2)
    WorldParams(v_max=math.inf).validate()


RESOLVE_BAD: list[tuple[dict[str, Any], str]] = [
    ({"ts": 0}, "ts"),
    ({"ts": "-0.1"}, "ts"),
    ({"ts": "nan"}, "ts"),
    ({"r": 0}, "r"),
    ({"r": "nan"}, "r"),
    ({"d_min": 20.0}, "d_min"),  # above every drawn d_max
    ({"d_min": 10.0, "d_max": 10.0}, "d_min"),
    ({"tau": 0}, "tau"),
    ({"p": 1}, "p"),
    ({"k_c": -1}, "k_c"),
    ({"k_a": "-2"}, "k_a"),
    ({"k_nx": -1}, "k_nx"),
    ({"k_nv": -1}, "k_nv"),
    ({"k_d": -1}, "k_d"),
    ({"k_d": "nan"}, "k_d"),
    ({"d0": "nan"}, "d0"),
    ({"v_max": "nan"}, "v_max"),
    ({"k_c": "abc"}, "k_c"),
    ({"negotiate": "maybe"}, "negotiate"),
]


@pytest.mark.parametrize(("values", "name"), RESOLVE_BAD, ids=[f"{k}" for k, _ in RESOLVE_BAD])
def test_resolve_with_overrides_refuses_with_the_name(values: dict[str, Any], name: str) -> None:
    sc = scenario.override(scenario.load("heterogeneous"), values)
    with pytest.raises(ConfigError, match=rf"\b{name}\b"):
        scenario.resolve(sc)


def test_infinite_integer_parameter_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="pin_period"):
        WorldParams.from_dict({"pin_period": "inf"})


# --- coercion and round trips -----------------------------------------------------------------


def test_from_dict_refuses_unknown_keys_and_bad_types() -> None:
    with pytest.raises(ConfigError, match="unknown parameter"):
        from_dict(AgentParams, {"kc": 1.0})
    with pytest.raises(ConfigError, match="pin_period"):
        WorldParams.from_dict({"pin_period": 2.5})
    with pytest.raises(ConfigError, match="k_c"):
        AgentParams.from_dict({"k_c": True})


def test_coerce() -> None:
    assert coerce(AgentParams, "negotiate", "off") is False
    assert coerce(AgentParams, "negotiate", "yes") is True
    assert coerce(AgentParams, "x_r", "1,2.5") == (1.0, 2.5)
    assert coerce(AgentParams, "k_c", "1e5") == 1e5
    assert coerce(WorldParams, "pin_period", "10") == 10


def test_with_dim_resizes_only_default_targets() -> None:
    assert with_dim(AgentParams(), 3).x_r == (0.0, 0.0, 0.0)
    assert with_dim(AgentParams(x_r=(1.0, 2.0)), 3).x_r == (1.0, 2.0)


def test_run_config_round_trips_through_json() -> None:
    run = scenario.resolve(scenario.override(scenario.load("heterogeneous"), {"seed": 3}))
    text = json.dumps(run.to_dict(), allow_nan=False)  # strict JSON: no Infinity for u_max
    back = RunConfig.from_dict(json.loads(text))
    assert back == run
    assert back.agents == run.agents and back.world == run.world and back.x0 == run.x0
    assert back.n == 7 and back.dim == 2 and back.duration == pytest.approx(60.0)


def test_run_config_validate_catches_shape_errors() -> None:
    run = scenario.resolve(scenario.override(scenario.load("heterogeneous"), {"steps": 1}))
    bad = RunConfig(
        name=run.name,
        seed=run.seed,
        steps=run.steps,
        spread=run.spread,
        world=run.world,
        agents=run.agents,
        x0=run.x0[:-1],
        v0=run.v0,
    )
    with pytest.raises(ConfigError, match="x0"):
        bad.validate()
    with pytest.raises(ConfigError, match="incomplete"):
        RunConfig.from_dict({"name": "x"})
