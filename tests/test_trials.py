"""tools/trials.py and the study package: grid, resume, aggregation and the per-run metrics on
a tiny grid."""

from __future__ import annotations

import contextlib
import csv
import io
import math
from pathlib import Path

import numpy as np
import pytest
from procs import alive, descendants, env, kill_all, tool, wait_for

from agent.adversary import make_agents
from engine.runner import run
from protocol.config import ConfigError
from runconfig import scenario
from runconfig.roles import assign
from study import aggregate as agg
from study import grid as gr
from study import honest, report, results, runs

ROOT = Path(__file__).resolve().parent.parent


trials = tool("trials")
TINY = ["--seeds", "0-1", "--adversaries", "0,1", "--kinds", "close", "--bump", "on,off"]


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_parsing_and_grid() -> None:
    assert gr.parse_ints("0-3,7,2", "seeds") == [0, 1, 2, 3, 7]
    assert gr.parse_switch("on,off", "bump") == [True, False]
    with pytest.raises(ConfigError, match="seeds"):
        gr.parse_ints("3-1", "seeds")
    with pytest.raises(ConfigError, match="more than 1,000,000 values"):  # refused unbuilt
        gr.parse_ints("0-1000000000000", "seeds")
    with pytest.raises(ConfigError, match="more than 1,000,000 values"):
        gr.parse_ints("0-499999,500000-1000000", "seeds")
    assert len(gr.parse_ints("5,0-999999", "seeds")) == gr.MAX_VALUES
    with pytest.raises(ConfigError, match="bump"):
        gr.parse_switch("maybe", "bump")
    with pytest.raises(ConfigError, match="kinds"):
        gr.parse_kinds("close,sneaky")
    cells = gr.grid(["close", "far"], [0, 2], [True], [True, False])
    # a count of 0 is one cell whatever the kinds
    assert [(c.kind, c.adversaries, c.bump) for c in cells] == [
        ("none", 0, True),
        ("close", 2, True),
        ("far", 2, True),
        ("none", 0, False),
        ("close", 2, False),
        ("far", 2, False),
    ]


def test_resume_skips_finished_runs(tmp_path: Path) -> None:
    base = scenario.override(scenario.load("heterogeneous"), {"steps": 60})
    cells = gr.grid(["close"], [0, 1], [True], [True, False])
    tasks = gr.build_tasks(base, cells, [0, 1], {})
    assert len(tasks) == 8 and len({t.key for t in tasks}) == 8
    first = runs.run_grid(tasks[:5], tmp_path, jobs=1, stream=io.StringIO())
    assert (first.executed, first.skipped) == (5, 0)
    assert len(rows(tmp_path / "results.csv")) == 5
    again = runs.run_grid(tasks, tmp_path, jobs=2, stream=io.StringIO())
    assert (again.executed, again.skipped) == (3, 5)  # only the unfinished runs, in a pool
    assert len(rows(tmp_path / "results.csv")) == 8 and len(again.rows) == 8
    done = runs.run_grid(tasks, tmp_path, jobs=1, stream=io.StringIO())
    assert (done.executed, done.skipped) == (0, 8)
    assert len(rows(tmp_path / "results.csv")) == 8
    # a changed configuration (more steps) is a different run, not a finished one
    longer = gr.build_tasks(scenario.override(base, {"steps": 61}), cells[:1], [0], {})
    assert runs.run_grid(longer, tmp_path, stream=io.StringIO()).executed == 1


def test_main_writes_tables_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    args = TINY + ["--steps", "200", "--out", str(out), "--jobs", "1"]
    assert trials.main(args) == 0
    err = capsys.readouterr().err
    assert "8 run(s)" in err and "0 skipped" in err
    got = rows(out / "results.csv")
    assert len(got) == 8
    assert {r["bump"] for r in got} == {"on", "off"}
    # the paper's guarantee on this tiny grid: no honest bound violation with the bump on
    assert all(int(r["honest_viol"]) == 0 for r in got if r["bump"] == "on")
    assert all(r["closest_adv"] == "" for r in got if r["adversaries"] == "0")
    table = (out / "summary.md").read_text()
    assert table.count("\n") == 2 + 4 and "1 close" in table
    assert (out / "summary.csv").is_file()
    assert trials.main(args) == 0
    err = capsys.readouterr().err
    assert "0 run(s)" in err and "8 skipped" in err
    assert len(rows(out / "results.csv")) == 8


def test_aggregation_means_and_spreads() -> None:
    cell = gr.Cell("close", 1, True, False)
    other = gr.Cell("none", 0, True, False)
    base = {c: "" for c in results.COLUMNS}
    mk = [
        {
            **base,
            "kind": "close",
            "adversaries": "1",
            "negotiate": "on",
            "bump": "off",
            "honest_viol": v,
            "settled_time": st,
            "closest_adv": "2.5",
        }
        for v, st in (("10", "20.0"), ("20", ""), ("30", "40.0"))
    ]
    mk.append(
        {
            **base,
            "kind": "none",
            "adversaries": "0",
            "negotiate": "on",
            "bump": "off",
            "honest_viol": "0",
            "settled_time": "5.0",
        }
    )
    s_cell, s_other = agg.aggregate(mk, [cell, other])
    assert (s_cell.runs, s_cell.settled, s_cell.honest_viol_runs) == (3, 2, 3)
    m, sd, n = s_cell.stats["honest_viol"]
    assert (m, n) == (20.0, 3) and sd == pytest.approx(10.0)  # sample sd
    assert s_cell.stats["settled_time"][:3] == (30.0, pytest.approx(math.sqrt(200)), 2)
    assert (s_other.runs, s_other.honest_viol_runs) == (1, 0)
    assert math.isnan(s_other.stats["closest_adv"][0])
    table = report.markdown([s_cell, s_other])
    assert "| 1 close | on | off | 3 | 2/3 | 3/3 | 30.0 ± 14.1 | 20 ± 10 |" in table
    assert "| 0 | on | off | 1 | 1/1 | 0/1 | 5.0 | 0 |" in table


def test_metrics_from_arrays_match_the_in_process_tracker() -> None:
    cfg = assign(
        scenario.resolve(
            scenario.override(scenario.load("heterogeneous"), {"steps": 150, "bump": False})
        ),
        2,
        "close",
    )
    live = runs.run_inprocess(cfg)
    res = run(cfg, agents=make_agents(cfg))
    again = honest.metrics_from_arrays(cfg, res.t, res.x, res.v, res.pins, res.d, res.dhat)
    assert live.keys() == again.keys()
    for k in live:
        assert live[k] == pytest.approx(again[k], nan_ok=True), k
    assert live["honest_viol"] > 0 and np.isfinite(live["closest_adv"])


def test_record_keeps_an_export_with_roles(tmp_path: Path) -> None:
    args = ["--seeds", "0", "--adversaries", "1", "--kinds", "far", "--bump", "on"]
    args += ["--steps", "20", "--out", str(tmp_path), "--record", "--jobs", "1"]
    assert trials.main(args) == 0
    (npz,) = sorted((tmp_path / "runs").glob("*.npz"))
    with np.load(npz) as z:
        assert list(z["role"]) == ["honest"] * 6 + ["far"]
        assert z["x"].shape == (21, 7, 2)


def test_processes_give_the_in_process_numbers(tmp_path: Path) -> None:
    """--processes runs real processes (spawn.py --config) and reads the recording back: a
    lockstep run is the in-process reference run bit for bit, so every metric is the same
    (the batch engine's compiled step agrees to ~1e-15, not in every bit)."""
    base = [
        "--seeds",
        "1",
        "--adversaries",
        "1",
        "--kinds",
        "close",
        "--bump",
        "on",
        "--steps",
        "150",
    ]
    assert trials.main(base + ["--engine", "reference", "--out", str(tmp_path / "inproc")]) == 0
    assert trials.main(base + ["--processes", "--record", "--out", str(tmp_path / "procs")]) == 0
    a = rows(tmp_path / "inproc" / "results.csv")
    b = rows(tmp_path / "procs" / "results.csv")
    assert len(a) == len(b) == 1
    skip = {"wall", "runner", "wall_s"}
    assert {k: v for k, v in a[0].items() if k not in skip} == {
        k: v for k, v in b[0].items() if k not in skip
    }
    (rec,) = (tmp_path / "procs" / "runs").glob("*.rrd")
    with np.load(rec.with_suffix(".npz")) as z:
        assert list(z["role"]) == ["honest"] * 6 + ["close"]


def test_bad_flags_are_refused(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    assert trials.main(["--seed", "3", "--out", str(tmp_path)]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert trials.main(["--kinds", "close", "--adv-rate", "1", "--out", str(tmp_path)]) == 2
    assert "--adv-rate" in capsys.readouterr().err
    # a resolved configuration was silently ignored (the default scenario ran instead)
    assert trials.main(["--config", str(tmp_path / "run.json"), "--out", str(tmp_path)]) == 2
    assert "--config: trials varies the seed" in capsys.readouterr().err
    # a results.csv of another version: its message was the last line of a traceback
    out = tmp_path / "old"
    out.mkdir()
    (out / "results.csv").write_text("key,seed\nabc,0\n")
    assert trials.main(["--seeds", "0", "--steps", "5", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "written by another version of trials.py" in err and "Traceback" not in err
    # its header alone (a study stopped before its first row): rows went in under it
    (out / "results.csv").write_text("key,seed\n")
    assert trials.main(["--seeds", "0", "--steps", "5", "--out", str(out)]) == 2
    assert "written by another version of trials.py" in capsys.readouterr().err
    assert (out / "results.csv").read_text() == "key,seed\n"
    # an adversary kind's parameter, and no adversary in any cell: it was ignored
    flags = ["--adversaries", "0", "--kinds", "far", "--adv-separation", "2"]
    assert trials.main([*flags, "--out", str(tmp_path / "a")]) == 2
    assert "--adv-separation: an adversary kind's" in capsys.readouterr().err
    # above 256 agents the batch engine keeps no (n, n) arrays: an AttributeError traceback
    big = ["--scenario", "large", "--n", "300", "--steps", "2", "--seeds", "0"]
    assert trials.main([*big, "--out", str(tmp_path / "big")]) == 2
    assert "give --engine reference without --record" in capsys.readouterr().err
    assert not (tmp_path / "big").exists()


def test_each_cell_runs_as_labelled_whatever_the_scenario_file_says() -> None:
    """A scenario with trust on and an [adversaries] table ran them in the cells labelled
    trust off and 0 adversaries (and made the two trust cells one, by their equal keys)."""
    from runconfig import scenario
    from study.grid import build_tasks, grid

    base = scenario.override(scenario.load("heterogeneous"), {"trust": True, "steps": 5})
    base.adversaries = {"count": 2, "kind": "close"}
    cells = grid(["close"], [0, 1], [True], [True], [False, True])
    tasks = build_tasks(base, cells, [0], {})
    assert len({t.key for t in tasks}) == len(tasks) == 4
    for t in tasks:
        assert t.config.roles.count("close") == t.cell.adversaries, t.cell
        assert all(a.trust == t.cell.trust for a in t.config.agents), t.cell


def test_a_row_cut_while_written_is_run_again_not_glued_to(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A study cut in the middle of a row (a crash, a full disk): the next row was appended
    to the partial line, that run's key counted as done, and another run's row was lost."""
    args = ["--seeds", "0-2", "--adversaries", "0", "--bump", "on", "--steps", "20"]
    args += ["--out", str(tmp_path), "--jobs", "1"]
    assert trials.main(args) == 0
    path = tmp_path / "results.csv"
    whole = rows(path)
    text = path.read_text()
    path.write_text(text[: text.rindex("\n", 0, len(text) - 1) + 1 + 30])  # 30 chars of row 3
    capsys.readouterr()
    assert trials.main(args) == 0
    err = capsys.readouterr().err
    assert "ended in a partial row" in err and "1 run(s)" in err and "2 skipped" in err, err
    again = rows(path)
    assert len(again) == 3 and {r["key"] for r in again} == {r["key"] for r in whole}
    assert all(None not in r and r["wall_s"] for r in again)  # every row whole


def test_record_says_which_runs_it_will_not_record(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """``--record`` on a grid already run without it: the finished runs are not run again,
    so not recorded; it said nothing of that and recorded nothing."""
    args = ["--seeds", "0-1", "--adversaries", "0", "--bump", "on", "--steps", "20"]
    args += ["--out", str(tmp_path), "--jobs", "1"]
    assert trials.main(args) == 0
    capsys.readouterr()
    assert trials.main([*args, "--seeds", "0-2", "--record"]) == 0
    err = capsys.readouterr().err
    assert "2 run(s) are already in" in err and "without a recording" in err, err
    assert len(list((tmp_path / "runs").glob("*.rrd"))) == 1  # the one new run


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_ctrl_c_keeps_what_is_done_and_the_same_command_runs_the_rest(
    tmp_path: Path, sig: str
) -> None:
    """Ctrl-C (to the terminal's whole process group) or SIGTERM (to trials alone) mid-grid:
    one line saying how many runs are kept, exit code 130, no traceback from any pool
    worker (there was one from each, and SIGTERM gave none of it); the runs kept are the
    ones in results.csv, and the same command then runs only the others."""
    import os
    import re
    import signal
    import subprocess
    import sys

    from procs import ROOT, env, wait_for

    out = tmp_path / "t"
    cmd = [sys.executable, str(ROOT / "tools" / "trials.py"), "--seeds", "0-5", "--steps", "300"]
    cmd += ["--engine", "reference", "--jobs", "2", "--out", str(out), "--n", "5"]
    csv_path = out / "results.csv"
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,  # its own group, as a terminal's job
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        wait_for(lambda: len(results.read_rows(csv_path)) >= 2, 120, "two runs done")
        if sig == "SIGINT":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:  # the tool and its pool's workers, even when it exited first
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    said = re.search(r"trials: interrupted after [\d.]+ s: (\d+) of (\d+) run\(s\) are in", err)
    assert said, err
    kept, total = int(said[1]), int(said[2])
    assert kept == len(results.read_rows(csv_path)) and 2 <= kept < total, err
    again = subprocess.run(cmd, cwd=tmp_path, env=env(), capture_output=True, text=True,
                           timeout=600)  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert f"{total - kept} run(s) in" in again.stderr and f"{kept} skipped" in again.stderr
    assert len(results.read_rows(csv_path)) == total


# -- audit: what results.csv holds, what is refused, what the summary counts -----------------

SMALL = ["--seeds", "0-1", "--adversaries", "0", "--bump", "on", "--steps", "20", "--jobs", "1"]


def test_rows_name_their_runner_and_another_runner_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """The engine was in neither the key nor the file: a resume with --engine reference on
    rows of the batch engine mixed the two (which differ in chaotic runs) in one summary."""
    assert trials.main([*SMALL, "--out", str(tmp_path)]) == 0
    assert {r["runner"] for r in rows(tmp_path / "results.csv")} == {"batch"}
    before = (tmp_path / "results.csv").read_bytes()
    capsys.readouterr()
    assert (
        trials.main([*SMALL, "--seeds", "0-2", "--engine", "reference", "--out", str(tmp_path)])
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--out {tmp_path} holds runs of --engine batch" in err, err
    assert "give --engine batch" in err
    assert (tmp_path / "results.csv").read_bytes() == before


def test_invalid_rows_run_again_and_are_not_summarised(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A short row (fields missing: None, which counted as settled) and a non-numeric metric
    (a ValueError traceback in the summary): both are left out, warned of, and run again;
    the summary has one row per run."""
    args = [*SMALL, "--engine", "reference", "--out", str(tmp_path)]
    assert trials.main(args) == 0
    path = tmp_path / "results.csv"
    head, first, second = path.read_text().splitlines()
    assert first.split(",")[7] == "0" and second.split(",")[7] == "1"  # seed
    bad = second.split(",")
    bad[results.COLUMNS.index("honest_viol")] = "lots"
    path.write_text("\n".join([head, ",".join(first.split(",")[:12]), ",".join(bad)]) + "\n")
    capsys.readouterr()
    assert trials.main(args) == 0
    err = capsys.readouterr().err
    assert "2 row(s) not as trials.py writes them" in err and "line 2: fields missing" in err
    assert "2 run(s) in" in err and "0 skipped" in err, err
    assert len(results.read_rows(path)) == 2 and len(path.read_text().splitlines()) == 5
    table = (tmp_path / "summary.md").read_text()
    assert "| 0 | on | on | 2 | 0/2 | 0/2 |" in table, table  # 2 runs, neither settled
    # the same again: nothing runs, the table is the same
    assert trials.main(args) == 0
    assert "0 run(s) in" in capsys.readouterr().err
    assert (tmp_path / "summary.md").read_text() == table


def test_a_stray_quote_costs_its_own_row_only(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A field that opens a quote and never closes it: the whole-file reader took every line
    after it, new rows too, as the rest of that field (those runs ran again at every resume,
    and the summary left them out with exit 0).  Now only its own line is bad."""
    args = [*SMALL, "--engine", "reference", "--out", str(tmp_path)]
    assert trials.main(args) == 0
    path = tmp_path / "results.csv"
    head, first, second = path.read_text().splitlines()
    bad = first.split(",")
    bad[1] = '"' + bad[1]  # no closing quote
    path.write_text("\n".join([head, ",".join(bad), second]) + "\n")
    capsys.readouterr()
    assert trials.main(args) == 0
    err = capsys.readouterr().err
    assert "1 row(s) not as trials.py writes them" in err and "e.g. line 2" in err, err
    assert "1 run(s) in" in err and "1 skipped" in err, err
    rows = results.read_rows(path)
    assert sorted(r["seed"] for r in rows) == ["0", "1"]  # the row after it, and the rerun
    assert "| 0 | on | on | 2 |" in (tmp_path / "summary.md").read_text()


def test_row_checks() -> None:
    good = {c: "" for c in results.COLUMNS}
    good.update(key="k", adversaries="0", seed="1", steps="20", negotiate="on", bump="on")
    good.update(trust="off", runner="batch", settled_time="inf", honest_viol="3")
    assert results.row_problem(good) is None
    assert "fields missing" in results.row_problem({**good, "wall_s": None})
    assert "more fields" in results.row_problem({**good, None: ["x"]})
    assert "seed" in results.row_problem({**good, "seed": "x"})
    assert "runner" in results.row_problem({**good, "runner": "turbo"})
    assert "settled_time" in results.row_problem({**good, "settled_time": "soon"})


def test_a_refused_results_file_is_left_as_it_was(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """Another version's results.csv lost its last line (cut as a partial row) before it
    was refused; a binary file and a folder gave tracebacks."""
    cases = {
        "other": b"key,seed\nabc,0\nxyz,1",  # no newline at the end
        "binary": b"\x89PNG\r\n\x1a\n\xff\xfe\x00\x00",
    }
    for name, data in cases.items():
        out = tmp_path / name
        out.mkdir()
        (out / "results.csv").write_bytes(data)
        assert trials.main([*SMALL, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert (out / "results.csv").read_bytes() == data
    folder = tmp_path / "folder"
    (folder / "results.csv").mkdir(parents=True)
    assert trials.main([*SMALL, "--out", str(folder)]) == 2
    assert "results.csv: not a file" in capsys.readouterr().err


def test_a_second_run_on_one_out_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Two runs on one --out both ran every run and could interleave lines in results.csv."""
    import fcntl

    with (tmp_path / results.LOCK_NAME).open("a") as held:  # as another trials run holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert trials.main([*SMALL, "--out", str(tmp_path)]) == 2
        assert f"another trials run is writing to {tmp_path}" in capsys.readouterr().err
        assert not (tmp_path / "results.csv").exists()
    assert trials.main([*SMALL, "--out", str(tmp_path)]) == 0  # once it is let go


def test_rows_of_other_grids_are_said_and_left_out_of_the_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    assert trials.main([*SMALL, "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    assert trials.main([*SMALL, "--seeds", "1", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "also holds 1 row(s) of other grids" in err and "this grid's 1 only" in err, err
    assert "| 0 | on | on | 1 |" in (tmp_path / "summary.md").read_text()


def test_a_run_of_adversaries_only_has_no_honest_metrics(tmp_path: Path) -> None:
    """Every agent an adversary: the honest metrics read 0 ("0/1 runs with honest
    violations"), a result about honest agents that are not there."""
    args = ["--seeds", "0", "--n", "3", "--adversaries", "3", "--kinds", "close", "--bump", "on"]
    assert trials.main([*args, "--steps", "20", "--out", str(tmp_path)]) == 0
    (row,) = rows(tmp_path / "results.csv")
    for col in honest.HONEST_ONLY + ("honest_components", "honest_settled_time"):
        assert row[col] == "", col
    assert row["paper_viol_max"] != ""  # the flock's metrics are there
    table = (tmp_path / "summary.md").read_text()
    assert "| 3 close | on | on | 1 | 0/1 | - | - | - | - |" in table, table
    assert table.rstrip().endswith("| off | - |")
    (summary,) = rows(tmp_path / "summary.csv")
    assert summary["honest_viol_runs"] == summary["honest_settled"] == ""


def test_a_failed_run_is_one_line_and_keeps_the_runs_done(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A runner's RuntimeError (spawn.py failing, say) escaped trials as a traceback."""
    real = runs.RUNNERS["inprocess"]

    def fails_on_seed_1(config, record=None):  # type: ignore[no-untyped-def]
        if config.seed == 1:
            raise RuntimeError("spawn.py failed (exit 1): the router is gone")
        return real(config, record)

    args = [*SMALL, "--seeds", "0-2", "--engine", "reference", "--out", str(tmp_path)]
    monkeypatch.setitem(runs.RUNNERS, "inprocess", fails_on_seed_1)
    assert trials.main(args) == 1
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("trials:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "seed 1 failed: spawn.py failed (exit 1): the router is gone" in lines[0]
    assert "1 of 3 run(s) are in" in lines[0]
    assert [r["seed"] for r in rows(tmp_path / "results.csv")] == ["0"]
    monkeypatch.setitem(runs.RUNNERS, "inprocess", real)
    assert trials.main(args) == 0
    assert "2 run(s) in" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("steps", "cut", "said"),
    [
        (6, 1.0, "its recording has 7 of its 11 steps"),  # closed cleanly, steps missing
        (10, 0.3, "the file is truncated: cut before the first flush"),
    ],
)
def test_a_recording_without_every_step_is_a_failed_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, steps: int, cut: float, said: str
) -> None:
    """--processes took a recording missing steps (a recorder that fell behind, a file cut
    short) as the whole run: its violations undercounted, no error (or a RecordingError
    traceback)."""
    import shutil
    import subprocess

    from recorder.inprocess import record_run

    base = scenario.override(scenario.load("heterogeneous"), {"steps": 10})
    (task,) = gr.build_tasks(base, gr.grid(["close"], [0], [True], [True]), [0], {})
    _, made = record_run(
        scenario.resolve(scenario.override(base, {"steps": steps})), tmp_path / "r.rrd"
    )
    data = made.read_bytes()
    made.write_bytes(data[: int(len(data) * cut)])

    def spawn(cmd: list[str], **kw: object) -> subprocess.CompletedProcess:
        """spawn.py as far as run_processes sees it: exit 0 and a recording in --record-dir."""
        arg = dict(zip(cmd[2::2], cmd[3::2], strict=False))
        shutil.copy(made, Path(arg["--record-dir"]) / f"{arg['--run-id']}.rrd")
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(runs.subprocess, "run", spawn)
    with pytest.raises(runs.RunFailed, match="honest, neg on, bump on, seed 0 failed: ") as e:
        runs.execute(("processes", task))
    assert said in str(e.value)


def test_honest_times_are_the_steps_times() -> None:
    """The tracker timed honest settling by row index x ts: a recording's rows from t = 5 s
    (or with steps missing) gave a time 5 s early (the flock's settled time used t)."""
    cfg = scenario.resolve(scenario.override(scenario.load("heterogeneous"), {"steps": 9}))
    n, rows_ = cfg.n, 4
    t = 5.0 + cfg.world.ts * np.arange(rows_)
    x = np.zeros((rows_, n, 2))
    x[:, :, 0] = 5.0 * np.arange(n)  # a chain at rest: settled from the first row
    v = np.zeros_like(x)
    pins = np.zeros((rows_, n), dtype=bool)
    d = np.full((rows_, n, n), np.nan)
    got = honest.metrics_from_arrays(cfg, t, x, v, pins, d, d.copy())
    assert got["settled_time"] == 5.0
    assert got["honest_settled_time"] == 5.0


def test_the_summary_does_not_depend_on_the_rows_order() -> None:
    """Rows came in the order runs finished (a pool, resumes): sums' last bits changed."""
    base = {c: "" for c in results.COLUMNS}
    base.update(kind="none", adversaries="0", negotiate="on", bump="on", trust="off")
    mk = [
        {**base, "key": f"k{s}", "seed": str(s), "centroid_end": v}
        for s, v in enumerate(("0.1", "0.2", "0.3"))
    ]
    cell = gr.Cell("none", 0, True, True)
    (a,) = agg.aggregate(mk, [cell])
    (b,) = agg.aggregate(mk[::-1], [cell])
    assert a.stats["centroid_end"] == b.stats["centroid_end"]  # to the last bit
    assert a.stats["centroid_end"][0] == (0.1 + 0.2 + 0.3) / 3


def test_run_grid_returns_rows_in_grid_order(tmp_path: Path) -> None:
    base = scenario.override(scenario.load("heterogeneous"), {"steps": 10})
    tasks = gr.build_tasks(base, gr.grid(["close"], [0], [True], [True]), [0, 1, 2], {})
    null = io.StringIO()
    runs.run_grid(tasks[2:], tmp_path, stream=null)
    got = runs.run_grid(tasks, tmp_path, stream=null)
    assert [r["key"] for r in got.rows] == [t.key for t in tasks]


def test_batches_are_capped_so_rows_land_as_the_study_goes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The batch engine ran a study as `jobs` batches, each of its share of every run: no row
    was written until a batch ended, and a Ctrl-C lost them all.  A batch now holds at most
    BATCH_AGENT_STEPS agent-steps; the rows are those of the uncapped batches."""
    base = scenario.override(scenario.load("heterogeneous"), {"steps": 10})
    tasks = gr.build_tasks(base, gr.grid(["close"], [1], [True], [True]), list(range(5)), {})
    null = io.StringIO()
    want = runs.run_grid(tasks, tmp_path / "a", runner="batch", stream=null).rows
    sizes: list[int] = []
    real = runs.execute_batch

    def counted(batch: list) -> list:
        sizes.append(len(batch))
        return real(batch)

    n = tasks[0].config.n
    monkeypatch.setattr(runs, "BATCH_AGENT_STEPS", 2 * n * 10)
    monkeypatch.setattr(runs, "execute_batch", counted)
    got = runs.run_grid(tasks, tmp_path / "b", runner="batch", stream=null).rows
    assert sizes == [2, 2, 1]
    assert [r["key"] for r in got] == [r["key"] for r in want]
    for a, b in zip(got, want, strict=True):
        assert {k: v for k, v in a.items() if k != "wall_s"} == {
            k: v for k, v in b.items() if k != "wall_s"
        }


def test_track_mean_is_over_the_steps_that_have_one() -> None:
    """One step without a tracking error (no live agent) made the run's mean NaN."""
    from world.envmetrics import summarise

    got = summarise({"track_error": np.array([1.0, np.nan, 3.0])})
    assert got["track_mean"] == 2.0
    assert math.isnan(summarise({"track_error": np.array([np.nan])})["track_mean"])
    assert math.isnan(summarise({})["track_mean"])


def test_settled_counts_only_a_time_that_is_there() -> None:
    """``settled_time != ""`` counted a missing field (None) or a "nan" as settled."""
    base = {c: "" for c in results.COLUMNS}
    base.update(kind="none", adversaries="0", negotiate="on", bump="on", trust="off")
    mk = [
        {**base, "key": f"k{s}", "seed": str(s), "settled_time": st, "honest_settled_time": st}
        for s, st in enumerate(("nan", None, "", "12.5"))
    ]
    (s,) = agg.aggregate(mk, [gr.Cell("none", 0, True, True)])
    assert (s.runs, s.settled, s.honest_settled) == (4, 1, 1)


def test_a_failed_batch_names_its_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    base = scenario.override(scenario.load("heterogeneous"), {"steps": 5})
    tasks = gr.build_tasks(base, gr.grid(["close"], [0], [True], [True]), [0, 1], {})

    def fails(configs: list) -> list:
        raise RuntimeError("out of memory")

    monkeypatch.setattr(runs, "run_batch_inprocess", fails)
    with pytest.raises(runs.RunFailed, match="runs honest, .*seeds 0,1 failed: out of memory"):
        runs.execute_batch(tasks)


def test_workers_of_a_trials_killed_with_9_die_with_it(tmp_path: Path) -> None:
    """A trials killed with -9 left its pool's workers running their runs (hours of a batch)
    for nothing, holding the study's lock: the next trials on that --out was refused until
    they ended.  They now die with their parent, and the lock is free."""
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "out"
    flags = ["--seeds", "0-1", "--adversaries", "0", "--engine", "reference", "--steps"]
    flags += ["200000", "--jobs", "2", "--out", str(out)]
    cmd = [sys.executable, str(ROOT / "tools" / "trials.py"), *flags]
    study = subprocess.Popen(
        cmd, cwd=tmp_path, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    workers: set[int] = set()
    try:
        workers = wait_for(lambda: len(descendants(study.pid)) >= 2 and descendants(study.pid),
                           60, "the pool's two workers")  # fmt: skip
        wait_for(lambda: (out / results.LOCK_NAME).exists(), 30, "the lock file")
        os.kill(study.pid, signal.SIGKILL)
        study.wait(10)
        wait_for(lambda: not any(alive(w) for w in workers), 20, "the workers to die")
        with results.lock(out):  # free: no orphan holds it
            pass
    finally:
        kill_all(study, workers, tmp_path)


def test_ctrl_c_while_the_grid_is_resolved_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """A grid of 100,000 seeds takes most of a minute to resolve, in silence: a Ctrl-C then
    was a traceback from deep in the resolve. Now a line says so, and one says nothing ran."""

    def interrupted(*args: object, **kw: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(trials, "build_tasks", interrupted)
    monkeypatch.setattr(trials, "RESOLVE_NOTICE", 2)
    out = tmp_path / "study"
    assert (
        trials.main(["--seeds", "0-1", "--adversaries", "0", "--bump", "on", "--out", str(out)])
        == 130
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == "trials: resolving the grid's 2 runs"
    assert err[-1] == "trials: interrupted while resolving the grid: nothing was run"
    assert not out.exists()


def test_the_closing_line_counts_the_processes_the_runs_ran_in(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """It said '--jobs' (1000 with --jobs 1000): the batch engine runs 5 seeds of one cell in
    3 batches at --jobs 4 (2, 2 and 1), so in 3 processes."""
    flags = ["--seeds", "0-4", "--bump", "on", "--adversaries", "0", "--steps", "20"]
    assert trials.main([*flags, "--jobs", "4", "--out", str(tmp_path / "a")]) == 0
    assert "5 run(s) in" in (err := capsys.readouterr().err) and " on 3 job(s)," in err, err


def test_sigterm_while_the_grid_is_resolved_is_the_same_one_line(tmp_path: Path) -> None:
    """SIGTERM there was Python's default: no line, and -15 for a shell to read."""
    import signal
    import subprocess
    import sys

    from procs import ROOT

    out = tmp_path / "big"
    cmd = [sys.executable, str(ROOT / "tools" / "trials.py"), "--seeds", "0-100000",
           "--adversaries", "0", "--bump", "on", "--steps", "1", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(
        cmd, env=env(), stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        assert proc.stderr is not None
        first = proc.stderr.readline()  # blocks until trials says it resolves (or exits)
        assert first.startswith("trials: resolving the grid's 100,001 runs"), first
        proc.send_signal(signal.SIGTERM)
        err = proc.stderr.read()
        assert proc.wait(timeout=60) == 130, err
    finally:
        kill_all(proc, set(), tmp_path)
    assert (
        err.strip().splitlines()[-1]
        == "trials: interrupted while resolving the grid: nothing was run"
    )
    assert not out.exists()
