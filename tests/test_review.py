"""tools/review.py: the table, the figures and the export, from a recording alone."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("CI", "1")  # Rerun sends no analytics on CI

from engine.runner import RunResult  # noqa: E402
from recorder.inprocess import record_run  # noqa: E402
from runconfig import scenario  # noqa: E402
from runconfig.run import RunConfig  # noqa: E402
from world.export import export_arrays  # noqa: E402
from world.metrics import settled_time  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import review  # noqa: E402

HAVE_MPL = importlib.util.find_spec("matplotlib") is not None


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunConfig, RunResult, Path]:
    sc = scenario.override(scenario.load("heterogeneous"), {"steps": 250, "seed": 2})
    cfg = scenario.resolve(sc)
    cfg = dataclasses.replace(cfg, roles=("honest",) * (cfg.n - 1) + ("close",))
    path = tmp_path_factory.mktemp("review") / "run.rrd"
    res, _ = record_run(cfg, path, "review-run")
    return cfg, res, path


def test_table_and_figures(recorded: tuple, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cfg, res, path = recorded
    out = tmp_path / "fig"
    assert review.main([str(path), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for label in (
        "agents (n)",
        "duration",
        "settled time",
        "final edges",
        "components",
        "violations",
        "mean edge length",
        "separation error",
    ):
        assert label in text, label
    assert "review-run" in text and "1 close" in text
    assert f"{res.metric('edges')[-1]:.0f}" in text.split("final edges")[1].splitlines()[0]
    settled = settled_time(res.t, res.metric("max_speed"), res.metric("components"))
    line = text.split("settled time")[1].splitlines()[0]
    assert ("never" in line) if settled is None else (f"{settled:.2f}" in line)
    if HAVE_MPL:
        for name in review.FIGURES:
            png = out / f"{name}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    else:
        assert "matplotlib is not installed" in text


@pytest.mark.skipif(not HAVE_MPL, reason="needs matplotlib")
def test_a_figure_cut_by_a_full_disk_leaves_the_one_of_before(
    recorded: tuple, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """A figure was written in place: a full disk (or a kill) mid-write left half a PNG, and
    the OSError was a traceback."""
    import errno

    from matplotlib.figure import Figure

    _, _, path = recorded
    out = tmp_path / "fig"
    out.mkdir()
    (out / "flock.png").write_bytes(b"the figure of an earlier review")

    def full(self: Figure, fname: object, **kw: object) -> None:
        Path(str(fname)).write_bytes(b"\x89PNG half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", full)
    assert review.main([str(path), "--out", str(out)]) == 1
    assert "No space left on device" in capsys.readouterr().err
    assert (out / "flock.png").read_bytes() == b"the figure of an earlier review"
    assert not list(out.glob("*.part"))


def test_export_round_trips(recorded: tuple, tmp_path: Path) -> None:
    cfg, res, path = recorded
    npz = tmp_path / "run.npz"
    assert review.main([str(path), "--no-figures", "--export", str(npz)]) == 0
    got = np.load(npz)
    want = export_arrays(cfg, res.t, res.x, res.v, res.pins, res.d, res.dhat)
    for key in ("t", "x", "v", "pins", "d", "dhat", "r", "d0", "d_min", "d_max", "k_d"):
        assert np.array_equal(got[key], want[key], equal_nan=True), key
    assert got["t"][205] == 205 * cfg.world.ts  # k ts exactly, not the timeline's nanoseconds
    assert got["k"].tolist() == list(range(251))
    assert json.loads(str(got["config"])) == cfg.to_dict()
    assert got["role"].tolist() == ["honest"] * (cfg.n - 1) + ["close"]
    assert got["x"].shape == (251, cfg.n, 2)


def test_the_export_of_a_run_among_obstacles_is_the_in_process_export(tmp_path: Path) -> None:
    """review's export lacked the environment's metrics a step (obstacle_dist, collisions,
    track_error) that ``spawn --in-process --export`` has: now they are there, the same."""
    from procs import tool

    flags = ["--in-process", "--scenario", "obstacles", "--steps", "80", "--run-id", "ob"]
    ip = tmp_path / "ip.npz"
    assert tool("spawn").main([*flags, "--record-dir", str(tmp_path), "--export", str(ip)]) == 0
    rv = tmp_path / "rv.npz"
    assert review.main([str(tmp_path / "ob.rrd"), "--no-figures", "--export", str(rv)]) == 0
    a, b = np.load(ip), np.load(rv)
    assert set(b.files) - set(a.files) == {"k"} and set(a.files) <= set(b.files)
    for key in ("obstacle_dist", "collisions", "track_error", "x"):
        assert np.array_equal(a[key], b[key], equal_nan=True), key
    assert a["role"].tolist() == b["role"].tolist()


def test_separation_error_matches_definition(recorded: tuple) -> None:
    _, res, path = recorded
    from recorder.readback import load

    err, pairs = review.separation_error(load(path))
    assert err.shape == (len(pairs), 251)
    k = 200
    for row, (i, j) in enumerate(pairs):
        val = err[row, k]
        if not np.isnan(val):
            assert val == res.dhat[k, i, j] - res.d[k, i, j]
    assert len(pairs) > 0


def test_viewer_heatmap_has_the_same_pairs(tmp_path: Path) -> None:
    from engine.runner import run
    from recorder.readback import load
    from recorder.rrd import RunRecorder

    sc = scenario.override(scenario.load("heterogeneous"), {"steps": 120, "seed": 4})
    cfg = scenario.resolve(sc)
    rec = RunRecorder(cfg, tmp_path / "h.rrd", run_id="h")
    run(cfg, on_step=rec.on_step)
    img, pairs = rec.heatmap()
    rec.close()
    err, want = review.separation_error(load(tmp_path / "h.rrd"))
    assert sorted(pairs) == sorted(want)
    assert img.shape == (len(pairs), 121)  # one bin per step for a short run
    row = {p: r for r, p in enumerate(want)}
    for r, p in enumerate(pairs):
        np.testing.assert_allclose(img[r], np.abs(err[row[p]]), rtol=1e-12, equal_nan=True)


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "no such file"),
        (b"not a recording at all", "not a Rerun recording"),
        (b"", "empty file"),
        ("head", "truncated"),
    ],
)
def test_bad_files_get_one_line(
    recorded: tuple,
    tmp_path: Path,
    capsys: pytest.CaptureFixture,
    content: bytes | str | None,
    message: str,
) -> None:
    _, _, path = recorded
    bad = tmp_path / "bad.rrd"
    if content == "head":
        bad.write_bytes(path.read_bytes()[:40])
    elif content is not None:
        bad.write_bytes(content)
    assert review.main([str(bad)]) == 2
    err = capsys.readouterr().err
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_cli_help_and_exit_code(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as ex:
        review.main(["--help"])
    assert ex.value.code == 0 and "--export" in capsys.readouterr().out
    tool = str(ROOT / "tools" / "review.py")
    env = {**os.environ, "CI": "1"}
    bad = tmp_path / "x.rrd"
    bad.write_bytes(b"RRF2 but nothing else")
    res = subprocess.run([sys.executable, tool, str(bad)], capture_output=True, text=True, env=env)
    assert res.returncode == 2
    assert res.stderr.startswith("review: ") and "Traceback" not in res.stderr
    for bounds in (["-1", "5"], ["5", "inf"]):  # the bump figure of bounds no agent can have
        with pytest.raises(SystemExit) as ex:
            review.main([str(bad), "--bounds", *bounds])
        assert ex.value.code == 2
    assert "0 < D_MIN < D_MAX" in capsys.readouterr().err


def test_a_reader_that_goes_away_is_no_traceback(recorded: tuple, tmp_path: Path) -> None:
    """``review.py R | head -3``: the table's later lines met a closed pipe, and Python said
    so with a BrokenPipeError traceback; now the tool ends quietly, as SIGPIPE would (141)."""
    _, _, path = recorded
    cmd = [sys.executable, str(ROOT / "tools" / "review.py"), str(path), "--no-figures"]
    read, write = os.pipe()
    os.close(read)  # the reader has gone before the first line
    with os.fdopen(write, "wb") as out:
        res = subprocess.run(cmd, stdout=out, stderr=subprocess.PIPE, text=True, timeout=120)
    assert res.returncode == 141, res.stderr
    assert "Traceback" not in res.stderr and "BrokenPipe" not in res.stderr, res.stderr
    # the same for a socket whose other end has gone (poll says POLLHUP there, not POLLERR)
    import socket

    ours, theirs = socket.socketpair()
    theirs.close()
    with ours:
        res = subprocess.run(cmd, stdout=ours, stderr=subprocess.PIPE, text=True, timeout=120)
    assert res.returncode == 141, res.stderr
