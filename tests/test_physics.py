"""Tests of the world (world/physics.py): sensing, graph, pins, observations and integration."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from protocol.config import WorldParams
from protocol.geometry import norm, pair_distances
from protocol.observation import Observation
from world.physics import World, components, graph, limit, select_pins, sense


def adjacency(n: int, edges: list[tuple[int, int]]) -> np.ndarray:
    a = np.zeros((n, n), dtype=bool)
    for i, j in edges:
        a[i, j] = a[j, i] = True
    return a


def pinned(adj: np.ndarray) -> set[int]:
    return set(np.flatnonzero(select_pins(adj)).tolist())


# --- sensing and graph (steps 1-2) ------------------------------------------------------------


def test_sensing_is_strict_and_per_agent_range() -> None:
    x = np.array([[0.0, 0.0], [8.0, 0.0], [0.0, 13.0]])
    r = np.array([13.0, 5.0, 20.0])
    s, dist = sense(x, r)
    np.testing.assert_allclose(dist[0, 1], 8.0)
    assert s[0, 1] and not s[1, 0]  # asymmetric: 0 senses 1, 1 does not sense 0
    assert not s[0, 2]  # D = 13 = r_0: not sensed (strict)
    assert s[2, 0] and s[2, 1]  # 2 has the longest range
    assert not s.diagonal().any()


def test_edge_needs_mutual_sensing() -> None:
    x = np.array([[0.0, 0.0], [8.0, 0.0], [0.0, 12.0]])
    r = np.array([13.0, 5.0, 13.0])
    s, _ = sense(x, r)
    a = graph(s)
    assert (a == a.T).all()
    assert not a[0, 1] and not a[1, 0]  # one-way sensing gives no edge
    assert a[0, 2] and a[2, 0]
    assert not a[1, 2]


def test_components_are_sorted_and_ordered_by_smallest_index() -> None:
    a = adjacency(7, [(5, 1), (1, 3), (6, 0), (2, 4)])
    assert components(a) == [[0, 6], [1, 3, 5], [2, 4]]
    assert components(np.zeros((3, 3), dtype=bool)) == [[0], [1], [2]]


# --- pins (step 3) ----------------------------------------------------------------------------


def test_pins_star_centre_and_its_leaves() -> None:
    assert pinned(adjacency(4, [(2, 0), (2, 1), (2, 3)])) == {0, 1, 2, 3}


def test_pins_tie_goes_to_the_smallest_id() -> None:
    # cycle: every degree is 2, no leaves, one pin: the smallest id
    assert pinned(adjacency(4, [(0, 1), (1, 2), (2, 3), (3, 0)])) == {0}
    # K4 minus the edge {0, 2}: degrees 2, 3, 2, 3 -> tie between 1 and 3
    assert pinned(adjacency(4, [(0, 1), (0, 3), (1, 2), (1, 3), (2, 3)])) == {1}
    # path 0-1-2-3: max-degree tie between 1 and 2, plus the two leaves
    assert pinned(adjacency(4, [(0, 1), (1, 2), (2, 3)])) == {0, 1, 3}
    # the same path labelled 3-2-0-1: max-degree tie between 2 and 0 -> 0
    assert pinned(adjacency(4, [(3, 2), (2, 0), (0, 1)])) == {0, 1, 3}


def test_pins_two_components_with_leaves_and_a_lone_agent() -> None:
    # component A: triangle 1-4-6 plus a pendant 6-0 (deg 6 = 3, leaf 0)
    # component B: cycle 2-5-7-8 (all degree 2, pin 2)
    # lone agent 3
    a = adjacency(9, [(1, 4), (4, 6), (6, 1), (6, 0), (2, 5), (5, 7), (7, 8), (8, 2)])
    assert len(components(a)) == 3
    assert pinned(a) == {6, 0, 2, 3}


def test_pins_single_edge_and_lone_agents() -> None:
    assert pinned(adjacency(2, [(0, 1)])) == {0, 1}
    assert pinned(np.zeros((3, 3), dtype=bool)) == {0, 1, 2}
    assert pinned(np.zeros((1, 1), dtype=bool)) == {0}


def make_world(
    points: dict[int, tuple[float, ...]],
    r: float = 13.0,
    vel: dict[int, tuple[float, ...]] | None = None,
    **kw: float,
) -> World:
    """A world through its public API only (add); velocities 0 unless given."""
    w = World(WorldParams(**kw))
    for i, x in points.items():
        w.add(i, x, (vel or {}).get(i, (0.0,) * len(x)), r)
    return w


def state(w: World, i: int) -> tuple[np.ndarray, np.ndarray]:
    """(x_i, v_i) read through World.arrays()."""
    ids, x, v, _ = w.arrays()
    a = ids.index(i)
    return x[a].copy(), v[a].copy()


def test_world_pins_use_ids_so_ties_go_to_the_smallest_id() -> None:
    # ids added out of order and not contiguous: cycle 9-4-7-2 (square of side 10)
    w = make_world({9: (0.0, 0.0), 4: (10.0, 0.0), 7: (10.0, 10.0), 2: (0.0, 10.0)})
    obs, _, _ = w.observe()
    assert {i for i, o in obs.items() if o.pinned} == {2}
    assert w.pins == {2}


def test_pins_kept_between_recomputations() -> None:
    # triangle 0-1-2 (all degree 2): pin {0}
    # agent 0 flies off at 100 m/s (ts = 1 s): from k = 1 on, lone 0 and the edge 1-2,
    # whose pins would be {0, 1, 2}
    fly = {0: (-100.0, -100.0)}
    w = make_world(
        {0: (0.0, 0.0), 1: (10.0, 0.0), 2: (5.0, 8.0)}, vel=fly, ts=1.0, v_max=1e3, pin_period=10
    )
    obs, _, _ = w.observe()
    assert {i for i, o in obs.items() if o.pinned} == {0}
    w.integrate({})
    for k in range(1, 10):
        obs, _, _ = w.observe()
        assert w.k == k
        assert {i for i, o in obs.items() if o.pinned} == {0}, k
        assert obs[1].ids == [2]  # the sensing itself is current
        w.integrate({})
    obs, _, _ = w.observe()  # k = 10: recomputed
    assert {i for i, o in obs.items() if o.pinned} == {0, 1, 2}


def test_pin_period_one_recomputes_every_step() -> None:
    fly = {0: (-100.0, -100.0)}
    w = make_world(
        {0: (0.0, 0.0), 1: (10.0, 0.0), 2: (5.0, 8.0)}, vel=fly, ts=1.0, v_max=1e3, pin_period=1
    )
    obs, _, _ = w.observe()
    assert w.pins == {0}
    w.integrate({})
    w.observe()
    assert w.pins == {0, 1, 2}


# --- observations (step 4) --------------------------------------------------------------------


def test_observation_has_only_neighbours_ordered_by_id() -> None:
    pts = {8: (0.0, 0.0), 3: (5.0, 0.0), 11: (0.0, -6.0), 1: (-4.0, 1.0), 6: (40.0, 40.0)}
    w = World(WorldParams())
    for i, x in pts.items():
        w.add(i, x, (float(i), -float(i)), 13.0)
    obs, s, dist = w.observe()
    assert sorted(obs) == [1, 3, 6, 8, 11]
    o = obs[8]
    assert o.step == 0
    assert o.ids == [1, 3, 11]  # 6 is out of range; ascending id, not insertion order
    np.testing.assert_array_equal(o.x, [0.0, 0.0])
    np.testing.assert_array_equal(o.v, [8.0, -8.0])
    np.testing.assert_array_equal(o.xs, [pts[1], pts[3], pts[11]])
    np.testing.assert_array_equal(o.vs, [[1.0, -1.0], [3.0, -3.0], [11.0, -11.0]])
    assert obs[6].ids == [] and obs[6].xs.shape == (0, 2)
    assert s.shape == dist.shape == (5, 5)


def test_observation_carries_nothing_else() -> None:
    names = {f.name for f in dataclasses.fields(Observation)}
    # the obstacles as beta-agents (bx, bv) and the moving reference (x_r, v_r): issue 16
    assert names == {"step", "x", "v", "pinned", "ids", "xs", "vs", "bx", "bv", "x_r", "v_r"}
    w = World(WorldParams())  # open space: no beta-agent and no reference, the paper's law
    w.add(0, [0.0, 0.0], [0.0, 0.0], 13.0)
    o = w.observe()[0][0]
    assert o.bx == [] and o.bv == [] and o.x_r is None and o.v_r is None


def test_observation_respects_asymmetric_ranges() -> None:
    w = World(WorldParams())
    w.add(0, (0.0, 0.0), (0.0, 0.0), 13.0)
    w.add(1, (8.0, 0.0), (0.0, 0.0), 5.0)
    obs, _, _ = w.observe()
    assert obs[0].ids == [1]
    assert obs[1].ids == []
    # no edge: both are lone agents, both pinned
    assert obs[0].pinned and obs[1].pinned


def test_removed_agent_is_not_sensed_and_loses_its_pin() -> None:
    w = make_world({0: (0.0, 0.0), 1: (5.0, 0.0), 2: (50.0, 0.0)})
    w.observe()
    assert 2 in w.pins
    w.remove(2)
    obs, _, _ = w.observe()
    assert sorted(obs) == [0, 1] and 2 not in w.pins


def test_add_checks_the_dimension() -> None:
    w = World(WorldParams(dim=3))
    with pytest.raises(ValueError):
        w.add(0, (0.0, 0.0), (0.0, 0.0, 0.0), 13.0)
    w.add(0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 13.0)
    obs, _, _ = w.observe()
    assert obs[0].x.shape == (3,)


# --- integration (step 8) ---------------------------------------------------------------------


def test_position_first_with_the_old_velocity() -> None:
    w = make_world({0: (1.0, 2.0)}, vel={0: (1.0, -1.0)}, ts=0.02, v_max=100.0)
    w.integrate({0: np.array([10.0, 20.0])})
    x, v = state(w, 0)
    np.testing.assert_allclose(x, [1.0 + 0.02 * 1.0, 2.0 - 0.02 * 1.0])
    np.testing.assert_allclose(v, [1.0 + 0.02 * 10.0, -1.0 + 0.02 * 20.0])
    assert w.k == 1


def test_speed_limit_after_integration() -> None:
    w = make_world({0: (0.0, 0.0)}, vel={0: (3.0, 3.9)}, ts=0.1, v_max=5.0)
    w.integrate({0: np.array([30.0, 40.0])})  # v + ts u = (6, 7.9), |.| > 5
    x, v = state(w, 0)
    np.testing.assert_allclose(x, [0.3, 0.39])  # old velocity, not the clipped one
    v_new = np.array([6.0, 7.9])
    np.testing.assert_allclose(v, v_new * 5.0 / np.linalg.norm(v_new))
    assert np.linalg.norm(v) == pytest.approx(5.0)


def test_actuator_limit_clips_the_command() -> None:
    w = make_world({0: (0.0, 0.0)}, ts=0.1, u_max=1.0, v_max=100.0)
    w.integrate({0: np.array([3.0, 4.0])})
    np.testing.assert_allclose(state(w, 0)[1], [0.1 * 0.6, 0.1 * 0.8])
    w2 = make_world({0: (0.0, 0.0)}, ts=0.1, u_max=10.0, v_max=100.0)
    w2.integrate({0: np.array([3.0, 4.0])})  # below the limit: unchanged
    np.testing.assert_allclose(state(w2, 0)[1], [0.3, 0.4])


def test_unlimited_by_default_and_missing_command_is_zero() -> None:
    assert math.isinf(WorldParams().u_max) and WorldParams().v_max == 5.0
    w = make_world({0: (0.0, 0.0), 1: (50.0, 0.0)}, vel={1: (1.0, 0.0)}, ts=0.02)
    w.integrate({0: np.array([1000.0, 0.0])})
    np.testing.assert_allclose(state(w, 0)[1], [5.0, 0.0])  # only v_max limits it
    np.testing.assert_allclose(state(w, 1)[1], [1.0, 0.0])
    np.testing.assert_allclose(state(w, 1)[0], [50.02, 0.0])


def test_limit() -> None:
    np.testing.assert_array_equal(limit(np.array([0.0, 0.0]), 1.0), [0.0, 0.0])
    np.testing.assert_array_equal(limit(np.array([0.3, 0.4]), 1.0), [0.3, 0.4])
    np.testing.assert_allclose(limit(np.array([3.0, 4.0]), 1.0), [0.6, 0.8])
    np.testing.assert_allclose(limit(np.array([0.0, 2.0, 0.0]), 0.5), [0.0, 0.5, 0.0])


def test_pair_distances_are_the_norm_of_every_difference_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    for n, dim in ((0, 2), (1, 2), (7, 2), (40, 3)):
        x = rng.normal(size=(n, dim)) * 20
        want = norm(x[:, None, :] - x[None, :, :])
        np.testing.assert_array_equal(pair_distances(x), want)
        # and norm is sqrt of the squares summed in component order, as a Python loop does it
        for i in range(n):
            for j in range(n):
                q = 0.0
                for c in range(dim):
                    d = float(x[i, c]) - float(x[j, c])
                    q += d * d
                assert want[i, j] == math.sqrt(q)
