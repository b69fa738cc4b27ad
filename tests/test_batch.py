"""The batched engine (engine/batch.py) gives the reference runner's numbers.

Every step's positions and velocities within 1e-9 of ``engine.runner.run``, pins identical,
d and dhat within 1e-9 (NaN in the same places), integer metrics equal and the others within
1e-9, over 500 steps; the checks of other paths (k-d tree, u_max, trials) over 300.  Each
check runs with both kernels (the ``kernel`` fixture): the numpy step and the compiled one
(engine/compiled.py).
"""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from engine import batch, runner
from protocol.config import ConfigError
from runconfig import roles, scenario
from runconfig.kinds import KINDS
from runconfig.run import RunConfig
from world.metrics import METRIC_NAMES

TOL = 1e-9
STEPS = 500
COUNTS = ("edges", "components", "pins", "violations")


@functools.cache
def config(name: str, seed: int, steps: int = STEPS, **kw: object) -> RunConfig:
    sc = scenario.override(scenario.load(name), {"seed": seed, "steps": steps, **kw})
    return scenario.resolve(sc)


def assert_same(got: runner.RunResult, ref: runner.RunResult) -> None:
    """The batch result ``got`` is the reference ``ref`` at every step."""
    assert got.x.shape == ref.x.shape
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=TOL)
    np.testing.assert_allclose(got.v, ref.v, rtol=0, atol=TOL)
    assert np.array_equal(got.pins, ref.pins)
    for name in ("d", "dhat"):
        a, b = getattr(got, name), getattr(ref, name)
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        np.testing.assert_allclose(a, b, rtol=0, atol=TOL, equal_nan=True)
    for c, name in enumerate(METRIC_NAMES):
        a, b = got.metrics[:, c], ref.metrics[:, c]
        if name in COUNTS:
            assert np.array_equal(a, b), name
        else:
            np.testing.assert_allclose(a, b, rtol=TOL, atol=TOL, equal_nan=True, err_msg=name)


_REFERENCE: dict[str, runner.RunResult] = {}


def reference(cfg: RunConfig) -> runner.RunResult:
    """The reference run of ``cfg``, once for both kernels (a RunConfig with adversaries
    holds dicts: keyed by its repr)."""
    key = repr(cfg)
    if key not in _REFERENCE:
        _REFERENCE[key] = runner.run(cfg)
    return _REFERENCE[key]


@pytest.fixture(params=["numpy", "compiled"])
def kernel(request: pytest.FixtureRequest) -> str:
    """Both kernels of the batch engine: every check below runs with each."""
    return request.param


def check(cfg: RunConfig, kernel: str = "auto", **kw: object) -> None:
    assert_same(batch.run(cfg, kernel=kernel, **kw), reference(cfg))


def test_heterogeneous_seeds_as_one_batch_equal_the_reference(kernel: str) -> None:
    """Seeds 0-9 of the heterogeneous scenario, stepped as one batch of 10 flocks."""
    cfgs = [config("heterogeneous", s) for s in range(10)]
    for got, cfg in zip(batch.run_batch(cfgs, kernel=kernel), cfgs, strict=True):
        assert_same(got, reference(cfg))


def test_a_batch_is_its_single_runs_bit_for_bit(kernel: str) -> None:
    """Flocks in a batch never meet: each is, in every bit, the same flock run alone."""
    cfgs = [config("heterogeneous", s, 200) for s in (3, 4, 5)]
    together = batch.run_batch(cfgs, kernel=kernel)
    for got, cfg in zip(together, cfgs, strict=True):
        alone = batch.run(cfg, kernel=kernel)
        for name in ("x", "v", "pins", "d", "dhat", "metrics"):
            assert np.array_equal(getattr(got, name), getattr(alone, name), equal_nan=True)


@pytest.mark.parametrize("seed", range(5))
def test_fixed_heterogeneous(seed: int, kernel: str) -> None:
    check(config("fixed-heterogeneous", seed), kernel)


def test_homogeneous_seeds(kernel: str) -> None:
    """Homogeneous (n = 30) seeds 0-4, one batch, 500 steps."""
    cfgs = [config("homogeneous", s) for s in range(5)]
    for got, cfg in zip(batch.run_batch(cfgs, kernel=kernel), cfgs, strict=True):
        assert_same(got, reference(cfg))


def test_three_dimensions(kernel: str) -> None:
    check(config("heterogeneous", 1, dim=3), kernel)


@pytest.mark.parametrize("kind", sorted(KINDS))
@pytest.mark.parametrize("negotiate", [True, False])
@pytest.mark.parametrize("bump", [True, False])
def test_adversary_kinds_and_switches(kind: str, negotiate: bool, bump: bool, kernel: str) -> None:
    cfg = config("heterogeneous", 2, negotiate=negotiate, bump=bump)
    check(roles.assign(cfg, 2, kind), kernel)


def test_kdtree_index_and_sparse_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    """The large-flock paths (k-d tree neighbours, sorted-key memory) on a small flock."""
    monkeypatch.setattr(batch, "DENSE_MEMORY_MAX", 0)
    check(config("heterogeneous", 6, 300), index="kdtree")


def test_actuator_limit_and_pin_period(kernel: str) -> None:
    check(config("heterogeneous", 7, 300, u_max=3.0, pin_period=7), kernel)


def test_per_robot_limits(kernel: str) -> None:
    """mixed-robots: every agent's own r_i, u_max,i and v_max,i."""
    check(config("mixed-robots", 0, 300), kernel)


def test_coincident_neighbours_add_nothing(kernel: str) -> None:
    """D = 0 (docs/model.md): agents 0 and 1 at the same place; memory made, no term."""
    cfg = config("heterogeneous", 8, 100)
    x0 = list(cfg.x0)
    x0[1] = x0[0]
    check(replace(cfg, x0=tuple(x0)), kernel)


def test_recorded_every_kth_step_and_hooks_with_the_compiled_kernel() -> None:
    """The compiled step runs whole between the steps Python sees (recorded, hooked): the
    same arrays, metrics and hooked states as the numpy step."""
    cfg = config("heterogeneous", 9, 100)
    got, seen = {}, {}
    for kern in ("numpy", "compiled"):
        states: list[object] = []
        got[kern] = batch.run(cfg, kernel=kern, record_every=7, on_step=states.append)
        seen[kern] = states
    a, b = got["numpy"], got["compiled"]
    assert np.array_equal(a.extra["k"], b.extra["k"])
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=TOL)
    np.testing.assert_allclose(a.d, b.d, rtol=0, atol=TOL)
    np.testing.assert_allclose(a.metrics, b.metrics, rtol=TOL, atol=TOL)
    assert [s.k for s in seen["numpy"]] == [s.k for s in seen["compiled"]] == list(a.extra["k"])
    for s, t in zip(seen["numpy"], seen["compiled"], strict=True):
        assert np.array_equal(s.s, t.s) and np.array_equal(s.pins, t.pins)
        np.testing.assert_allclose(s.dhat, t.dhat, rtol=0, atol=TOL)


def test_the_compiled_step_over_threads_is_the_same_bits() -> None:
    """Flocks never meet: the compiled step split over threads gives every bit of one."""
    cfgs = [roles.assign(config("heterogeneous", s, 200), 1, "erratic") for s in range(5)]
    kw: dict[str, Any] = {"kernel": "compiled", "record_every": 50}  # whole steps between
    one = batch.run_batch(cfgs, threads=1, **kw)
    three = batch.run_batch(cfgs, threads=3, **kw)
    for a, b in zip(one, three, strict=True):
        for name in ("x", "v", "pins", "d", "dhat", "metrics"):
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name


def test_the_compiled_kernel_is_the_default_where_it_applies(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """heterogeneous runs compiled by default (the numpy step is never called); trust, the
    k-d tree and obstacles fall back, and asking for "compiled" there is an error."""
    from engine import compiled

    def numpy_step(*_: object) -> None:
        raise AssertionError("the numpy step ran")

    cfg = config("heterogeneous", 0, 20)
    with monkeypatch.context() as m:
        m.setattr(batch.Batch, "advance", numpy_step)
        batch.run_batch([cfg, cfg], record=False)
    assert compiled.ineligible(batch.Batch([cfg])) is None
    assert "k-d tree" in compiled.ineligible(batch.Batch([cfg], index="kdtree"))
    trust = config("heterogeneous", 0, 20, trust=True)
    assert "trust" in compiled.ineligible(batch.Batch([trust]))
    assert "obstacles" in compiled.ineligible(batch.Batch([config("obstacles", 0, 20)]))
    with pytest.raises(ConfigError, match="trust"):
        batch.run(trust, kernel="compiled")
    with pytest.raises(ConfigError, match="kernel"):
        batch.run(cfg, kernel="fortran")


def test_numba_that_will_not_load_falls_back_to_numpy_unless_compiled_is_asked_for(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Under ``ulimit -v`` LLVM's library fails to load (OSError): that was a traceback of
    numba's.  The default kernel now says so and runs the numpy step, with the same numbers;
    ``kernel="compiled"`` is refused in one line."""
    from engine import compiled

    def no_llvm(*_: object, **__: object) -> None:
        raise OSError("Could not find/load shared object file 'libllvmlite.so'")

    cfg = config("heterogeneous", 0, 20)
    want = batch.run(cfg, record=True, kernel="numpy")
    monkeypatch.setattr(compiled, "CompiledStep", no_llvm)
    with caplog.at_level("WARNING", logger="engine.compiled"):
        got = batch.run(cfg, record=True)
    assert np.array_equal(got.x, want.x) and np.array_equal(got.d, want.d, equal_nan=True)
    said = [r.getMessage() for r in caplog.records]
    assert any("the numpy kernel instead" in m and "libllvmlite" in m for m in said), said
    with pytest.raises(ConfigError, match="numba failed to load or compile .OSError"):
        batch.run(cfg, kernel="compiled")


def test_refuses_mixed_batches_and_batches_too_large() -> None:
    with pytest.raises(ConfigError, match="same n"):
        batch.run_batch([config("heterogeneous", 0), config("homogeneous", 0)])
    with pytest.raises(batch.BatchTooLarge, match="GiB"):
        batch.run_batch([config("heterogeneous", 0)] * 100, memory_limit=10_000_000)
    with pytest.raises(ConfigError, match="index"):
        batch.run(config("heterogeneous", 0), index="octree")


def test_progress_reports_steps_and_flocks() -> None:
    seen: list[batch.Progress] = []
    batch.run_batch([config("heterogeneous", 0, 50)] * 2, record=False, progress=seen.append)
    assert seen[-1].k == 50 and seen[-1].flocks == 2 and seen[-1].rate > 0


def test_trials_batch_rows_are_the_reference_rows() -> None:
    """study.runs: one cell's seeds as one batch give each seed's in-process metrics."""
    from study import runs

    cfgs = [roles.assign(config("heterogeneous", s, 300), 1, "far") for s in (0, 1)]
    for got, cfg in zip(runs.run_batch_inprocess(cfgs), cfgs, strict=True):
        ref = runs.run_inprocess(cfg)
        assert got.keys() == ref.keys()
        for key, val in ref.items():
            assert got[key] == pytest.approx(val, rel=1e-9, abs=1e-9, nan_ok=True), key


def test_grid_placement_is_the_one_by_one_placement() -> None:
    """runconfig.draws.place_all: the positions of place() agent by agent, in a tight box."""
    from runconfig import draws

    for dim in (2, 3):
        rng_a, rng_b = np.random.default_rng([5, 0]), np.random.default_rng([5, 0])
        want = np.zeros((0, dim))
        for _ in range(150):
            want = np.vstack([want, draws.place(rng_a, want, 30.0, dim)])
        assert np.array_equal(draws.place_all(rng_b, 150, 30.0, dim), want)


def test_large_scenario_keeps_the_paper_density() -> None:
    """large: the homogeneous law, n from --n, the side as sqrt(n / 30) times 80 m."""
    for n in (30, 120, 3000):
        cfg = scenario.resolve(scenario.override(scenario.load("large"), {"n": n, "steps": 1}))
        assert cfg.n == n and cfg.spread == pytest.approx(80.0 * (n / 30) ** 0.5)
        assert all(a.d0 == 10.0 and not a.negotiate for a in cfg.agents)
    explicit = scenario.override(scenario.load("large"), {"n": 120, "spread": 90.0})
    assert scenario.resolve(explicit).spread == 90.0


def test_spawn_in_process_engine_batch_exports_the_reference_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``tools/spawn.py --in-process --engine batch``: the export of the reference run."""
    spawn = _spawn()
    base = ["--in-process", "--steps", "60", "--seed", "4", "--no-record", "--quiet"]
    assert spawn.main([*base, "--engine", "batch", "--export", str(tmp_path / "b.npz")]) == 0
    assert spawn.main([*base, "--export", str(tmp_path / "r.npz")]) == 0
    b, r = np.load(tmp_path / "b.npz"), np.load(tmp_path / "r.npz")
    assert b.files == r.files and str(b["config"]) == str(r["config"])
    for key in ("x", "v", "d", "dhat"):
        np.testing.assert_allclose(b[key], r[key], rtol=0, atol=TOL, equal_nan=True)
    assert np.array_equal(b["pins"], r["pins"])
    assert "agents        7" in capsys.readouterr().out


def test_spawn_refuses_a_recording_that_would_not_fit(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    spawn = _spawn()
    monkeypatch.setattr(spawn, "available_bytes", lambda: 1_000_000)
    # n = 200: recorded dense ((n, n) d, dhat and heatmap); above 256 they are sparse
    args = ["--in-process", "--engine", "batch", "--scenario", "large", "--n", "200"]
    assert spawn.main([*args, "--steps", "2", "--record-dir", "/nonexistent"]) == 2
    err = capsys.readouterr().err
    assert "GiB" in err and "--no-record" in err


def test_spawn_refuses_a_kernel_without_the_batch_engine(
    capsys: pytest.CaptureFixture[str],
) -> None:
    spawn = _spawn()
    for args in (["--kernel", "compiled"], ["--in-process", "--kernel", "numpy"]):
        assert spawn.main([*args, "--steps", "2", "--no-record"]) == 2
        assert "--kernel goes with --in-process --engine batch" in capsys.readouterr().err


def _spawn() -> Any:
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "tools" / "spawn.py"
    spec = importlib.util.spec_from_file_location("spawn_under_test", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_reference_reports_progress_as_the_batch_engine_does(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An --in-process run of the reference engine printed nothing until its end (an hour's
    run: an hour of silence); its progress is the batch engine's, and the numbers unchanged."""
    from engine import runner

    monkeypatch.setattr(runner, "PROGRESS_SECONDS", 0.0)  # a report after every step
    cfg = scenario.resolve(scenario.override(scenario.load("heterogeneous"), {"steps": 40}))
    seen: list[runner.Progress] = []
    res = runner.run(cfg, progress=seen.append)
    assert [p.k for p in seen] == [*range(1, 41), 40]  # each step, then the end's
    assert all(p.steps == 40 and p.flocks == 1 and p.rate > 0 for p in seen)
    ref = runner.run(cfg)
    for a, b in ((res.x, ref.x), (res.v, ref.v), (res.d, ref.d), (res.dhat, ref.dhat)):
        assert np.array_equal(a, b, equal_nan=True)
