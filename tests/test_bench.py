"""tools/bench.py's account of the machine beside its table: how busy the CPUs were during
each benchmark, and how much of their time the host's hypervisor gave other guests."""

from __future__ import annotations

from pathlib import Path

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
