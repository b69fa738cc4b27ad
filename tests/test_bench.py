"""tools/bench.py's account of the machine beside its table: how busy the CPUs were during
each benchmark, and how much of their time the host's hypervisor gave other guests."""

from __future__ import annotations

from pathlib import Path

import pytest
from procs import tool

bench = tool("bench")


def stat(tmp: Path, name: str, cpu: list[int]) -> str:
    p = tmp / name
    p.write_text("cpu  " + " ".join(map(str, cpu)) + " 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")
    return str(p)


def test_the_machine_line_splits_the_cpu_time_into_busy_idle_and_stolen(tmp_path: Path) -> None:
    # user nice system idle iowait irq softirq steal
    before = bench.cpu_times(stat(tmp_path, "a", [100, 0, 50, 1000, 10, 0, 5, 20]))
    after = bench.cpu_times(stat(tmp_path, "b", [400, 0, 150, 1300, 110, 0, 5, 220]))
    assert before == [100, 0, 50, 1000, 10, 0, 5, 20]
    # 1,000 ticks: 400 busy (user 300, system 100), 400 idle (300 + 100 iowait), 200 stolen
    line = bench.machine_line("lockstep", before, after)
    assert line == "lockstep: CPU 40 % busy, 20 % stolen by the host"


def test_no_machine_line_where_there_is_no_proc_stat(tmp_path: Path) -> None:
    assert bench.cpu_times(str(tmp_path / "none")) is None
    (tmp_path / "bad").write_text("intr 1 2 3\n")
    assert bench.cpu_times(str(tmp_path / "bad")) is None
    assert bench.machine_line("x", None, [1] * 8) is None
    assert bench.machine_line("x", [1] * 8, [1] * 8) is None  # no time passed


def test_the_profile_finds_the_router_in_spawns_no_agents_line() -> None:
    """spawn's line became '... at router tcp/H:P; log ...' and the profile's pattern wanted
    a comma: every --only profile run failed with 'spawn did not name its router'."""
    cpu_share = tool("cpu_share")
    line = "run r: waiting for 7 agents (ids 0-6) at router tcp/127.0.0.1:40123; log runs/r.log\n"
    found = cpu_share.router_of(line)
    assert found is not None and found.group(1) == "tcp/127.0.0.1:40123"


def test_the_lockstep_share_is_each_run_over_the_floors_around_it(monkeypatch) -> None:  # noqa: ANN001
    """The share was the best run over the best floor, however far apart in time; a run that
    lost agents counted as a run of n."""
    import itertools

    floors = itertools.cycle([100.0, 300.0, 100.0])  # fast once, between the two runs
    runs = itertools.cycle([(60.0, 0.0, 0, 0), (60.0, 1.0, 1, 0)])
    monkeypatch.setattr(bench, "floor_rate", lambda n, steps: next(floors))
    monkeypatch.setattr(bench, "spawn_run", lambda cfg, record: next(runs))
    monkeypatch.setattr(bench, "config_for", lambda *a: None)
    opts = bench.Options(quick=False, large=False, repeats=2)
    rows = {r.case: r for r in bench.bench_lockstep(opts) if r.case.startswith("n=7 ")}
    share = rows["n=7 lockstep / floor, median of 2 sandwiched"]
    assert share.value == 100 * (60 / 200 + 60 / 200) / 2 and share.mark == "FAIL"  # 30 %
    assert rows["n=7 missed agent-steps (2 runs)"].value == 1.0
    assert rows["n=7 agents dropped or lost (2 runs)"].value == 1


def test_a_recorder_that_dropped_messages_is_reported(monkeypatch) -> None:  # noqa: ANN001
    """A recorder that dropped messages did less work, and its run counted as a plain one."""
    monkeypatch.setattr(bench, "spawn_run", lambda cfg, record, extra=None: (
        (90.0, 0.0, 0, 3) if record else (100.0, 0.0, 0, 0)))  # fmt: skip
    monkeypatch.setattr(bench, "config_for", lambda *a: None)
    rows = bench.bench_recording(bench.Options(quick=False, large=False, repeats=2))
    lost = [r for r in rows if "dropped or states missing" in r.case]
    assert [r.value for r in lost] == [6, 6] and all(r.mark == "FAIL" for r in lost)
    shares = [r for r in rows if "sandwiched" in r.case]
    assert [round(r.value) for r in shares] == [90, 90]


def test_a_flag_spawn_refuses_is_the_profiles_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """It was a traceback around spawn's own line (RuntimeError: spawn did not name...)."""
    cpu_share = tool("cpu_share")
    monkeypatch.chdir(tmp_path)
    assert cpu_share.main(["--n", "2", "--spread", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["cpu_share: spawn: scenario: spread must be finite and > 0, got -1.0"]
