"""Unit tests of the agent's law (agent/law.py): each formula of model steps 5-7, and properties.

The expected values are computed here from the issue's formulas, independently of the module.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.law import Agent, bump, bump1, bump_gradient, cohesion, negotiated, rho, sigma
from protocol.config import AgentParams
from protocol.geometry import norm
from protocol.observation import Observation

TS = 0.02


def obs(
    x: tuple[float, ...],
    neighbours: dict[int, tuple[tuple[float, ...], tuple[float, ...]]],
    v: tuple[float, ...] = (0.0, 0.0),
    pinned: bool = False,
    step: int = 0,
) -> Observation:
    """An observation with the neighbours given as {id: (x_j, v_j)}, ordered by id."""
    ids = sorted(neighbours)
    dim = len(x)
    xs = np.array([neighbours[j][0] for j in ids], dtype=float).reshape(len(ids), dim)
    vs = np.array([neighbours[j][1] for j in ids], dtype=float).reshape(len(ids), dim)
    return Observation(step, np.array(x, float), np.array(v, float), pinned, ids, xs, vs)


# --- norm and sigma ---------------------------------------------------------------------------


def test_norm_is_euclidean_over_last_axis() -> None:
    v = np.array([[3.0, 4.0], [0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(norm(v), [5.0, 0.0, math.sqrt(2.0)])
    assert float(norm(np.array([1.0, 2.0, 2.0]))) == pytest.approx(3.0)


@pytest.mark.parametrize("z", [0.0, 1.0, 5.0, 10.0, 13.0])
@pytest.mark.parametrize("eps", [0.1, 0.5, 1.0])
def test_sigma_formula(z: float, eps: float) -> None:
    assert sigma(z, eps) == pytest.approx((math.sqrt(1.0 + eps * z * z) - 1.0) / eps)


def test_sigma_zero_and_monotone() -> None:
    assert sigma(0.0, 0.1) == 0.0
    z = np.linspace(0.0, 20.0, 201)
    assert np.all(np.diff(sigma(z, 0.1)) > 0)


# --- rho_h ------------------------------------------------------------------------------------


@pytest.mark.parametrize("h", [0.0, 0.2, 0.5, 0.9])
def test_rho_values_at_and_around_h_and_1(h: float) -> None:
    tiny = 1e-9
    if h > 0:
        assert rho(0.0, h) == 1.0
        assert rho(h - tiny, h) == 1.0
    assert rho(h, h) == pytest.approx(1.0)  # cosine branch starts at 1: continuous at h
    assert rho(h + tiny, h) == pytest.approx(1.0, abs=1e-6)
    assert rho((1.0 + h) / 2.0, h) == pytest.approx(0.5)
    assert rho(1.0, h) == pytest.approx(0.0, abs=1e-15)
    assert rho(1.0 - tiny, h) == pytest.approx(0.0, abs=1e-6)
    assert rho(1.0 + tiny, h) == 0.0
    assert rho(2.0, h) == 0.0


def test_rho_cosine_branch_formula() -> None:
    h = 0.2
    a = np.linspace(h, 1.0, 17)
    np.testing.assert_allclose(rho(a, h), 0.5 * (1.0 + np.cos(np.pi * (a - h) / (1.0 - h))))


def test_rho_is_nonincreasing_in_unit_interval() -> None:
    a = np.linspace(0.0, 1.5, 301)
    r = rho(a, 0.2)
    assert np.all(np.diff(r) <= 1e-15)
    assert np.all((r >= 0.0) & (r <= 1.0))


# --- bump V_b ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("d_min", "d_max"), [(5.0, 15.0), (6.3, 9.1), (1.0, 1.5)])
@pytest.mark.parametrize("p", [1.5, 2.0, 4.0])
def test_bump_support_peak_symmetry(d_min: float, d_max: float, p: float) -> None:
    mid = 0.5 * (d_min + d_max)
    half = 0.5 * (d_max - d_min)
    assert bump(d_min, d_min, d_max, p) == 0.0
    assert bump(d_max, d_min, d_max, p) == 0.0
    assert bump(d_min - 1.0, d_min, d_max, p) == 0.0
    assert bump(d_max + 1.0, d_min, d_max, p) == 0.0
    assert bump(0.0, d_min, d_max, p) == 0.0
    assert bump(mid, d_min, d_max, p) == 1.0
    off = np.linspace(0.01, 0.99, 25) * half
    np.testing.assert_allclose(
        bump(mid - off, d_min, d_max, p), bump(mid + off, d_min, d_max, p), rtol=1e-9
    )
    # exp(-(lam^2 / (1 - lam^2))^p): the sign is outside the power
    s = mid + 0.5 * half
    lam = 0.5
    assert bump(s, d_min, d_max, p) == pytest.approx(math.exp(-((lam**2 / (1 - lam**2)) ** p)))


def test_bump_decreases_away_from_the_midpoint() -> None:
    s = np.linspace(10.0, 14.999, 200)
    assert np.all(np.diff(bump(s, 5.0, 15.0, 4.0)) <= 0)


@settings(max_examples=200, deadline=None)
@given(
    d_min=st.floats(0.1, 50.0),
    width=st.floats(0.01, 50.0),
    p=st.floats(1.01, 8.0),
    u=st.floats(-2.0, 3.0),
)
def test_bump_property_zero_outside_in_unit_interval_inside(
    d_min: float, width: float, p: float, u: float
) -> None:
    d_max = d_min + width
    s = d_min + u * width
    b = float(bump(s, d_min, d_max, p))
    if d_min < s < d_max:
        assert 0.0 <= b <= 1.0
        # strictly positive, unless exp(-(lam^2 / (1 - lam^2))^p) underflows to 0
        lam = 2.0 * (s - 0.5 * (d_min + d_max)) / width
        if (lam * lam / (1.0 - lam * lam)) ** p < 700.0:
            assert b > 0.0
    else:
        assert b == 0.0


def test_the_scalar_bump_is_the_limit_an_ulp_inside_a_bound() -> None:
    """Rounding can make lam^2 exactly 1 a float step inside a bound (about 6 % of the
    heterogeneous draws' bounds), and (lam^2 / (1 - lam^2))^p overflows for a large p there:
    the scalar bump the agents run gave ZeroDivisionError and OverflowError; it is 0, as the
    array form."""
    rng = np.random.default_rng(5)
    cases = [(1.0, 3.4, 4.0), (5.0, 15.0, 30.0)]
    cases += [
        (float(a), float(b), 4.0)
        for a, b in zip(rng.uniform(5, 7, 300), rng.uniform(9, 13, 300), strict=True)
    ]
    hit = 0
    for d_min, d_max, p in cases:
        for s in (math.nextafter(d_min, d_max), math.nextafter(d_max, d_min)):
            for _ in range(3):
                val = bump1(s, d_min, d_max, p)
                assert val == float(bump(s, d_min, d_max, p))
                assert 0.0 <= val < 1e-300
                lam = 2.0 * (s - 0.5 * (d_min + d_max)) / (d_max - d_min)
                hit += lam * lam == 1.0
                s = math.nextafter(s, 0.5 * (d_min + d_max))
    assert hit >= 10  # the inputs do reach the rounding case
    # everywhere else the scalar form is the formula, to the bit of the law's evaluation order
    for s in np.linspace(5.001, 14.999, 101):
        lam = 2.0 * (s - 0.5 * 20.0) / 10.0
        assert bump1(float(s), 5.0, 15.0, 4.0) == math.exp(
            -((lam * lam / (1.0 - lam * lam)) ** 4.0)
        )


def test_the_array_bump_is_zero_where_rounding_puts_lam_past_one() -> None:
    """A float step inside a bound, rounding can make lam^2 a little above 1: with a
    non-integer p, (lam^2 / (1 - lam^2))^p was NaN in the array form (the batch engine's),
    which the negotiation then kept in d_ij for good; the scalar form gave 0."""
    d_min, d_max = 1.3269665047467436, 9.082329444245127
    s = math.nextafter(d_min, d_max)
    lam = 2.0 * (s - 0.5 * (d_min + d_max)) / (d_max - d_min)
    assert lam * lam > 1.0  # the rounding case itself
    for p in (3.5, 4.0):
        assert bump1(s, d_min, d_max, p) == 0.0
        assert float(bump(s, d_min, d_max, p)) == 0.0
    d = negotiated(np.array([5.0]), np.array([s]), 0.1, bump(s, d_min, d_max, 3.5))
    assert d.tolist() == [5.0]


def test_bump_gradient_matches_finite_differences_and_is_zero_outside() -> None:
    d_min, d_max, p = 5.0, 15.0, 4.0
    s = np.linspace(5.5, 14.5, 37)
    h = 1e-6
    fd = (bump(s + h, d_min, d_max, p) - bump(s - h, d_min, d_max, p)) / (2 * h)
    np.testing.assert_allclose(bump_gradient(s, d_min, d_max, p), fd, rtol=1e-5, atol=1e-8)
    assert bump_gradient(10.0, d_min, d_max, p) == 0.0
    for out in (4.0, 5.0, 15.0, 16.0):
        assert bump_gradient(out, d_min, d_max, p) == 0.0


# --- cohesion ---------------------------------------------------------------------------------


def _cohesion_one(d: float, x_i: np.ndarray, x_j: np.ndarray, k_c: float = 1e5) -> np.ndarray:
    rel = (x_i - x_j)[None, :]
    return cohesion(np.array([d]), norm(rel), rel, k_c)[0]


def test_cohesion_zero_at_desired_separation() -> None:
    for d in (5.0, 7.5, 10.0, 12.9):
        x_j = np.array([1.0, -2.0])
        direction = np.array([0.6, 0.8])
        u = _cohesion_one(d, x_j + d * direction, x_j)
        np.testing.assert_allclose(u, 0.0, atol=1e-12)


def test_cohesion_repulsive_below_attractive_above() -> None:
    d = 10.0
    x_j = np.zeros(2)
    e = np.array([1.0, 0.0])  # x_i - x_j direction
    for dist in (6.0, 9.0, 9.99):
        u = _cohesion_one(d, dist * e, x_j)
        assert u[0] > 0 and u[1] == 0  # pushes i away from j
    for dist in (10.01, 11.0, 12.9):
        u = _cohesion_one(d, dist * e, x_j)
        assert u[0] < 0 and u[1] == 0  # pulls i towards j


def test_cohesion_formula_and_gain() -> None:
    d, dist, k_c = 8.0, 11.0, 1e5
    x_i = np.array([0.0, dist, 0.0])
    u = _cohesion_one(d, x_i, np.zeros(3), k_c)
    mag = 6.0 * k_c * (d**6 / dist**13 - 1.0 / dist**7)
    np.testing.assert_allclose(u, [0.0, mag, 0.0], rtol=1e-12)
    np.testing.assert_allclose(_cohesion_one(d, x_i, np.zeros(3), 2 * k_c), 2 * u, rtol=1e-12)


# --- Agent.step: command (step 6) -------------------------------------------------------------


def expected_command(
    p: AgentParams,
    x: np.ndarray,
    v: np.ndarray,
    d: list[float],
    xs: np.ndarray,
    vs: np.ndarray,
    pinned: bool,
) -> np.ndarray:
    """u_i of model step 6, written out neighbour by neighbour."""
    u = np.zeros_like(x)
    sig = lambda z: (math.sqrt(1 + p.eps * z * z) - 1) / p.eps  # noqa: E731
    for dij, xj, vj in zip(d, xs, vs, strict=True):
        dist = math.sqrt(float(np.sum((x - xj) ** 2)))
        u += 6 * p.k_c * (dij**6 / dist**13 - 1 / dist**7) * (x - xj) / dist
        a = sig(dist) / sig(p.r)
        if a < p.h:
            w = 1.0
        elif a <= 1:
            w = 0.5 * (1 + math.cos(math.pi * (a - p.h) / (1 - p.h)))
        else:
            w = 0.0
        u += p.k_a * w * (vj - v)
    if pinned:
        u -= p.k_nx * (x - np.array(p.x_r)) + p.k_nv * (v - np.array(p.v_r))
    return u


def test_command_matches_the_formula_with_d0_on_first_sight() -> None:
    p = AgentParams(d0=9.0, x_r=(1.0, -1.0), v_r=(0.5, 0.0))
    agent = Agent(0, p, TS)
    o = obs(
        (0.3, 0.4),
        {2: ((8.0, 1.0), (0.2, -0.1)), 5: ((-3.0, 7.0), (1.0, 1.0))},
        v=(0.1, 0.2),
        pinned=True,
    )
    u = agent.step(o)
    want = expected_command(p, o.x, o.v, [9.0, 9.0], o.xs, o.vs, pinned=True)
    np.testing.assert_allclose(u, want, rtol=1e-12, atol=1e-12)


def test_command_uses_the_memory_before_this_steps_negotiation() -> None:
    p = AgentParams(d0=9.0)
    agent = Agent(0, p, TS)
    o = obs((0.0, 0.0), {1: ((11.0, 0.0), (0.0, 0.0))})
    agent.step(o)
    d_before = agent.d[1]
    assert d_before != 9.0  # the first step negotiated
    u = agent.step(o)
    want = expected_command(p, o.x, o.v, [d_before], o.xs, o.vs, pinned=False)
    np.testing.assert_allclose(u, want, rtol=1e-12)


def test_alignment_weight_uses_own_range_and_sigma_ratio() -> None:
    # k_c = 0 isolates the alignment term
    p = AgentParams(k_c=0.0, r=13.0)
    agent = Agent(0, p, TS)
    for dist in (1.0, 5.0, 10.0, 12.5):
        u = agent.step(obs((0.0, 0.0), {1: ((dist, 0.0), (0.0, 1.0))}))
        a = float(sigma(dist, p.eps) / sigma(p.r, p.eps))
        np.testing.assert_allclose(u, [0.0, p.k_a * float(rho(a, p.h))], rtol=1e-12)


def test_lone_unpinned_agent_has_zero_command_and_pinned_one_navigates() -> None:
    p = AgentParams(x_r=(2.0, 0.0), v_r=(0.0, 1.0))
    a = Agent(0, p, TS)
    np.testing.assert_array_equal(a.step(obs((5.0, 5.0), {}, v=(1.0, 1.0))), [0.0, 0.0])
    u = a.step(obs((5.0, 5.0), {}, v=(1.0, 1.0), pinned=True))
    np.testing.assert_allclose(u, [-(2.0 * 3.0 + 4.5 * 1.0), -(2.0 * 5.0 + 4.5 * 0.0)])


def test_command_in_three_dimensions() -> None:
    p = AgentParams(x_r=(0.0, 0.0, 0.0), v_r=(0.0, 0.0, 0.0))
    agent = Agent(0, p, TS)
    o = obs((0.0, 0.0, 0.0), {1: ((3.0, 4.0, 5.0), (0.0, 0.0, 1.0))}, v=(0.0, 0.0, 0.0))
    u = agent.step(o)
    assert len(u) == 3
    want = expected_command(p, o.x, o.v, [p.d0], o.xs, o.vs, pinned=False)
    np.testing.assert_allclose(u, want, rtol=1e-12)


# --- memory and negotiation (steps 5 and 7) ---------------------------------------------------


def test_first_sight_initialises_d_and_dhat_to_d0() -> None:
    p = AgentParams(d0=8.0, negotiate=False)
    agent = Agent(3, p, TS)
    agent.step(obs((0.0, 0.0), {0: ((9.0, 0.0), (0, 0)), 7: ((0.0, 12.0), (0, 0))}))
    assert agent.d == {0: 8.0, 7: 8.0}
    assert agent.dhat == {0: 8.0, 7: 8.0}


def test_negotiation_off_keeps_memory_fixed() -> None:
    agent = Agent(0, AgentParams(d0=8.0, negotiate=False), TS)
    for _ in range(20):
        agent.step(obs((0.0, 0.0), {1: ((12.0, 0.0), (0, 0))}))
    assert agent.d == {1: 8.0} and agent.dhat == {1: 8.0}


def test_filter_then_bump_weighted_update_one_step() -> None:
    p = AgentParams(d0=9.0, d_min=5.0, d_max=15.0, tau=0.5, k_d=10.0, p=4.0)
    agent = Agent(0, p, TS)
    dist = 12.0
    agent.step(obs((0.0, 0.0), {1: ((0.0, dist), (0, 0))}))
    dhat = 9.0 + (TS / 0.5) * (dist - 9.0)
    lam = 2 * (dhat - 10.0) / 10.0
    vb = math.exp(-((lam**2 / (1 - lam**2)) ** 4))
    d = 9.0 - TS * 10.0 * vb * (9.0 - dhat)  # uses the new dhat
    assert agent.dhat[1] == pytest.approx(dhat, rel=1e-14)
    assert agent.d[1] == pytest.approx(d, rel=1e-14)
    # a second step continues from the stored values
    agent.step(obs((0.0, 0.0), {1: ((0.0, dist), (0, 0))}))
    dhat2 = dhat + (TS / 0.5) * (dist - dhat)
    lam2 = 2 * (dhat2 - 10.0) / 10.0
    d2 = d - TS * 10.0 * math.exp(-((lam2**2 / (1 - lam2**2)) ** 4)) * (d - dhat2)
    assert agent.dhat[1] == pytest.approx(dhat2, rel=1e-14)
    assert agent.d[1] == pytest.approx(d2, rel=1e-14)


def test_filter_converges_to_the_observed_distance() -> None:
    agent = Agent(0, AgentParams(d0=6.0, d_min=5.0, d_max=15.0), TS)
    for _ in range(500):  # 10 s = 20 tau
        agent.step(obs((0.0, 0.0), {1: ((11.0, 0.0), (0, 0))}))
    assert agent.dhat[1] == pytest.approx(11.0, abs=1e-6)
    assert agent.d[1] == pytest.approx(11.0, abs=1e-3)  # d follows dhat inside the bounds


def test_d_moves_toward_dhat_only_inside_bounds() -> None:
    # d_max = 9: the observed distance 12 drives dhat out of (d_min, d_max) on the first step
    p = AgentParams(d0=8.9, d_min=5.0, d_max=9.0)
    agent = Agent(0, p, TS)
    agent.step(obs((0.0, 0.0), {1: ((12.0, 0.0), (0, 0))}))
    assert agent.dhat[1] > 9.0
    assert agent.d[1] == 8.9  # V_b(dhat) = 0: d unchanged
    for _ in range(50):
        agent.step(obs((0.0, 0.0), {1: ((12.0, 0.0), (0, 0))}))
    assert agent.d[1] == 8.9
    # inside the bounds it moves toward dhat, without overshooting it
    agent2 = Agent(0, AgentParams(d0=8.0, d_min=5.0, d_max=15.0), TS)
    agent2.step(obs((0.0, 0.0), {1: ((12.0, 0.0), (0, 0))}))
    assert 8.0 < agent2.d[1] < agent2.dhat[1]
    agent3 = Agent(0, AgentParams(d0=12.0, d_min=5.0, d_max=15.0), TS)
    agent3.step(obs((0.0, 0.0), {1: ((7.0, 0.0), (0, 0))}))
    assert agent3.dhat[1] < agent3.d[1] < 12.0


def test_bump_off_weights_the_update_by_one() -> None:
    p = AgentParams(d0=8.9, d_min=5.0, d_max=9.0, bump=False)
    agent = Agent(0, p, TS)
    agent.step(obs((0.0, 0.0), {1: ((12.0, 0.0), (0, 0))}))
    dhat = 8.9 + (TS / p.tau) * (12.0 - 8.9)
    assert agent.d[1] == pytest.approx(8.9 - TS * p.k_d * (8.9 - dhat))


def test_out_of_range_memory_is_kept_and_not_reinitialised() -> None:
    agent = Agent(0, AgentParams(d0=9.0), TS)
    seen = obs((0.0, 0.0), {1: ((11.0, 0.0), (0, 0)), 2: ((0.0, 7.0), (0, 0))})
    for _ in range(5):
        agent.step(seen)
    d1, h1 = agent.d[1], agent.dhat[1]
    for _ in range(5):  # neighbour 1 out of range
        agent.step(obs((0.0, 0.0), {2: ((0.0, 7.0), (0, 0))}))
    assert agent.d[1] == d1 and agent.dhat[1] == h1
    agent.step(seen)  # back: continues from the kept values, not from d0
    assert agent.dhat[1] == pytest.approx(h1 + (TS / 0.5) * (11.0 - h1))


def test_memory_rows_export_layout() -> None:
    agent = Agent(1, AgentParams(d0=9.0), TS)
    agent.step(obs((0.0, 0.0), {0: ((11.0, 0.0), (0, 0)), 3: ((0.0, 7.0), (0, 0))}))
    d, dh = agent.memory_rows(5)
    assert np.isnan(d[[1, 2, 4]]).all() and np.isnan(dh[[1, 2, 4]]).all()
    assert d[0] == agent.d[0] and d[3] == agent.d[3]
    assert dh[0] == agent.dhat[0] and dh[3] == agent.dhat[3]


# --- property: an agent whose d0 is inside its bounds never leaves them -----------------------


@st.composite
def bounded_agent(draw: st.DrawFn) -> tuple[AgentParams, list[list[tuple[int, float, float]]]]:
    d_min = draw(st.floats(0.5, 10.0))
    d_max = d_min + draw(st.floats(0.05, 10.0))
    d0 = draw(st.floats(d_min, d_max))
    tau = draw(st.floats(TS, 5.0))
    k_d = draw(st.floats(0.0, 1.0 / TS))  # validation refuses ts * k_d > 1
    p = draw(st.floats(1.01, 6.0))
    r = draw(st.floats(1.0, 30.0))
    params = AgentParams(r=r, d0=d0, d_min=d_min, d_max=d_max, tau=tau, k_d=k_d, p=p)
    params.validate(TS, 2)
    # per step: a random set of neighbours (id, x, y) anywhere within range
    steps = draw(
        st.lists(
            st.lists(
                st.tuples(
                    st.integers(1, 6),
                    st.floats(0.05, 1.0),  # distance as a fraction of r
                    st.floats(0.0, 2 * math.pi),
                ),
                max_size=4,
                unique_by=lambda t: t[0],
            ),
            min_size=1,
            max_size=60,
        )
    )
    return params, steps


@settings(max_examples=120, deadline=None)
@given(bounded_agent())
def test_property_d_never_leaves_its_bounds(
    case: tuple[AgentParams, list[list[tuple[int, float, float]]]],
) -> None:
    params, steps = case
    agent = Agent(0, params, TS)
    for k, nbrs in enumerate(steps):
        neighbours = {
            j: ((f * params.r * math.cos(th) * 0.999, f * params.r * math.sin(th) * 0.999), (0, 0))
            for j, f, th in nbrs
        }
        agent.step(obs((0.0, 0.0), neighbours, step=k))
        for j, dj in agent.d.items():
            assert params.d_min <= dj <= params.d_max, (k, j, dj)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    d_min=st.floats(1.0, 8.0),
    width=st.floats(0.5, 8.0),
    frac=st.floats(0.0, 1.0),
)
def test_property_bounds_hold_with_random_positions_and_velocities(
    seed: int, d_min: float, width: float, frac: float
) -> None:
    """Random neighbour positions and velocities (numpy-drawn) over 200 steps."""
    rng = np.random.default_rng(seed)
    d_max = d_min + width
    params = AgentParams(d0=d_min + frac * width, d_min=d_min, d_max=d_max)
    agent = Agent(0, params, TS)
    x = rng.uniform(-5, 5, size=2)
    for k in range(200):
        m = int(rng.integers(0, 5))
        ids = sorted(rng.choice(8, size=m, replace=False).tolist())
        pts = x + rng.uniform(-params.r, params.r, size=(m, 2)) * 0.7
        vel = rng.normal(size=(m, 2))
        o = Observation(k, x, rng.normal(size=2), bool(rng.integers(0, 2)), ids, pts, vel)
        u = agent.step(o)
        assert np.all(np.isfinite(u))
        d = np.array(list(agent.d.values()))
        assert np.all((d >= d_min) & (d <= d_max))
