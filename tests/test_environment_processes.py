"""Issue 16 over Zenoh: each scenario with obstacles, a moving target or robot classes run
in lockstep by agent processes is its in-process run, bit for bit (the beta-agents and the
reference travel in the beacon, docs/protocol.md, version 3)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from procs import ROOT, env

from engine.runner import run
from runconfig import scenario

STEPS = 400  # past the first obstacles (the beta term acts from step ~200 in both fields)


@pytest.mark.parametrize("name", ["obstacles", "corridor", "tracking", "mixed-robots"])
def test_lockstep_of_each_new_scenario_equals_in_process(name: str, tmp_path: Path) -> None:
    trace = tmp_path / "trace.npz"
    flags = ["--scenario", name, "--steps", str(STEPS), "--no-record", "--quiet"]
    cmd = [sys.executable, str(ROOT / "tools" / "spawn.py"), *flags, "--trace", str(trace)]
    out = subprocess.run(
        [*cmd, "--record-dir", str(tmp_path), "--run-id", f"env-{name}"],
        cwd=tmp_path,
        env=env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    got = np.load(trace)
    cfg = scenario.resolve(scenario.override(scenario.load(name), {"steps": STEPS}))
    ref = run(cfg)
    assert got["x"].shape == ref.x.shape
    assert np.array_equal(got["x"], ref.x) and np.array_equal(got["v"], ref.v)
    assert np.array_equal(got["pins"], ref.pins)
    if cfg.environment.obstacles:  # the run did meet its obstacles, and never entered one
        assert 0.0 < ref.extra["obstacle_dist"].min() < cfg.agents[0].d_obs
