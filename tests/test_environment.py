"""Issue 16: obstacles (beta-agents), target trajectories, robot classes, per-agent limits."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from agent.law import Agent
from agent.obstacles import add_beta_terms, beta_terms
from engine.runner import run
from protocol.config import AgentParams, ConfigError, WorldParams
from protocol.environment import (
    Environment,
    Segment,
    Sphere,
    Wall,
    beta_agents,
    obstacle_from_dict,
    signed_distance,
    trajectory_from_dict,
)
from protocol.geometry import norm
from protocol.observation import Observation
from runconfig import scenario
from world.physics import World

RNG = np.random.default_rng(16)


def points(n: int, dim: int, scale: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    return RNG.uniform(-scale, scale, (n, dim)), RNG.uniform(-3.0, 3.0, (n, dim))


def moved(ob: object, q: np.ndarray, p: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d qhat / dt when q moves at p, by central finite differences."""
    a, _, _ = beta_agents(ob, q + h * p, p)
    b, _, _ = beta_agents(ob, q - h * p, p)
    return (a - b) / (2 * h)


def on_boundary(ob: object, qhat: np.ndarray) -> None:
    np.testing.assert_allclose(signed_distance(ob, qhat), 0.0, atol=1e-9)


@pytest.mark.parametrize("dim", [2, 3])
def test_sphere_beta_agent_is_on_the_boundary_with_the_projected_velocity(dim: int) -> None:
    ob = Sphere(tuple([1.0, -2.0, 0.5][:dim]), 3.0)
    q, p = points(200, dim)
    qhat, phat, ok = beta_agents(ob, q, p)
    assert ok.all()
    on_boundary(ob, qhat)
    y = np.asarray(ob.centre)
    a = (q - y) / norm(q - y)[:, None]
    mu = ob.radius / norm(q - y)
    np.testing.assert_allclose(qhat, y + ob.radius * a, atol=1e-9)  # nearest boundary point
    np.testing.assert_allclose(np.sum(phat * a, axis=1), 0.0, atol=1e-9)  # tangent only
    tang = p - np.sum(p * a, axis=1)[:, None] * a
    np.testing.assert_allclose(phat, mu[:, None] * tang, atol=1e-9)  # mu P p
    # the beta-agent moves as the boundary point nearest to q does (finite difference)
    np.testing.assert_allclose(moved(ob, q, p), phat, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_wall_beta_agent_is_the_orthogonal_projection(dim: int) -> None:
    ob = obstacle_from_dict(
        {"kind": "wall", "point": [0.0, 2.0, 1.0][:dim], "normal": [1.0, 1.0, 0.0][:dim]}, dim
    )
    assert isinstance(ob, Wall) and math.isclose(float(norm(np.array(ob.normal))), 1.0)
    q, p = points(200, dim)
    qhat, phat, ok = beta_agents(ob, q, p)
    assert ok.all()
    on_boundary(ob, qhat)
    a = np.asarray(ob.normal)
    np.testing.assert_allclose(qhat - q, -signed_distance(ob, q)[:, None] * a, atol=1e-9)
    np.testing.assert_allclose(phat, p - (p @ a)[:, None] * a, atol=1e-12)  # P p
    np.testing.assert_allclose(moved(ob, q, p), phat, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_segment_beta_agent_is_on_the_capsule_and_moves_with_its_nearest_point(
    dim: int,
) -> None:
    ob = Segment(tuple([-4.0, 0.0, 0.0][:dim]), tuple([4.0, 3.0, 1.0][:dim]), 0.5)
    q, p = points(400, dim)
    qhat, phat, ok = beta_agents(ob, q, p)
    assert ok.all()
    on_boundary(ob, qhat)
    # qhat is the capsule's nearest boundary point: the segment's nearest point plus w a
    dense = np.asarray(ob.a) + np.linspace(0, 1, 20001)[:, None] * (
        np.asarray(ob.b) - np.asarray(ob.a)
    )
    for row in range(0, 400, 40):
        near = float(norm(dense - q[row]).min())
        assert abs(float(norm(qhat[row] - q[row])) - abs(near - ob.radius)) < 1e-3
    np.testing.assert_allclose(moved(ob, q, p), phat, rtol=1e-5, atol=1e-5)


def test_no_beta_agent_where_its_direction_is_undefined() -> None:
    _, _, ok = beta_agents(Sphere((0.0, 0.0), 2.0), np.zeros((1, 2)), np.ones((1, 2)))
    assert not ok.any()
    env = Environment((Sphere((0.0, 0.0), 2.0),))
    bx, bv = env.sense(np.zeros((1, 2)), np.zeros((1, 2)), np.array([13.0]))
    assert bx == [[]] and bv == [[]]


def test_the_world_senses_obstacles_within_each_agents_own_range() -> None:
    env = Environment((Sphere((10.0, 0.0), 2.0), Wall((0.0, -5.0), (0.0, 1.0))))
    w = World(WorldParams(), env)
    w.add(0, [0.0, 0.0], [1.0, 0.0], 9.0)  # disc's boundary 8 m away, wall 5 m: both
    w.add(1, [0.0, 3.0], [0.0, 0.0], 8.5)  # disc's boundary at 8.44, wall at 8 m: both
    w.add(2, [-5.0, 0.0], [0.0, 0.0], 6.0)  # disc 13 m away: only the wall
    obs, _, _ = w.observe()
    assert len(obs[0].bx) == 2 and len(obs[1].bx) == 2 and len(obs[2].bx) == 1
    np.testing.assert_allclose(obs[0].bx[0], [8.0, 0.0])
    np.testing.assert_allclose(obs[2].bx[0], [-5.0, -5.0])
    assert obs[0].x_r is None  # no target trajectory: each agent's own x_r


def test_the_beta_term_repels_within_d_obs_and_is_zero_beyond() -> None:
    p = AgentParams()
    agent = Agent(0, p, 0.02)
    d_beta = agent._d_beta
    for gap, sign in ((1.0, -1.0), (2.5, -1.0), (3.0, 0.0), (5.0, 0.0)):
        u = [0.0, 0.0]
        add_beta_terms([0.0, 0.0], [0.0, 0.0], [[gap, 0.0]], [[0.0, 0.0]], u, p.k_bx, p.k_bv,
                       p.eps, d_beta, p.h_obs)  # fmt: skip
        assert np.sign(u[0]) == sign and u[1] == 0.0, (gap, u)
    # the velocity term pulls the agent's velocity towards the beta-agent's
    u = [0.0, 0.0]
    add_beta_terms([0.0, 0.0], [1.0, 2.0], [[1.0, 0.0]], [[0.0, 2.0]], u, p.k_bx, p.k_bv,
                   p.eps, d_beta, p.h_obs)  # fmt: skip
    assert u[0] < 0.0 and u[1] == 0.0
    # the array form gives the same numbers (to the last bits of numpy's cos)
    rel, dv = RNG.uniform(-4, 4, (300, 2)), RNG.uniform(-2, 2, (300, 2))
    arr = beta_terms(rel, dv, p.k_bx, p.k_bv, p.eps, d_beta, p.h_obs)
    for row in range(300):
        u = [0.0, 0.0]
        add_beta_terms([0.0, 0.0], [0.0, 0.0], [rel[row].tolist()], [dv[row].tolist()], u,
                       p.k_bx, p.k_bv, p.eps, d_beta, p.h_obs)  # fmt: skip
        np.testing.assert_allclose(u, arr[row], rtol=1e-12, atol=1e-12)


def test_without_obstacles_or_target_the_observation_gives_the_paper_law() -> None:
    p = AgentParams()
    obs = Observation(3, [0.0, 0.0], [0.5, 0.0], True, [1], [[9.0, 1.0]], [[0.0, 1.0]])
    a, b = Agent(0, p, 0.02), Agent(0, p, 0.02)
    with_nothing = Observation(**{**obs.__dict__, "bx": [], "bv": []})
    assert a.step(obs) == b.step(with_nothing)
    # a reference in the beacon replaces the agent's own x_r, v_r
    c = Agent(0, p, 0.02)
    moved = Observation(**{**obs.__dict__, "x_r": [1.0, 0.0], "v_r": [0.0, 0.0]})
    assert c.step(moved) != Agent(0, p, 0.02).step(obs)


TRAJ = {
    "fixed": {"kind": "fixed", "point": [3.0, 4.0]},
    "line": {"kind": "line", "start": [1.0, -1.0], "velocity": [0.5, 0.25]},
    "circle": {"kind": "circle", "centre": [2.0, 0.0], "radius": 10.0, "omega": 0.2},
    "lemniscate": {"kind": "lemniscate", "centre": [0.0, 5.0], "size": 30.0, "omega": 0.05},
    "waypoints": {"kind": "waypoints", "points": [[0, 0], [10, 0], [10, 20]], "times": [5, 15, 40]},
}


@pytest.mark.parametrize("kind", list(TRAJ))
@pytest.mark.parametrize("dim", [2, 3])
def test_every_trajectorys_v_r_is_the_derivative_of_x_r(kind: str, dim: int) -> None:
    d = dict(TRAJ[kind])
    for key in ("point", "start", "velocity", "centre"):
        if key in d:
            d[key] = [*d[key], 1.5][:dim]
    if "points" in d:
        d["points"] = [[*pt, 2.0][:dim] for pt in d["points"]]
    tr = trajectory_from_dict(d, dim)
    h = 1e-5
    for t in np.linspace(0.0, 60.0, 241):
        if kind == "waypoints" and any(abs(t - b) < 2 * h for b in (5, 15, 40)):
            continue  # a corner: only the right derivative is defined (and used)
        x0, v0 = tr.at(t - h, dim)
        x1, _ = tr.at(t + h, dim)
        _, v = tr.at(t, dim)
        assert len(v) == len(x0) == dim
        np.testing.assert_allclose((np.array(x1) - np.array(x0)) / (2 * h), v, atol=1e-6)


def test_bad_environment_tables_are_refused_with_their_name() -> None:
    for bad, what in (
        ({"kind": "sphere", "centre": [0.0], "radius": 1.0}, "centre"),
        ({"kind": "sphere", "centre": [0.0, 0.0], "radius": -1.0}, "radius"),
        ({"kind": "wall", "point": [0.0, 0.0], "normal": [0.0, 0.0]}, "normal"),
        ({"kind": "segment", "a": [1.0, 1.0], "b": [1.0, 1.0], "radius": 1.0}, "differ"),
        ({"kind": "cube"}, "kind"),
        ({"kind": "sphere", "centre": [0.0, 0.0], "radius": 1.0, "colour": 3}, "unknown"),
    ):
        with pytest.raises(ConfigError, match=what):
            obstacle_from_dict(bad, 2)
    with pytest.raises(ConfigError, match="ascending"):
        trajectory_from_dict({"kind": "waypoints", "points": [[0, 0], [1, 1]], "times": [2, 1]}, 2)
    with pytest.raises(ConfigError, match="count"):
        scenario.from_dict({"name": "x", "classes": [{"r": 3.0}]})
    with pytest.raises(ConfigError, match="also drawn"):
        scenario.from_dict(
            {"name": "x", "classes": [{"count": 1, "d0": 3.0}], "draw": {"d0": {"uniform": [1, 2]}}}
        )


def test_per_agent_limits_bound_each_robot_and_leave_the_others() -> None:
    w = World(WorldParams(v_max=5.0))
    w.add(0, [0.0, 0.0], [0.0, 0.0], 13.0, u_max=2.0, v_max=1.0)
    w.add(1, [50.0, 0.0], [0.0, 0.0], 13.0)
    for _ in range(200):
        w.integrate({0: [100.0, 0.0], 1: [100.0, 0.0]})
    _, x, v, _ = w.arrays()
    assert math.isclose(v[0, 0], 1.0) and math.isclose(v[1, 0], 5.0)
    w2 = World(WorldParams(v_max=5.0))
    w2.add(0, [0.0, 0.0], [0.0, 0.0], 13.0, u_max=2.0)
    w2.integrate({0: [100.0, 0.0]})
    assert w2.arrays()[2][0, 0] == 0.02 * 2.0  # u limited to 2 m/s^2 before integration


def test_mixed_robots_classes_take_the_ids_in_order_and_the_world_applies_them() -> None:
    cfg = scenario.resolve(scenario.override(scenario.load("mixed-robots"), {"steps": 300}))
    r = [a.r for a in cfg.agents]
    assert r == [10.0] * 3 + [13.0] * 3 + [16.0] * 3
    assert [a.v_max_i for a in cfg.agents] == [1.5] * 3 + [3.0] * 3 + [math.inf] * 3
    plain = scenario.resolve(dataclasses.replace(scenario.load("mixed-robots"), classes=[]))
    assert [a.d_min for a in cfg.agents] == [a.d_min for a in plain.agents]  # same draws
    res = run(cfg)
    speed = norm(res.v)
    assert speed[:, :3].max() <= 1.5 + 1e-12 and speed[:, 3:6].max() <= 3.0 + 1e-12
    assert speed[:, 6:].max() > 3.0


def test_run_configs_with_an_environment_round_trip() -> None:
    from runconfig.run import RunConfig

    for name in ("obstacles", "corridor", "tracking", "mixed-robots"):
        cfg = scenario.resolve(scenario.load(name))
        assert RunConfig.from_dict(cfg.to_dict()) == cfg
    plain = scenario.resolve(scenario.load("heterogeneous"))
    assert "environment" not in plain.to_dict()  # open space: the map of before


@pytest.mark.parametrize(
    ("name", "drawn"),
    [
        ("obstacles", {"/world/obstacles"}),
        ("corridor", {"/world/obstacles"}),
        ("tracking", {"/world/target_path"}),
    ],
)
def test_the_recording_draws_obstacles_walls_and_the_target_path(
    name: str, drawn: set[str], tmp_path: Path
) -> None:
    from rerun.chunk import RrdReader

    from recorder.inprocess import record_run

    cfg = scenario.resolve(scenario.override(scenario.load(name), {"steps": 20}))
    _, path = record_run(cfg, tmp_path / f"{name}.rrd")
    entities = {ch.entity_path for ch in RrdReader(path).stream()}
    assert drawn <= entities and "/world/agents" in entities
    wall = dataclasses.replace(
        cfg, environment=Environment((Wall((0.0, -30.0), (0.0, 1.0)),)), name="wall"
    )
    _, path = record_run(wall, tmp_path / "wall.rrd")
    assert "/world/walls" in {ch.entity_path for ch in RrdReader(path).stream()}


def test_a_scenario_whose_agents_would_start_inside_an_obstacle_is_refused() -> None:
    data = {"name": "x", "obstacles": [{"kind": "sphere", "centre": [0.0, 0.0], "radius": 9.0}]}
    with pytest.raises(ConfigError, match="starts inside obstacle 0"):
        scenario.resolve(scenario.from_dict(data))


def test_a_run_configuration_inside_an_obstacle_or_a_point_segment_is_refused() -> None:
    """--config took a start inside a disc (the agent stayed trapped), and a segment whose
    |b - a|^2 underflows made every clearance NaN, hiding collisions."""
    from runconfig.run import RunConfig

    cfg = scenario.resolve(scenario.load("obstacles")).to_dict()
    ob = cfg["environment"]["obstacles"][0]
    x0 = [list(ob["centre"]), *cfg["x0"][1:]]
    with pytest.raises(ConfigError, match="agent 0 starts inside obstacle 0"):
        RunConfig.from_dict({**cfg, "x0": x0}).validate()
    point = {"kind": "segment", "a": [0.0, 100.0], "b": [1e-170, 100.0], "radius": 1.0}
    with pytest.raises(ConfigError, match="a and b must differ"):
        scenario.resolve(scenario.from_dict({"name": "x", "obstacles": [point]}))


def test_a_late_joiner_is_of_the_robot_class_its_id_falls_in() -> None:
    """Joiners got the scenario's [agent] and [draw] only: id 4 of mixed-robots (the medium
    class) flew with no limits, and a class that no agent within n had was never checked."""
    from runconfig.draws import extra_params

    sc = scenario.override(scenario.load("mixed-robots"), {"n": 3})
    run3 = scenario.resolve(sc)
    medium, aerial = extra_params(sc, 4), extra_params(sc, 7)
    full = scenario.resolve(scenario.load("mixed-robots"))
    assert (medium.r, medium.v_max_i, medium.u_max_i) == (
        full.agents[4].r, full.agents[4].v_max_i, full.agents[4].u_max_i)  # fmt: skip
    assert aerial.r == full.agents[7].r == 16.0 and run3.n == 3
    bad = [{"count": 3, "r": 10.0}, {"count": 3, "r": -1.0}]
    with pytest.raises(ConfigError, match="scenario class 1"):
        scenario.resolve(scenario.from_dict({"name": "x", "n": 3, "classes": bad}))


def test_the_export_of_a_run_with_obstacles_has_its_environment_metrics(tmp_path: Path) -> None:
    from procs import tool

    out = tmp_path / "run.npz"
    flags = ["--in-process", "--no-record", "--scenario", "obstacles", "--steps", "300"]
    assert tool("spawn").main([*flags, "--export", str(out)]) == 0
    with np.load(out) as z:
        assert z["obstacle_dist"].shape == (301,) and z["obstacle_dist"].min() > 0.0
        assert z["collisions"].max() == 0 and np.isnan(z["track_error"]).all()


def test_a_late_joiner_never_enters_inside_an_obstacle() -> None:
    from runconfig.draws import joiner_position, joiner_rng, place

    cfg = scenario.resolve(scenario.load("heterogeneous"))
    env = Environment((Sphere((0.0, 0.0), 8.0),))
    blocked = dataclasses.replace(cfg, environment=env)
    for i in range(7, 40):
        x = joiner_position(blocked, i, np.zeros((0, 2)))
        assert env.clearance(x[None])[0] >= 0.0
    # without obstacles the draw is the one of before
    before = place(joiner_rng(cfg.seed, 9), np.zeros((0, 2)), cfg.spread, 2)
    assert np.array_equal(joiner_position(cfg, 9, np.zeros((0, 2))), before)


@pytest.mark.parametrize(
    ("field", "value"),
    [("d_obs", 0.0), ("h_obs", 1.0), ("k_bx", -1.0), ("k_bv", -0.5), ("u_max_i", 0.0),
     ("v_max_i", -2.0), ("d_obs", math.inf)],
)  # fmt: skip
def test_bad_obstacle_gains_and_limits_are_refused_by_name(field: str, value: float) -> None:
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(AgentParams(), **{field: value}).validate(0.02, 2)


def test_unlimited_per_agent_limits_travel_as_nil_and_come_back() -> None:
    a = dataclasses.replace(AgentParams(), u_max_i=3.0)
    d = a.to_dict()
    assert d["v_max_i"] is None and d["u_max_i"] == 3.0
    assert AgentParams.from_dict(d) == a
