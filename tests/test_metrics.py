"""The run metrics measured many steps at once (world.metrics.steps_metrics, as the recorder
does) are those of one step at a time (step_metrics, as the in-process runner does), bit for
bit; and so is the sensing of many steps (world.physics.sense on (B, n, dim))."""

from __future__ import annotations

import numpy as np
import pytest

from world.metrics import METRIC_NAMES, SMALL_GRAPH, step_metrics, steps_metrics
from world.physics import sense


def random_steps(n: int, dim: int, steps: int, seed: int) -> tuple[np.ndarray, ...]:
    """B steps of n agents: positions spread so that the graph has several components some
    steps, memories with holes (NaN: never seen) and values outside the bounds."""
    rng = np.random.default_rng(seed)
    side = 2.5 * max(n, 1) ** (1 / dim) * rng.uniform(0.6, 1.6, (steps, 1, 1))
    x = rng.uniform(0, 1, (steps, n, dim)) * side
    v = rng.normal(size=(steps, n, dim))
    r = rng.uniform(2.0, 4.0, n)
    d = rng.uniform(0.5, 3.0, (steps, n, n))
    dhat = d + rng.normal(scale=0.2, size=(steps, n, n))
    holes = rng.random((steps, n, n)) < 0.2
    d[holes] = np.nan
    dhat[rng.random((steps, n, n)) < 0.1] = np.nan
    pins = rng.random((steps, n)) < 0.2
    d_min, d_max = np.full(n, 0.8), rng.uniform(2.0, 2.8, n)
    x_r = rng.normal(size=dim)
    return x, v, r, d, dhat, pins, d_min, d_max, x_r


@pytest.mark.parametrize("n", [0, 1, 2, 7, 9, 30, SMALL_GRAPH + 6])
@pytest.mark.parametrize("dim", [2, 3])
def test_a_batch_of_steps_measures_each_as_if_alone(n: int, dim: int) -> None:
    steps = 25
    x, v, r, d, dhat, pins, d_min, d_max, x_r = random_steps(n, dim, steps, seed=n * 10 + dim)
    s, dist = sense(x, r)
    for b in range(steps):  # the batched sensing is the sensing of each step
        s1, dist1 = sense(x[b], r)
        assert np.array_equal(s[b], s1) and np.array_equal(dist[b], dist1)
    got = steps_metrics(x, v, s, dist, pins, d, dhat, d_min, d_max, x_r)
    assert got.shape == (steps, len(METRIC_NAMES))
    one = [
        step_metrics(x[b], v[b], s[b], dist[b], pins[b], d[b], dhat[b], d_min, d_max, x_r)
        for b in range(steps)
    ]
    want = np.array([m.as_tuple() for m in one])
    assert np.array_equal(got, want, equal_nan=True)
    if n >= 7:  # the cases the test is for are there: edges, several components, NaN means
        comps = got[:, METRIC_NAMES.index("components")]
        assert (got[:, METRIC_NAMES.index("edges")] > 0).any() and (comps > 1).any()
        assert np.isfinite(got[:, METRIC_NAMES.index("sep_error")]).all()
        assert (got[:, METRIC_NAMES.index("violations")] > 0).any()


def test_a_step_measured_alone_and_in_a_batch_gives_the_same_bits() -> None:
    x, v, r, d, dhat, pins, d_min, d_max, x_r = random_steps(12, 2, 40, seed=3)
    s, dist = sense(x, r)
    whole = steps_metrics(x, v, s, dist, pins, d, dhat, d_min, d_max, x_r)
    for lo, hi in ((0, 1), (5, 6), (3, 17), (17, 40)):  # any cut of the same steps
        part = steps_metrics(
            x[lo:hi], v[lo:hi], s[lo:hi], dist[lo:hi], pins[lo:hi], d[lo:hi], dhat[lo:hi],
            d_min, d_max, x_r,
        )  # fmt: skip
        assert np.array_equal(part, whole[lo:hi], equal_nan=True)
