"""Issue 16 in the batched engine: obstacles, a moving target and robot classes give the
reference runner's numbers (within 1e-9 at every step, as tests/test_batch.py)."""

from __future__ import annotations

import numpy as np
import pytest
from test_batch import STEPS, TOL, assert_same, config

from engine import batch, runner
from protocol.config import ConfigError
from world.envmetrics import ENV_METRIC_NAMES


@pytest.mark.parametrize("name", ["obstacles", "corridor", "tracking", "mixed-robots"])
def test_each_new_scenario_as_one_batch_equals_the_reference(name: str) -> None:
    cfgs = [config(name, s, STEPS) for s in range(3)]
    got = batch.run_batch(cfgs)
    for g, c in zip(got, cfgs, strict=True):
        ref = runner.run(c)
        assert_same(g, ref)
        assert set(g.extra) == set(ref.extra)
        for m in ENV_METRIC_NAMES if c.environment else ():
            np.testing.assert_allclose(g.extra[m], ref.extra[m], rtol=TOL, atol=TOL)
    if name in ("obstacles", "corridor"):  # the steps met the obstacles
        assert min(r.extra["obstacle_dist"].min() for r in got) < cfgs[0].agents[0].d_obs


def test_a_batch_refuses_flocks_in_different_environments() -> None:
    with pytest.raises(ConfigError, match="same obstacles"):
        batch.run_batch([config("obstacles", 0, 10), config("corridor", 0, 10)])


def test_in_3d_a_sphere_a_wall_and_a_moving_target_equal_the_reference() -> None:
    from dataclasses import replace

    from protocol.environment import Environment

    env = Environment.from_dict(
        {
            "obstacles": [
                {"kind": "sphere", "centre": [16.0, 0.0, 0.0], "radius": 3.0},
                {"kind": "wall", "point": [0.0, 0.0, -12.0], "normal": [0.0, 0.0, 1.0]},
                {"kind": "segment", "a": [20.0, -9.0, 3.0], "b": [20.0, 9.0, 3.0], "radius": 0.5},
            ],
            "target": {"kind": "line", "start": [0.0, 0.0, 0.0], "velocity": [2.0, 0.0, 0.0]},
        },
        3,
    )
    cfgs = [replace(config("heterogeneous", s, STEPS, dim=3), environment=env) for s in (0, 1)]
    got = batch.run_batch(cfgs)
    for g, c in zip(got, cfgs, strict=True):
        ref = runner.run(c)
        assert_same(g, ref)
        np.testing.assert_allclose(g.extra["track_error"], ref.extra["track_error"], atol=TOL)
        assert ref.extra["obstacle_dist"].min() < c.agents[0].d_obs  # the obstacles acted
        assert ref.extra["collisions"].max() == 0
