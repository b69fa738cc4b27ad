"""What a run needs is checked before it starts, and refused with the flag and the reason
(exit code 2, one line, no traceback).  Outputs (``runconfig.outputs``): a folder that cannot
be made or a file that cannot be written, instead of a traceback, or a trace lost with exit
code 0, at the run's end.  Zenoh's side (``protocol.transport.make_config``): a config file
it cannot read, an endpoint it cannot parse, a router that is not there."""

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
        ([*rec, "--in-process", "--realtime", "--tls"], "--realtime, --tls: for a run of process"),
        ([*rec, "--in-process", "--deadline", "2"], "--deadline: for a run of processes"),
        # silently ignored before
        ([*rec, "--in-process", "--no-record", "--record-every", "3"], "nothing is kept"),
        ([*rec, "--run-id", ""], "invalid run id ''"),
        # the reference engine's arrays: a MemoryError traceback after the start before
        ([*rec, "--in-process", "--no-record", "--steps", str(10**12)], "GiB available"),
        ([*rec, "--config", "c.json", "--adversaries", "0"], "drop --steps, --adversaries"),
        ([*rec, "--config", "c.json", "--adversary-kind", "far"], "drop --steps, --adversary-kind"),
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
    # Zenoh takes an address with no port, and each process waited 15 s for nothing
    refused([*spawn, "--connect", "tcp/127.0.0.1"], tmp_path, "--connect tcp/127.0.0.1: no port")
    refused([sys.executable, "-m", "world", "--run-id", "p", "--connect", "tcp/127.0.0.1"],
            tmp_path, "world: --connect tcp/127.0.0.1: no port")  # fmt: skip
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
    refused([*trials, "--processes", "--engine", "batch"], tmp_path, "not with --processes")
    review = [py, str(ROOT / "tools" / "review.py"), str(tmp_path / "none.rrd")]
    refused([*review, "--export", str(blocker / "e.npz")], tmp_path, "review: --export")
    refused([*review, "--no-figures", "--bounds", "5", "15"], tmp_path,
            "--bounds: for the figures, not with --no-figures")  # fmt: skip
    bench = [py, str(ROOT / "tools" / "bench.py")]
    refused([*bench, "--repeats", "0"], tmp_path, "--repeats")
    refused([*bench, "--minutes", "60"], tmp_path, "--minutes", "with --only soak")
    refused([*bench, "--only", "soak", "--minutes", "0.1"], tmp_path, "between 1 and 1440")


def test_a_zenoh_config_or_endpoint_zenoh_refuses_is_one_line(tmp_path: Path) -> None:
    py, missing = sys.executable, str(tmp_path / "missing.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ not json5")
    spawn = [py, str(ROOT / "tools" / "spawn.py"), "--steps", "5"]
    refused([*spawn, "--zenoh-config", missing], tmp_path, f"spawn: --zenoh-config {missing}")
    refused([py, "-m", "world", "--run-id", "z", "--zenoh-config", str(bad)], tmp_path,
            f"world: --zenoh-config {bad}")  # fmt: skip
    refused([py, "-m", "agent", "--run-id", "z", "--id", "0", "--connect", "nowhere"], tmp_path,
            "agent: --connect nowhere: not a Zenoh endpoint")  # fmt: skip
    refused([py, "-m", "protocol.router", "--listen", "nowhere"], tmp_path,
            "--listen nowhere: not a Zenoh endpoint")  # fmt: skip
    refused([py, "-m", "protocol.router", "--users", missing], tmp_path,
            f"--users {missing}: no such file")  # fmt: skip
    assert not (tmp_path / "runs").exists()


def test_spawn_refuses_the_worlds_limits_itself(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The world refused them at its start, after spawn had started every process."""
    spawn = tool("spawn")
    for flags, message in (
        (["--deadline", "0"], "--deadline must be > 0 and at most 86400 s, got 0.0"),
        (["--deadline", "nan"], "--deadline must be > 0 and at most 86400 s, got nan"),
        # inf was an OverflowError in the world's wait, after every process had started
        (["--deadline", "inf"], "--deadline must be > 0 and at most 86400 s, got inf"),
        (["--seed", str(2**64)], "scenario: seed must be >= 0 and < 2^63"),  # the world hung
        (["--max-misses", "0"], "--max-misses must be >= 1, got 0"),
        # lockstep's limits were silently ignored by a realtime world
        (["--realtime", "--deadline", "2"], "--deadline is lockstep's: a --realtime world"),
        (["--realtime", "--max-misses", "3"], "--max-misses is lockstep's"),
    ):
        assert spawn.main([*flags, "--record-dir", str(tmp_path / "runs")]) == 2
        assert f"spawn: {message}" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()
    refused([sys.executable, "-m", "world", "--run-id", "w", "--realtime", "--deadline", "2"],
            tmp_path, "--deadline is lockstep's")  # fmt: skip
    # NaN or inf waited forever for a lost router, a negative value gave up at once
    refused([sys.executable, "-m", "world", "--run-id", "w", "--router-timeout", "nan"],
            tmp_path, "must be a number of seconds > 0")  # fmt: skip


def test_security_init_refuses_what_no_run_could_use(tmp_path: Path, blocker: Path) -> None:
    sec = [sys.executable, "-m", "protocol.security"]
    refused([*sec, "init", str(tmp_path / "s"), "--run-id", "r", "--n", "0"], tmp_path,
            "--n must be >= 1, got 0")  # fmt: skip
    refused([*sec, "init", str(tmp_path / "s"), "--run-id", "a/b", "--n", "3"], tmp_path,
            "invalid run id 'a/b'")  # fmt: skip
    refused([*sec, "init", str(blocker / "s"), "--run-id", "r", "--n", "3"], tmp_path,
            f"security: {blocker / 's'}: cannot write there (Not a directory)")  # fmt: skip
    assert not (tmp_path / "s").exists()


def test_the_processes_refuse_timeouts_and_limits_that_cannot_work(tmp_path: Path) -> None:
    """A timeout of 0 or less ended a wait before it began; the recorder's --inbox 0 was
    taken for 1 and --nice 50 for 19, without a word."""
    py = sys.executable
    cases = [
        (["-m", "world", "--run-id", "o", "--start-timeout", "0"], "--start-timeout: must be"),
        (["-m", "agent", "--run-id", "o", "--join-timeout", "nan"], "--join-timeout: must be"),
        (["-m", "agent", "--run-id", "o", "--world-timeout", "x"], "not a number of seconds"),
        (["-m", "recorder", "--run-id", "o", "--world-timeout", "-1"], "--world-timeout: must"),
        (["-m", "recorder", "--run-id", "o", "--inbox", "0"], "--inbox must be >= 1, got 0"),
        (["-m", "recorder", "--run-id", "o", "--nice", "50"], "--nice must be in 0..19"),
        # credentials half given or unreadable: exit 1 and no process name, before
        (["-m", "agent", "--run-id", "o", "--user", "agent-1"],
         "agent: --user and --password-file go together"),
        (["-m", "world", "--run-id", "o", "--user", "world", "--password-file", "no-such-file"],
         "world: --password-file no-such-file: cannot read it (No such file or directory)"),
    ]  # fmt: skip
    for flags, message in cases:
        refused([py, *flags], tmp_path, message)


def test_flags_that_would_change_nothing_are_refused(tmp_path: Path) -> None:
    """The trust extension's parameters without the extension ran as if they were not given
    (and trials re-ran finished runs for them); a binary ``--config`` said only "'utf-8'
    codec can't decode byte ..."."""
    py = sys.executable
    spawn = [py, str(ROOT / "tools" / "spawn.py"), "--steps", "5", "--in-process", "--no-record"]
    refused([*spawn, "--trust-tol", "3"], tmp_path,
            "spawn: --trust-tol: the trust extension's, and it is off in this run")  # fmt: skip
    # 0 == False: a process flag of 0 passed the check of flags --in-process would ignore
    refused([*spawn, "--max-misses", "0"], tmp_path,
            "spawn: --max-misses: for a run of processes, not --in-process")  # fmt: skip
    trials = [py, str(ROOT / "tools" / "trials.py"), "--seeds", "0", "--steps", "5"]
    refused([*trials, "--trust-decay", "3", "--out", str(tmp_path / "t")], tmp_path,
            "--trust is off in every cell")  # fmt: skip
    binary = tmp_path / "run.npz"
    binary.write_bytes(b"PK\x03\x04\xff\xfe\x00")
    refused([py, str(ROOT / "tools" / "spawn.py"), "--config", str(binary)], tmp_path,
            "not JSON (not even text)")  # fmt: skip
    # an empty --config or --scenario ran the default scenario, as if it were not given
    refused([py, str(ROOT / "tools" / "spawn.py"), "--config", ""], tmp_path,
            "spawn: --config is empty: give a JSON file")  # fmt: skip
    refused([py, "-m", "world", "--run-id", "w", "--scenario", " "], tmp_path,
            "world: --scenario is empty: give a name or a .toml file")  # fmt: skip
    assert not (tmp_path / "t").exists()


def test_a_flock_the_wire_cannot_carry_is_refused_before_it_is_placed(tmp_path: Path) -> None:
    """``spawn --scenario large --n 100000000`` placed its agents for many minutes (9 min
    here, unfinished) before anything could say that ids stop at 9,999 on the wire."""
    py = sys.executable
    spawn = [py, str(ROOT / "tools" / "spawn.py"), "--scenario", "large", "--steps", "1"]
    t0 = time.monotonic()
    refused([*spawn, "--n", "100000000"], tmp_path,
            "--n 100000000: a run of processes has at most 10,000 agents")  # fmt: skip
    refused([py, "-m", "world", "--run-id", "w", "--n", "20000"], tmp_path,
            "world: --n 20000: a run of processes has at most 10,000 agents")  # fmt: skip
    assert time.monotonic() - t0 < 30


def test_spawn_counts_the_trust_heatmap_in_a_recordings_memory(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With trust on the recorder keeps a second (bins, n, n) heatmap, of w_ij: the check
    before an in-process recording counted only the separation's."""
    import argparse

    from protocol.config import ConfigError
    from recorder.rrd import HEATMAP_COLUMNS
    from runconfig import scenario

    spawn = tool("spawn")
    args = argparse.Namespace(no_record=False, quiet=True, kernel=None)
    over = {"n": 200, "spread": 60.0, "steps": 2000}
    plain = scenario.resolve(scenario.override(scenario.load("heterogeneous"), over))
    trusting = scenario.resolve(
        scenario.override(scenario.load("heterogeneous"), {**over, "trust": True})
    )
    one = (HEATMAP_COLUMNS * 12 + 64) * 200 * 200  # bytes of the separation heatmap, d, dhat
    monkeypatch.setattr(
        spawn, "available_bytes", lambda: int(1.5 * one / spawn.RECORD_MAX_BYTES_SHARE)
    )
    assert spawn.batch_options(args, plain)["memory_limit"] is not None
    with pytest.raises(ConfigError, match="the trust heatmap"):
        spawn.batch_options(args, trusting)


def test_a_bad_flag_is_one_line_in_every_process_and_tool(tmp_path: Path) -> None:
    """argparse printed the whole usage first (about 30 lines for spawn, the world and the
    agent) and what was wrong last; now that line alone, with the program's name."""
    py = sys.executable
    tools = ROOT / "tools"
    cases = [
        ([str(tools / "spawn.py"), "--seed", "abc"], "spawn.py: argument --seed: invalid int"),
        ([str(tools / "trials.py"), "--jobs", "x"], "trials.py: argument --jobs"),
        ([str(tools / "review.py")], "review.py: the following arguments are required"),
        ([str(tools / "bench.py"), "--repeats", "x"], "argument --repeats"),
        ([str(tools / "floor.py"), "--n", "x"], "tools/floor.py: argument --n"),
        (["-m", "world", "--run-id", "w", "--dim", "x"], "python -m world: argument --dim"),
        (["-m", "agent", "--id", "1"], "python -m agent: the following arguments are required"),
        (["-m", "recorder", "--run-id", "r", "--inbox", "x"], "python -m recorder: argument"),
        (["-m", "protocol.router", "--nope"], "python -m protocol.router: unrecognized"),
        (["-m", "protocol.security", "init", "--n", "0"], "python -m protocol.security init:"),
        (["-m", "world.trace"], "python -m world.trace: the following arguments are required"),
    ]
    for args, said in cases:
        res = subprocess.run(
            [py, *args], cwd=tmp_path, env=env(), capture_output=True, text=True, timeout=120
        )
        assert res.returncode == 2, (args, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and said in lines[0] and "--help" in lines[0], (args, res.stderr)


def test_zenoh_errors_are_said_without_rust_source_paths() -> None:
    """A router whose port was taken said "... (os error 98) at /root/.cargo/git/.../tcp.rs:61.]":
    the location sat inside a nested error's brackets, where only one at the end was cut."""
    from protocol.transport import zenoh_reason

    nested = RuntimeError(
        "Can not create a new TCP listener bound to tcp/127.0.0.1:7999: [127.0.0.1:7999: Address "
        "already in use (os error 98) at /root/.cargo/git/checkouts/zenoh-9c5/cc8/io/"
        "zenoh-link-commons/src/tcp.rs:61.]"
    )
    assert zenoh_reason(nested).endswith("Address already in use (os error 98)]")
    assert zenoh_reason(RuntimeError("Timeout! at /src/zenoh/net/a.rs:12.")) == "Timeout!"


def test_a_folder_that_takes_no_file_is_not_called_missing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """/proc is there, but making a file in it fails with ENOENT: the refusal said "No such
    file or directory" of a folder that exists."""
    import errno
    import tempfile

    from runconfig import outputs

    def enoent(*args: object, **kw: object) -> None:
        raise FileNotFoundError(errno.ENOENT, "No such file or directory")

    monkeypatch.setattr(tempfile, "TemporaryFile", enoent)
    with pytest.raises(outputs.OutputError, match=r"cannot be written in \(no file can be made"):
        outputs.output_dir(tmp_path, "--out")


def test_trials_hides_seed_and_refuses_it(capsys: pytest.CaptureFixture) -> None:
    """--seed is a scenario flag trials refuses (the grid's seeds are --seeds): out of --help."""
    trials = tool("trials")
    with pytest.raises(SystemExit):
        trials.main(["--help"])
    assert "--seeds" in (text := capsys.readouterr().out) and "--seed " not in text
    assert trials.main(["--seed", "3"]) == 2
    assert "use --seeds" in capsys.readouterr().err
