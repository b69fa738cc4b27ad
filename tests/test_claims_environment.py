"""Issue 16's claims over seeds 0-9 (the batched engine, equal to the in-process reference
within 1e-9: tests/test_batch_environment.py), printed with ``pytest -rA``:

- ``obstacles``: no agent ever inside an obstacle; the flock reaches the target area (its
  centroid within TARGET_AREA of x_r) and settles (world.metrics.settled_time) within the
  scenario's 90 s in at least 7 of 10 seeds; no honest d_ij outside its agent's bounds;
- ``corridor``: the same claims for the two walls narrowing to a gap;
- ``mixed-robots``: no robot faster than its own v_max,i; at least 7 of 10 settle in the
  target area; no honest d_ij outside its bounds;
- ``tracking``: the centroid's tracking error ||mean x - x_r(t)|| over t in [20, 90] s has a
  mean below TRACK_MEAN in at least 8 of 10 seeds and never exceeds TRACK_MAX in any (the
  bounds measured, docs/model.md "Results measured").
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from engine.batch import Batch, Pairs, run_batch
from runconfig import scenario
from runconfig.run import RunConfig
from world.metrics import settled_time

TARGET_AREA = 8.0  # m: a flock of 7 at 5-13 m separations spans about twice this
TRACK_MEAN = 8.0  # m
TRACK_MAX = 30.0  # m


def configs(name: str) -> list[RunConfig]:
    return [
        scenario.resolve(scenario.override(scenario.load(name), {"seed": s})) for s in range(10)
    ]


def outside_bounds(
    cfgs: list[RunConfig],
) -> tuple[list[int], Callable[[int, Batch, Pairs, np.ndarray], None]]:
    """A step hook counting every remembered honest d_ij outside its agent's bounds."""
    lo = np.array([a.d_min for c in cfgs for a in c.agents])
    hi = np.array([a.d_max for c in cfgs for a in c.agents])
    n = cfgs[0].n
    count = [0]

    def hook(k: int, b: Batch, pr: Pairs, m: np.ndarray) -> None:
        d = b.memory.state["d"][: b.N * n].reshape(b.N, n)
        count[0] += int(np.sum(~np.isnan(d) & ((d < lo[:, None]) | (d > hi[:, None]))))

    return count, hook


def check_crossing(name: str) -> None:
    cfgs = configs(name)
    count, hook = outside_bounds(cfgs)
    res = run_batch(cfgs, record=False, on_step=hook)
    rows = {}
    for seed, r in enumerate(res):
        st = settled_time(r.t, r.metric("max_speed"), r.metric("components"))
        rows[seed] = (
            st,
            float(r.metric("centroid_dist")[-1]),
            float(r.extra["obstacle_dist"].min()),
        )
    ok = [s for s, (st, cd, _) in rows.items() if st is not None and cd < TARGET_AREA]
    report = ", ".join(
        f"{s}: {'never' if st is None else f'{st:.1f} s'}, {cd:.1f} m, clear {od:.2f} m"
        for s, (st, cd, od) in rows.items()
    )
    print(f"\n{name}: settled in the target area {len(ok)}/10 ({report})")
    print(f"{name}: honest d_ij outside bounds (agent-steps): {count[0]}")
    assert all(r.extra["collisions"].max() == 0 for r in res), report
    assert min(od for *_, od in rows.values()) > 0.0, report
    assert len(ok) >= 7, report
    assert count[0] == 0


def test_obstacles_crossed_without_collision_and_settled_in_the_target_area() -> None:
    check_crossing("obstacles")


def test_corridor_passed_without_collision_and_settled_in_the_target_area() -> None:
    check_crossing("corridor")


def test_tracking_error_of_the_lemniscate_stays_within_the_measured_bound() -> None:
    cfgs = configs("tracking")
    res = run_batch(cfgs, record=False)
    k0 = int(round(20.0 / cfgs[0].world.ts))
    err = [r.extra["track_error"][k0:] for r in res]
    means = [float(e.mean()) for e in err]
    maxes = [float(e.max()) for e in err]
    report = ", ".join(
        f"{s}: mean {a:.2f} max {b:.2f} m"
        for s, (a, b) in enumerate(zip(means, maxes, strict=True))
    )
    print(f"\ntracking: centroid error over 20-90 s ({report})")
    assert sum(m < TRACK_MEAN for m in means) >= 8, report
    assert max(maxes) < TRACK_MAX, report


def test_mixed_robots_settle_at_the_target_within_each_robots_limits() -> None:
    cfgs = configs("mixed-robots")
    count, hook = outside_bounds(cfgs)
    res = run_batch(cfgs, record=True, on_step=hook)
    vmax = np.array([min(a.v_max_i, cfgs[0].world.v_max) for a in cfgs[0].agents])
    times = {}
    for seed, r in enumerate(res):
        assert np.all(np.sqrt((r.v**2).sum(axis=2)) <= vmax + 1e-12)  # every robot's own
        st = settled_time(r.t, r.metric("max_speed"), r.metric("components"))
        times[seed] = st if float(r.metric("centroid_dist")[-1]) < TARGET_AREA else None
    report = ", ".join(f"{s}: {'never' if t is None else f'{t:.1f} s'}" for s, t in times.items())
    n_ok = sum(t is not None for t in times.values())
    print(f"\nmixed-robots: settled in the target area {n_ok}/10 ({report})")
    assert n_ok >= 7, report
    assert count[0] == 0
