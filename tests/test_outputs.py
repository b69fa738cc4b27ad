"""Output paths are checked before a run starts (``runconfig.outputs``): a folder that
cannot be made or a file that cannot be written is refused with its flag and the reason
(exit 2, no traceback), instead of a traceback, or a trace lost with exit code 0, at the
run's end."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from procs import ROOT, env, free_port, tool

from runconfig.outputs import OutputError, output_dir, output_file


@pytest.fixture
def blocker(tmp_path: Path) -> Path:
    """A plain file: nothing can be made below it (ENOTDIR), whoever the user is."""
    path = tmp_path / "blocker"
    path.write_text("not a folder")
    return path


def test_a_folder_is_made_and_a_file_left_as_it_was(tmp_path: Path) -> None:
    assert output_dir(tmp_path / "a" / "b", "--out") == tmp_path / "a" / "b"
    assert (tmp_path / "a" / "b").is_dir() and not list((tmp_path / "a" / "b").iterdir())
    old = tmp_path / "old.npz"
    old.write_bytes(b"keep me")
    assert output_file(old, "--export") == old and old.read_bytes() == b"keep me"
    assert output_file(tmp_path / "c" / "new.npz", "--export") == tmp_path / "c" / "new.npz"
    assert (tmp_path / "c").is_dir() and not (tmp_path / "c" / "new.npz").exists()


def test_what_cannot_be_written_is_refused_with_the_flag(tmp_path: Path, blocker: Path) -> None:
    cases = [
        (output_dir, blocker, f"--out {blocker}: not a folder"),
        (output_dir, blocker / "sub", f"--out {blocker / 'sub'}: cannot be made (Not a directory)"),
        (output_file, tmp_path, f"--out {tmp_path}: a folder, not a file"),
        (
            output_file,
            blocker / "a.npz",
            f"--out {blocker / 'a.npz'}: its folder {blocker}: not a folder",
        ),
    ]
    for check, path, message in cases:
        with pytest.raises(OutputError) as e:
            check(path, "--out")
        assert str(e.value) == message


def refused(cmd: list[str], tmp_path: Path, *words: str) -> None:
    res = subprocess.run(
        cmd, cwd=tmp_path, env=env(), capture_output=True, text=True, timeout=120
    )  # fmt: skip
    assert res.returncode == 2, res.stdout + res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    for w in words:
        assert w in res.stderr, res.stderr


def test_spawn_refuses_outputs_before_starting_anything(
    tmp_path: Path, blocker: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spawn = tool("spawn")
    rec = ["--record-dir", str(tmp_path / "runs"), "--steps", "5", "--quiet"]
    cases = [
        ([*rec, "--trace", str(blocker / "t.npz")], f"--trace {blocker / 't.npz'}: its folder"),
        (["--steps", "5", "--record-dir", str(blocker / "r")], "--record-dir"),
        ([*rec, "--in-process", "--export", str(blocker / "e.npz")], "--export"),
        ([*rec, "--in-process", "--record-dir", str(blocker)], "not a folder"),
        # an output flag of the other runtime would be ignored: refused
        ([*rec, "--export", str(tmp_path / "e.npz")], "--export goes with --in-process"),
        ([*rec, "--record-every", "2"], "--record-every goes with --in-process"),
        ([*rec, "--in-process", "--trace", "t.npz"], "--trace is the world process's"),
        ([*rec, "--in-process", "--record-every", "0"], "--record-every must be >= 1, got 0"),
    ]
    for flags, message in cases:
        assert spawn.main(flags) == 2, flags
        err = capsys.readouterr().err
        assert message in err, (flags, err)
    # nothing started, nothing written
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").iterdir())
    assert not list(tmp_path.glob("*.npz"))


def test_spawn_refuses_a_router_that_is_not_there(tmp_path: Path) -> None:
    """``--connect`` to nothing: every process would wait 15 s for it and fail; spawn said
    it with a Zenoh traceback.  A malformed endpoint too."""
    spawn = [sys.executable, str(ROOT / "tools" / "spawn.py"), "--steps", "5"]
    t0 = time.monotonic()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    refused([*spawn, "--connect", endpoint], tmp_path, f"--connect {endpoint}: no router there")
    refused([*spawn, "--connect", "localhost:7447"], tmp_path, "not a Zenoh endpoint")
    assert time.monotonic() - t0 < 60
    assert not (tmp_path / "runs").exists()


def test_the_processes_and_tools_refuse_their_outputs(tmp_path: Path, blocker: Path) -> None:
    py = sys.executable
    refused([py, "-m", "world", "--run-id", "o", "--trace", str(blocker / "t.npz")], tmp_path,
            "--trace", "not a folder")  # fmt: skip
    refused([py, "-m", "recorder", "--run-id", "o", "--out", str(blocker / "a.rrd")], tmp_path,
            "recorder: --out", "not a folder")  # fmt: skip
    refused([py, "-m", "recorder", "--run-id", "o", "--out", str(tmp_path)], tmp_path,
            "a folder, not a file")  # fmt: skip
    trials = [py, str(ROOT / "tools" / "trials.py"), "--seeds", "0", "--steps", "5"]
    refused([*trials, "--out", str(blocker / "t")], tmp_path, "trials: --out")
    review = [py, str(ROOT / "tools" / "review.py"), str(tmp_path / "none.rrd")]
    refused([*review, "--export", str(blocker / "e.npz")], tmp_path, "review: --export")
    refused([py, str(ROOT / "tools" / "bench.py"), "--repeats", "0"], tmp_path, "--repeats")
