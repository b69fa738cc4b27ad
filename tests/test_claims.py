"""The paper's claims, as the issue states them, over fixed seeds (in-process runs).

- heterogeneous settles within 60 s for at least 7 of seeds 0-9, with no d_ij outside its
  agent's bounds at any step;
- fixed-heterogeneous (negotiation off) settles for at most 3 of the same seeds;
- homogeneous ends with one component and mean edge length within 10 +/- 0.5 m at 90 s for at
  least 4 of seeds 0-4.

The counts are printed (visible with ``pytest -rA``) and are in the assertion messages.
"""

from __future__ import annotations

import numpy as np

from engine.runner import RunResult, StepState, run
from runconfig import scenario
from runconfig.run import RunConfig
from world.metrics import settled_time


def resolved(name: str, seed: int) -> RunConfig:
    return scenario.resolve(scenario.override(scenario.load(name), {"seed": seed}))


def settled(res: RunResult) -> float | None:
    return settled_time(res.t, res.metric("max_speed"), res.metric("components"))


def test_heterogeneous_settles_within_bounds() -> None:
    times: dict[int, float | None] = {}
    outside: dict[int, int] = {}
    for seed in range(10):
        cfg = resolved("heterogeneous", seed)
        assert cfg.duration == 60.0
        lo = np.array([a.d_min for a in cfg.agents])[:, None]
        hi = np.array([a.d_max for a in cfg.agents])[:, None]
        count: list[int] = []

        def check(
            state: StepState, lo: np.ndarray = lo, hi: np.ndarray = hi, count: list[int] = count
        ) -> None:
            d = state.d
            count.append(int(np.sum(~np.isnan(d) & ((d < lo) | (d > hi)))))

        res = run(cfg, record=False, on_step=check)
        times[seed] = settled(res)
        outside[seed] = sum(count)
        assert len(count) == cfg.steps + 1  # every step was checked
    n_settled = sum(t is not None for t in times.values())
    report = ", ".join(f"{s}: {'never' if t is None else f'{t:.2f} s'}" for s, t in times.items())
    print(f"\nheterogeneous: settled {n_settled}/10 within 60 s ({report})")
    print(f"heterogeneous: d_ij outside bounds (agent-steps) per seed: {outside}")
    assert n_settled >= 7, f"heterogeneous settled for {n_settled}/10 seeds: {report}"
    assert sum(outside.values()) == 0, f"d_ij left its agent's bounds: {outside}"


def test_fixed_heterogeneous_does_not_come_to_rest() -> None:
    times = {
        seed: settled(run(resolved("fixed-heterogeneous", seed), record=False))
        for seed in range(10)
    }
    n_settled = sum(t is not None for t in times.values())
    print(f"\nfixed-heterogeneous: settled {n_settled}/10 within 60 s ({times})")
    assert n_settled <= 3, f"fixed-heterogeneous settled for {n_settled}/10 seeds: {times}"


def test_homogeneous_assembles_at_the_desired_separation() -> None:
    rows = {}
    for seed in range(5):
        cfg = resolved("homogeneous", seed)
        assert cfg.duration == 90.0
        res = run(cfg, record=False)
        rows[seed] = (int(res.metric("components")[-1]), float(res.metric("edge_mean")[-1]))
    ok = [s for s, (c, m) in rows.items() if c == 1 and abs(m - 10.0) <= 0.5]
    report = ", ".join(f"{s}: {c} comp, {m:.3f} m" for s, (c, m) in rows.items())
    print(f"\nhomogeneous: {len(ok)}/5 one component with mean edge in 10 +/- 0.5 m ({report})")
    assert len(ok) >= 4, f"homogeneous held for {len(ok)}/5 seeds: {report}"
