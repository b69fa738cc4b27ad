"""The trust extension (agent/trust.py, docs/model.md "Trust"): its dynamics, that it is off
by default and then the paper's law bit for bit, the batch engine's array form (equal to the
reference within 1e-9), lockstep processes (equal to the in-process run bit for bit) and the
claim of the issue over fixed seeds (batch engine: seconds)."""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from procs import Procs

from agent import trust
from agent.adversary import law_for
from agent.law import Agent
from engine import batch, runner
from protocol.config import AgentParams, ConfigError
from protocol.observation import Observation
from runconfig import roles, scenario
from runconfig.run import RunConfig
from study.runs import run_batch_inprocess
from world.metrics import false_distrust

TS = 0.02
unit = st.floats(0.0, 1.0, allow_nan=False)
rate = st.floats(1e-6, 1.0, allow_nan=False)


@functools.cache
def config(seed: int, kind: str | None, count: int, steps: int, **kw: object) -> RunConfig:
    sc = scenario.override(scenario.load("heterogeneous"), {"seed": seed, "steps": steps, **kw})
    cfg = scenario.resolve(sc)
    return roles.assign(cfg, count, kind) if count else cfg


# -- dynamics -------------------------------------------------------------------------------


def test_trust_decays_under_evidence_and_recovers_slowly_without() -> None:
    a_r, a_d = TS / 120.0, TS / 2.0
    w = 1.0
    for _ in range(100):  # 2 s of full evidence: about e^-1
        w = trust.trust_update1(w, 1.0, a_r, a_d)
    assert w == pytest.approx((1 - a_d) ** 100) and 0.3 < w < 0.4
    for _ in range(500):  # 10 s without: a twelfth of the way back
        w = trust.trust_update1(w, 0.0, a_r, a_d)
    assert 0.4 < w < 0.5
    assert trust.trust_update1(0.7, 0.0, a_r, a_d) > 0.7 > trust.trust_update1(0.7, 0.5, a_r, a_d)


@settings(max_examples=300, deadline=None)
@given(unit, unit, rate, rate)
def test_trust_stays_in_the_unit_interval(w: float, e: float, a_r: float, a_d: float) -> None:
    out = trust.trust_update1(w, e, a_r, a_d)
    assert 0.0 <= out <= 1.0
    arr = trust.trust_update(np.array([w]), np.array([e]), a_r, a_d)
    assert arr[0] == pytest.approx(out, abs=1e-15)
    assert 0.0 <= trust.gate1(out) <= 1.0


def test_evidence_has_a_dead_band_and_saturates() -> None:
    assert trust.evidence1(3.9, 4.0) == 0.0
    assert trust.evidence1(6.0, 4.0) == 0.5
    assert trust.evidence1(100.0, 4.0) == 1.0
    assert trust.distance_evidence1(4.6, 5.5, 1.0) == 0.0  # at least d_min - delta away
    assert trust.distance_evidence1(3.0, 5.5, 1.0) == 1.0  # below d_min - 2 delta


def test_residual_is_zero_inside_the_set_and_the_distance_outside() -> None:
    es = [[1.0, 0.0], [0.0, 1.0]]
    assert trust.residual1([0.5, -0.5], es, [0.0, -1.0], [1.0, 0.0]) == 0.0
    assert trust.residual1([3.0, 0.0], es, [0.0, -1.0], [1.0, 0.0]) == pytest.approx(2.0)
    assert trust.residual1([0.0, 0.0], [], [], []) == 0.0


def obs(step: int, x: list[float], nb: dict[int, list[float]], pinned: bool = False) -> Observation:
    ids = sorted(nb)
    return Observation(
        step, x, [0.0, 0.0], pinned, ids, [nb[j] for j in ids], [[0.0, 0.0]] * len(ids)
    )


def test_a_distrusted_neighbour_is_ignored_but_still_repelled_below_d_s() -> None:
    p = replace(AgentParams(), trust=True)
    a = trust.TrustAgent(0, p, TS)
    a.step(obs(0, [0.0, 0.0], {1: [4.0, 0.0]}))
    a.w[1] = 0.0
    assert a.step(obs(1, [0.0, 0.0], {1: [4.0, 0.0]})) == [0.0, 0.0]  # beyond d_s: nothing
    d_before = a.d[1]
    a.w[1] = 0.0
    u = a.step(obs(2, [0.0, 0.0], {1: [1.0, 0.0]}))
    assert u[0] < 0.0 and u[1] == 0.0  # below d_s = 2.5 m: pushed away from it
    assert a.d[1] == d_before  # and it takes no part in the negotiation


def test_a_step_that_raises_leaves_the_trust_state_as_it_was() -> None:
    """A step the law fails on (agent.process rejects it) changes no w_ij and not the
    remembered step k - 1; the agent then runs on as the paper's Agent does.  Before the fix
    a new neighbour kept w = 1 without a dhat, and every later step raised a KeyError."""
    p = replace(AgentParams(), trust=True)
    a, plain = trust.TrustAgent(9, p, TS), Agent(9, AgentParams(), TS)
    o0 = obs(0, [0.0, 0.0], {1: [5.0, 0.0], 2: [5.0, 1e-30]})  # j = 1, l = 2 1e-30 m apart
    assert a.step(o0) == plain.step(o0)
    w0, prev0 = dict(a.w), a._prev
    with pytest.raises(ArithmeticError):  # the residual of j = 1: cohesion at D_jl = 1e-30
        a.step(obs(1, [0.0, 0.0], {0: [-6.0, 0.0], 1: [5.0, 0.0], 2: [5.0, 1e-30]}))
    assert a.w == w0 and a._prev is prev0 and 0 not in a.w  # new neighbour 0: no w either
    o2 = obs(2, [0.0, 0.0], {0: [-6.0, 0.0], 1: [5.0, 0.0]})
    assert a.step(o2) == plain.step(o2)  # as if step 1 never came: the paper's command
    assert a.d == plain.d and a.dhat == plain.dhat and set(a.w) == {0, 1, 2}
    # a failing command (a new neighbour at D = 1e-30 from i) rolls back the trust update too
    a.w[1] = 0.7
    w2, prev2 = dict(a.w), a._prev
    with pytest.raises(ArithmeticError):
        a.step(obs(3, [0.0, 0.0], {1: [5.0, 0.0], 3: [1e-30, 0.0]}))
    assert a.w == w2 and a._prev is prev2


def test_with_full_trust_the_command_is_the_papers() -> None:
    nb = {1: [4.0, 1.0], 2: [-6.0, 3.0], 5: [0.5, 9.0]}
    plain = Agent(0, AgentParams(), TS)
    tr = trust.TrustAgent(0, replace(AgentParams(), trust=True), TS)
    for p in (False, True):
        assert tr.step(obs(0, [0.1, 0.2], nb, p)) == plain.step(obs(0, [0.1, 0.2], nb, p))
        tr.w = dict.fromkeys(tr.w, 1.0)


def test_law_for_gives_the_trust_agent_only_when_asked() -> None:
    assert type(law_for(0, AgentParams(), TS)) is Agent
    assert type(law_for(0, replace(AgentParams(), trust=True), TS)) is trust.TrustAgent
    assert not isinstance(
        law_for(0, replace(AgentParams(), trust=True), TS, "close"), trust.TrustAgent
    )


def test_invalid_trust_parameters_are_refused() -> None:
    for bad in (
        {"trust_decay": 0.01},
        {"trust_recover": 0.0},
        {"trust_tol": -1.0},
        {"trust_safe": -1.0},
        {"trust_safe": AgentParams().d_min},  # at d_min: the honest set past the bounds
    ):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            replace(AgentParams(), trust=True, **bad).validate(TS, 2)
    replace(AgentParams(), trust_decay=0.0).validate(TS, 2)  # not checked with trust off


# -- off by default: the paper's law bit for bit -------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(st.floats(0.5, 5.0), st.floats(1.0, 100.0), st.booleans(), st.booleans())
def test_trust_off_is_the_papers_law_bit_for_bit(
    tol: float, rec: float, res: bool, dist: bool
) -> None:
    """Whatever the trust_* parameters, with trust off every command is the paper law's."""
    p = replace(
        AgentParams(), trust_tol=tol, trust_recover=rec, trust_residual=res, trust_distance=dist
    )
    a, b = law_for(0, AgentParams(), TS), law_for(0, p, TS)
    rng = np.random.default_rng(int(tol * 1000))
    for k in range(20):
        nb = {j: list(rng.uniform(-10, 10, 2)) for j in range(1, 5)}
        assert a.step(obs(k, [0.0, 0.0], nb)) == b.step(obs(k, [0.0, 0.0], nb))
        assert a.d == b.d and a.dhat == b.dhat


def test_a_run_with_trust_off_is_the_default_run_bit_for_bit() -> None:
    ref = runner.run(config(0, "close", 1, 200))
    got = runner.run(config(0, "close", 1, 200, trust=False, trust_tol=0.5, trust_margin=3.0))
    assert np.array_equal(ref.x, got.x) and np.array_equal(ref.v, got.v)
    assert "trust" not in got.extra


# -- the batch engine -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "count", "seed"), [("close", 1, 0), ("drift", 2, 3), (None, 0, 1)]
)
def test_batch_equals_the_reference_with_trust_on(kind: str | None, count: int, seed: int) -> None:
    cfg = config(seed, kind, count, 400, trust=True)
    ref, got = runner.run(cfg), batch.run(cfg)
    for name in ("x", "v", "d", "dhat"):
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=0, atol=1e-9)
    a, b = got.extra["trust"], ref.extra["trust"]
    assert a.shape == (401, 7, 7) and np.array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    assert np.nanmin(a) >= 0.0 and np.nanmax(a) <= 1.0


def test_the_batch_residuals_in_chunks_keep_their_bits_and_the_estimate_covers_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """One residual call over every pair of a dense batch took memory cubic in n (361 MB at
    40 flocks of n = 30): the pairs now go in chunks of RESIDUAL_CELLS cells, which changes
    no bit, and needed_bytes counts the trust arrays and a chunk."""
    import tracemalloc

    from engine import trust_batch

    cfgs = [config(s, "close", 1, 6, trust=True, n=30) for s in range(4)]
    whole = batch.run_batch(cfgs, kernel="numpy")
    tracemalloc.start()
    try:
        monkeypatch.setattr(trust_batch, "RESIDUAL_CELLS", 4096)  # about 70 pairs a chunk
        chunked = batch.run_batch(cfgs, kernel="numpy")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    for a, b in zip(whole, chunked, strict=True):
        assert np.array_equal(a.x, b.x) and np.array_equal(a.v, b.v)
        assert np.array_equal(a.extra["trust"], b.extra["trust"], equal_nan=True)
    monkeypatch.undo()
    c0 = cfgs[0]
    est = batch.needed_bytes(len(cfgs), c0.n, c0.dim, c0.steps, True, 1, trust=True)
    assert est > batch.needed_bytes(len(cfgs), c0.n, c0.dim, c0.steps, True, 1)
    tracemalloc.start()
    try:
        batch.run_batch(cfgs, kernel="numpy")
        assert tracemalloc.get_traced_memory()[1] < est
    finally:
        tracemalloc.stop()
    assert peak < est


def test_the_distance_only_mechanism_in_the_batch_equals_the_reference() -> None:
    cfg = config(2, "close", 1, 300, trust=True, trust_residual=False)
    ref, got = runner.run(cfg), batch.run(cfg)
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.extra["trust"], ref.extra["trust"], rtol=0, atol=1e-9)


def test_no_residual_evidence_about_a_neighbour_that_may_feel_an_obstacle() -> None:
    """T4: an obstacle i senses closer than D_ij + d' may push j: no residual evidence."""
    assert trust.obstacle_near1([0.0, 0.0], [6.0, 0.0], 8.0, 3.0)  # 8 < 6 + 3
    assert not trust.obstacle_near1([0.0, 0.0], [4.0, 0.0], 8.0, 3.0)  # 8 >= 4 + 3
    assert not trust.obstacle_near1([0.0, 0.0], [6.0, 0.0], math.inf, 3.0)  # open space
    assert trust.nearest1([0.0, 0.0], [[3.0, 4.0], [0.0, 2.0]]) == 2.0
    assert trust.nearest1([0.0, 0.0], []) == math.inf
    xi, xj = np.array([[0.0, 0.0], [0.0, 0.0]]), np.array([[6.0, 0.0], [4.0, 0.0]])
    assert trust.obstacle_near(xi, xj, np.array([8.0, 8.0]), 3.0).tolist() == [True, False]


@functools.cache
def obstacle_config(seed: int, count: int, steps: int) -> RunConfig:
    sc = scenario.override(
        scenario.load("obstacles"), {"seed": seed, "steps": steps, "trust": True}
    )
    cfg = scenario.resolve(sc)
    return roles.assign(cfg, count, "close") if count else cfg


def test_batch_equals_the_reference_with_trust_on_among_obstacles() -> None:
    cfg = obstacle_config(0, 1, 1200)  # the flock reaches the discs after about 10 s
    ref, got = runner.run(cfg), batch.run(cfg)
    assert np.nanmin(ref.extra["obstacle_dist"]) < 5.0  # it came near them
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.extra["trust"], ref.extra["trust"], rtol=0, atol=1e-9)


def test_obstacles_do_not_make_honest_neighbours_distrusted() -> None:
    """Seeds 0-9 of ``obstacles``, no adversary, trust on: an obstacle's push on a neighbour
    is not read as evidence (T4), so no honest pair is ever distrusted and the flock settles
    as with trust off (before T4: 7/10 settled, up to 10 pairs distrusted)."""
    rows = run_batch_inprocess([obstacle_config(s, 0, 4500) for s in range(10)])
    assert [r["false_distrust_max"] for r in rows] == [0] * 10
    assert sum(not math.isnan(r["honest_settled_time"]) for r in rows) >= 9


# -- lockstep processes ---------------------------------------------------------------------------


def test_lockstep_with_trust_equals_in_process_bit_for_bit(procs: Procs, router: str) -> None:
    from test_processes import start_flock

    steps = 300
    scen = ("--trust", "on", "--adversaries", "1", "--adversary-kind", "close")
    w, agents, trace = start_flock(procs, router, "trust", steps, range(7), scen=scen)
    assert w.wait(120) == 0, w.text()[-3000:]
    for a in agents.values():
        assert a.wait(10) == 0, a.text()[-2000:]
    got = np.load(trace)
    ref = runner.run(config(0, "close", 1, steps, trust=True))
    assert got["x"].shape == ref.x.shape == (steps + 1, 7, 2)
    assert np.array_equal(got["x"], ref.x) and np.array_equal(got["v"], ref.v)


# -- the claim ------------------------------------------------------------------------------------


def test_trust_settles_the_honest_flock_despite_a_close_adversary() -> None:
    """Seeds 0-9, 90 s, 1 close adversary: the honest agents settle (max honest speed < 0.05
    m/s, honest graph one component, to the end) in >= 8 seeds with trust on, <= 3 off (one
    batch of 20 flocks: trust is per agent)."""
    cfgs = [config(s, "close", 1, 4500, trust=on) for on in (True, False) for s in range(10)]
    rows = run_batch_inprocess(cfgs)
    settled = [not math.isnan(r["honest_settled_time"]) for r in rows]
    on, off = sum(settled[:10]), sum(settled[10:])
    print(f"honest flock settled within 90 s, 1 close adversary: trust on {on}/10, off {off}/10")
    assert all(r["honest_viol"] == 0 for r in rows)
    assert on >= 8 and off <= 3, (on, off)


def test_false_distrust_counts_honest_pairs_below_one_half() -> None:
    w = np.array([[np.nan, 0.4, 0.1], [0.9, np.nan, 0.2], [np.nan, 0.3, np.nan]])
    assert false_distrust(w, np.array([True, True, False])) == 1
