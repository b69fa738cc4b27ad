"""Recording, export and review of a large flock (issue 12): --record-every K and the sparse
per-pair data above world.pairs.DENSE_PAIRS_MAX_N agents (no (n, n) array anywhere)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("CI", "1")  # Rerun sends no analytics on CI

from engine import batch  # noqa: E402
from recorder.inprocess import record_run  # noqa: E402
from recorder.readback import load  # noqa: E402
from runconfig import scenario  # noqa: E402
from world.metrics import METRIC_NAMES  # noqa: E402
from world.pairs import DENSE_PAIRS_MAX_N, default_record_every, recorded  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import review  # noqa: E402
import spawn  # noqa: E402

N = 300  # just above DENSE_PAIRS_MAX_N: recorded sparse, and still a fraction of a second
STEPS, EVERY = 40, 7


def large(n: int = N, steps: int = STEPS):
    sc = scenario.override(scenario.load("large"), {"n": n, "steps": steps, "seed": 1})
    return scenario.resolve(sc)


@pytest.fixture(scope="module")
def big(tmp_path_factory: pytest.TempPathFactory):
    cfg = large()
    path = tmp_path_factory.mktemp("large") / "big.rrd"
    res, _ = record_run(
        cfg, path, "big", engine="batch", record_every=EVERY, run_options={"record_every": EVERY}
    )
    return cfg, res, path


def test_every_kth_step_and_the_last_are_recorded(big: tuple) -> None:
    cfg, res, path = big
    assert N > DENSE_PAIRS_MAX_N
    rec = load(path)
    ks = [k for k in range(STEPS + 1) if recorded(k, STEPS, EVERY)]
    assert ks[-1] == STEPS and ks[1] == EVERY
    assert rec.k.tolist() == ks == res.extra["k"].tolist()
    assert rec.d is None and rec.dhat is None and len(rec.pairs) == len(ks)
    assert np.array_equal(rec.x, res.x) and np.array_equal(rec.pins, res.pins)
    np.testing.assert_array_equal(rec.metrics, res.metrics[ks])
    # the pairs read back are the engine's at those steps, edges included
    off = res.extra["pair_offsets"]
    for a, p in enumerate(rec.pairs):
        lo, hi = off[a], off[a + 1]
        assert np.array_equal(p.i, res.extra["pair_i"][lo:hi])
        assert np.array_equal(p.j, res.extra["pair_j"][lo:hi])
        np.testing.assert_array_equal(p.d, res.extra["pair_d"][lo:hi])
        np.testing.assert_array_equal(p.dhat, res.extra["pair_dhat"][lo:hi])
    last = rec.pairs[-1].edges()
    assert last[0].size == res.metric("edges")[-1]


def test_sparse_pairs_are_the_dense_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    """One flock stepped dense and sparse (the threshold lowered): the sparse pairs are the
    dense state's sensed entries, d, dhat, D and edges, every step."""
    from world import pairs

    cfg = large(n=60, steps=15)
    dense: list = []
    batch.run(cfg, record=False, on_step=dense.append)
    monkeypatch.setattr(pairs, "DENSE_PAIRS_MAX_N", 10)
    thin: list = []
    batch.run(cfg, record=False, on_step=thin.append)
    assert len(dense) == len(thin) == 16
    for a, b in zip(dense, thin, strict=True):
        assert b.d is None and b.pairs is not None
        p = b.pairs
        i, j = np.nonzero(a.s)
        assert np.array_equal(p.i, i) and np.array_equal(p.j, j)
        np.testing.assert_array_equal(p.d, a.d[i, j])
        np.testing.assert_array_equal(p.dhat, a.dhat[i, j])
        np.testing.assert_array_equal(p.dist, a.dist[i, j])
        assert np.array_equal(p.edge, (a.s & a.s.T)[i, j])
        np.testing.assert_array_equal(a.metrics, b.metrics)  # NaN where NaN


def test_recording_is_bounded_and_has_the_blueprints_entities(big: tuple) -> None:
    from rerun.chunk import RrdReader

    cfg, _, path = big
    reader = RrdReader(path)
    assert len(reader.blueprints()) == 1
    entities = {ch.entity_path for ch in reader.stream()}
    for e in ("/state", "/world/agents", "/world/edges", "/world/pins", "/separation/error"):
        assert e in entities, e
    assert {f"/metrics/{m}" for m in METRIC_NAMES} <= entities
    assert "/agents/d" not in entities  # n (n - 1) series: left out of a large flock
    # bounded: per recorded step well under the (n, n) float64 d and dhat (1.4 MB at n = 300)
    per_step = path.stat().st_size / (STEPS // EVERY + 2)
    assert per_step < 2 * N * N * 8 / 10, per_step


def test_review_table_figures_and_export(big: tuple, tmp_path: Path, capsys) -> None:
    cfg, res, path = big
    out = tmp_path / "npz"
    args = [str(path), "--export", str(out), "--no-figures"]
    if review.write_figures is not None and _have_mpl():
        args = [str(path), "--export", str(out), "--out", str(tmp_path / "fig")]
    assert review.main(args) == 0
    text = capsys.readouterr().out
    assert f"{res.metric('edges')[-1]:.0f}" in text.split("final edges")[1].splitlines()[0]
    z = np.load(out)
    assert "d" not in z and z["pair_offsets"].size == len(res.extra["k"]) + 1
    assert np.array_equal(z["k"], res.extra["k"])
    if _have_mpl():
        assert (tmp_path / "fig" / "sep_error_heatmap.png").stat().st_size > 0


def test_spawn_records_and_exports_a_large_flock(tmp_path: Path, capsys) -> None:
    rc = spawn.main(
        [
            "--in-process", "--engine", "batch", "--scenario", "large", "--n", str(N),
            "--steps", "20", "--record-every", "5", "--record-dir", str(tmp_path),
            "--run-id", "sp", "--export", str(tmp_path / "e.npz"), "--quiet",
        ]
    )  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "recording:" in text and "export:" in text
    z = np.load(tmp_path / "e.npz")
    assert z["k"].tolist() == [0, 5, 10, 15, 20]
    assert z["x"].shape == (5, N, 2) and z["t"].tolist() == [k * 0.02 for k in (0, 5, 10, 15, 20)]
    assert json.loads(str(z["config"]))["steps"] == 20
    assert load(tmp_path / "sp.rrd").k.tolist() == [0, 5, 10, 15, 20]


def test_dense_record_every_matches_the_reference(tmp_path: Path) -> None:
    """A small flock recorded every 3rd step: exactly those rows of the full run."""
    sc = scenario.override(scenario.load("heterogeneous"), {"steps": 20, "seed": 3})
    cfg = scenario.resolve(sc)
    full = batch.run(cfg)
    _, path = record_run(cfg, tmp_path / "r.rrd", "r", record_every=3)
    rec = load(path)
    ks = [0, 3, 6, 9, 12, 15, 18, 20]
    assert rec.k.tolist() == ks
    np.testing.assert_allclose(rec.x, full.x[ks], atol=1e-9)
    np.testing.assert_allclose(rec.d, full.d[ks], atol=1e-9)
    # review counts steps as spawn does (20), not the states recorded (it said 7)
    (line,) = [ln for ln in review.summary_table(rec).splitlines() if ln.startswith("steps ")]
    assert line.split(None, 1)[1] == "20 (8 states, k = 0..20)"


def test_default_record_every() -> None:
    assert default_record_every(30) == 1 and default_record_every(1000) == 1
    assert default_record_every(10_000) == 10 and default_record_every(10_001) == 11


def _have_mpl() -> bool:
    import importlib.util

    return importlib.util.find_spec("matplotlib") is not None


def test_a_large_batch_holds_no_n_squared_array() -> None:
    """Nothing a Batch of a large flock keeps grows as n^2 (the triu indices of pair_mean once
    did: 37 GiB at n = 100,000)."""
    n = 3000
    b = batch.Batch([large(n=n, steps=2)])
    pr = b.sense()
    b.advance(pr)
    sizes = {k: v.size for k, v in vars(b).items() if isinstance(v, np.ndarray)}
    sizes.update({f"_iu{a}": v.size for a, v in enumerate(b._iu)})
    assert max(sizes.values()) < 100 * n, sizes


def test_a_large_flock_given_dense_is_recorded_sparse(tmp_path: Path) -> None:
    """The recorder process logs dense (n, n) arrays; above the threshold they are recorded
    as the sensed pairs, by agent id (here ids 0..n-1 without agent 5)."""
    from engine import runner
    from recorder.rrd import RunRecorder

    cfg = large(n=N, steps=3)
    states: list = []
    runner.run(cfg, record=False, on_step=states.append)
    ids = np.array([i for i in range(N) if i != 5])
    with RunRecorder(cfg, tmp_path / "d.rrd", run_id="d") as rec:
        for st in states:
            g = np.ix_(ids, ids)
            rec.log_step(st.k, st.t, ids, st.x[ids], st.v[ids], st.pins[ids], st.d[g], st.dhat[g])
    back = load(tmp_path / "d.rrd")
    assert back.d is None and len(back.pairs) == 4
    p, st = back.pairs[-1], states[-1]
    assert 5 not in p.i and 5 not in p.j and p.i.size > 0
    np.testing.assert_array_equal(p.d, st.d[p.i, p.j])
    assert np.array_equal(back.x[-1, ids], st.x[ids]) and np.isnan(back.x[-1, 5]).all()


def test_a_large_flock_with_trust_records_and_exports_w_per_pair(tmp_path: Path) -> None:
    """Above the threshold the trust extension's w_ij goes with the sensed pairs: in the
    export (``pair_w``), in the recording's ``/state`` (read back as ``pairs[a].w``), and from
    dense (n, n) arrays (the recorder process's way) as well."""
    from engine import runner
    from recorder.rrd import RunRecorder

    adv = {"count": 3, "kind": "close"}
    over = {"n": N, "steps": 12, "seed": 2, "trust": True, "adversaries": adv}
    cfg = scenario.resolve(scenario.override(scenario.load("large"), over))
    path = tmp_path / "t.rrd"
    res, _ = record_run(cfg, path, "t", engine="batch", record_every=1)
    rec = load(path)
    off, pw = res.extra["pair_offsets"], res.extra["pair_w"]
    seen = 0
    for a, p in enumerate(rec.pairs):
        want = pw[off[a] : off[a + 1]]
        assert p.w is not None and np.array_equal(p.w, want, equal_nan=True)
        seen += int(np.isfinite(want).sum())
    assert seen > 0 and (pw[np.isfinite(pw)] < 1.0).any()  # trust moved somewhere
    # the same run through the reference, logged dense as the recorder process does
    states: list = []
    runner.run(cfg, record=False, on_step=states.append)
    ids = np.arange(N)
    with RunRecorder(cfg, tmp_path / "d.rrd", run_id="d") as dense:
        for st in states:
            dense.log_step(st.k, st.t, ids, st.x, st.v, st.pins, st.d, st.dhat, w=st.w)
    back = load(tmp_path / "d.rrd")
    for p, st in zip(back.pairs, states, strict=True):
        np.testing.assert_array_equal(p.w, st.w[p.i, p.j])
