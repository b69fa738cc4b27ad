"""Scenarios (runconfig/scenario.py, runconfig/cli.py) and the export (tools/spawn.py)."""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from engine.runner import run
from protocol.config import ConfigError
from runconfig import cli, scenario
from runconfig.run import RunConfig
from world.physics import graph, select_pins, sense

ROOT = Path(__file__).resolve().parent.parent


def resolved(name: str, **values: object) -> RunConfig:
    return scenario.resolve(scenario.override(scenario.load(name), dict(values)))


def per_agent(cfg: RunConfig, name: str) -> np.ndarray:
    return np.array([getattr(a, name) for a in cfg.agents])


# --- bundled scenarios -----------------------------------------------------------------------


def test_bundled_scenarios_are_available() -> None:
    assert {"homogeneous", "heterogeneous", "fixed-heterogeneous"} <= set(scenario.available())


def test_homogeneous_as_specified() -> None:
    sc = scenario.load("homogeneous")
    assert (sc.n, sc.dim, sc.duration, sc.spread, sc.seed) == (30, 2, 90.0, 80.0, 0)
    cfg = scenario.resolve(sc)
    assert cfg.n == 30 and cfg.steps == 4500 and cfg.world.ts == 0.02
    assert all(a.d0 == 10.0 and not a.negotiate for a in cfg.agents)


@pytest.mark.parametrize("name", ["heterogeneous", "fixed-heterogeneous"])
def test_heterogeneous_as_specified(name: str) -> None:
    sc = scenario.load(name)
    assert (sc.n, sc.dim, sc.duration, sc.spread, sc.seed) == (7, 2, 60.0, 20.0, 0)
    cfg = scenario.resolve(sc)
    assert cfg.steps == 3000
    assert all(a.negotiate == (name == "heterogeneous") for a in cfg.agents)


def test_heterogeneous_draws_in_their_ranges_with_d0_clipped() -> None:
    clipped = 0
    for seed in range(10):
        cfg = resolved("heterogeneous", seed=seed)
        d_min, d_max, d0 = (per_agent(cfg, k) for k in ("d_min", "d_max", "d0"))
        assert np.all((d_min >= 5.0) & (d_min <= 7.0))
        assert np.all((d_max >= 9.0) & (d_max <= 13.0))
        assert np.all((d0 >= d_min) & (d0 <= d_max))
        assert len(set(d0.tolist())) > 1 and len(set(d_min.tolist())) == cfg.n
        clipped += int(np.sum((d0 == d_min) | (d0 == d_max)))
    assert clipped > 0  # U(5, 13) exceeds U(9, 13) often: the clip is exercised


def test_draw_order_is_the_documented_one() -> None:
    """Positions from default_rng([seed, 0]) agent by agent with rejection; parameters from
    default_rng([seed, 1]) agent by agent in [draw] order (d_min, d_max, d0), clip after."""
    for seed in (0, 5):
        cfg = resolved("heterogeneous", seed=seed)
        rng = np.random.default_rng([seed, 1])
        for a in cfg.agents:
            d_min = rng.uniform(5.0, 7.0)
            d_max = rng.uniform(9.0, 13.0)
            d0 = min(max(rng.uniform(5.0, 13.0), d_min), d_max)
            assert (a.d_min, a.d_max, a.d0) == (d_min, d_max, d0)
        rng = np.random.default_rng([seed, 0])
        xs: list[np.ndarray] = []
        while len(xs) < cfg.n:
            x = rng.uniform(-10.0, 10.0, size=2)
            if all(np.linalg.norm(x - y) >= 2.0 for y in xs):
                xs.append(x)
        np.testing.assert_array_equal(np.array(cfg.x0), np.array(xs))


def test_fixed_heterogeneous_has_the_same_draws() -> None:
    for seed in (0, 3):
        a, b = resolved("heterogeneous", seed=seed), resolved("fixed-heterogeneous", seed=seed)
        assert a.x0 == b.x0
        for pa, pb in zip(a.agents, b.agents, strict=True):
            assert (pa.d_min, pa.d_max, pa.d0) == (pb.d_min, pb.d_max, pb.d0)


@pytest.mark.parametrize("name", ["homogeneous", "heterogeneous"])
def test_initial_positions_apart_inside_the_box_at_rest(name: str) -> None:
    for seed in range(5):
        cfg = resolved(name, seed=seed)
        x = np.array(cfg.x0)
        assert x.shape == (cfg.n, 2)
        assert np.all(np.abs(x) <= cfg.spread / 2)
        dist = np.linalg.norm(x[:, None] - x[None, :], axis=-1)
        assert dist[np.triu_indices(cfg.n, 1)].min() >= 2.0
        assert np.all(np.array(cfg.v0) == 0.0)


def test_same_seed_same_run_other_seed_other_run() -> None:
    a = resolved("heterogeneous", seed=4, steps=100)
    b = resolved("heterogeneous", seed=4, steps=100)
    c = resolved("heterogeneous", seed=5, steps=100)
    assert a == b and a != c
    ra, rb = run(a), run(b)
    np.testing.assert_array_equal(ra.x, rb.x)
    np.testing.assert_array_equal(ra.d, rb.d)
    np.testing.assert_array_equal(ra.metrics, rb.metrics)


def test_dim_3_end_to_end() -> None:
    cfg = resolved("heterogeneous", dim=3, steps=100)
    assert cfg.dim == 3 and all(len(a.x_r) == 3 and len(a.v_r) == 3 for a in cfg.agents)
    x = np.array(cfg.x0)
    assert x.shape == (7, 3)
    dist = np.linalg.norm(x[:, None] - x[None, :], axis=-1)
    assert dist[np.triu_indices(7, 1)].min() >= 2.0
    res = run(cfg)
    assert res.x.shape == (101, 7, 3) and res.v.shape == (101, 7, 3)
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.v))
    assert np.any(res.x[-1] != res.x[0])
    assert np.any(res.x[-1][:, 2] != res.x[0][:, 2])  # it moves in the third dimension too


def test_steps_override_duration() -> None:
    assert resolved("heterogeneous", duration=2.0).steps == 100
    assert resolved("heterogeneous", duration=2.0, steps=7).steps == 7


# --- overrides and the CLI --------------------------------------------------------------------


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli.add_scenario_args(parser)
    return parser.parse_args(argv)


def test_cli_override_of_a_drawn_field() -> None:
    args = parse(["--scenario", "heterogeneous", "--d-min", "6.5", "--seed", "2", "--n", "5"])
    cfg = scenario.resolve(cli.scenario_from_args(args))
    assert cfg.n == 5 and cfg.seed == 2
    assert all(a.d_min == 6.5 for a in cfg.agents)
    d_max, d0 = per_agent(cfg, "d_max"), per_agent(cfg, "d0")
    assert np.all((d_max >= 9.0) & (d_max <= 13.0))  # still drawn
    assert np.all((d0 >= 6.5) & (d0 <= d_max))  # clipped after the override
    assert len(set(d_max.tolist())) == 5
    # the draw is still made, so the other draws are those of the run without the override
    plain = scenario.resolve(cli.scenario_from_args(parse(["--seed", "2", "--n", "5"])))
    assert np.array_equal(d_max, per_agent(plain, "d_max"))


def test_cli_override_of_world_and_agent_parameters() -> None:
    args = parse(["--scenario", "homogeneous", "--ts", "0.01", "--k-c", "2e5", "--negotiate", "on"])
    cfg = scenario.resolve(cli.scenario_from_args(args))
    assert cfg.world.ts == 0.01 and cfg.steps == 9000
    assert all(a.k_c == 2e5 and a.negotiate for a in cfg.agents)


def test_the_flags_passed_to_a_process_reproduce_negative_values() -> None:
    """spawn passes the overrides to its processes as flags: a value that starts with "-"
    (a target at negative x) was taken for a flag, and the world and agents exited at once."""
    from agent.process import parse_args as agent_args
    from world.process import parse_args as world_args

    argv = ["--scenario", "heterogeneous", "--x-r=-5,0", "--v-r=-0.5,-1e-3", "--k-nx=0.25",
            "--adversaries", "1", "--adversary-kind", "far", "--seed", "3"]  # fmt: skip
    given = cli.overrides(parse(argv))
    passed = cli.flags(given)
    assert all(f.startswith("--") and "=" in f for f in passed)  # one word each
    for child in (world_args, agent_args):
        args = child(["--run-id", "t", "--scenario", "heterogeneous", *passed])
        assert cli.overrides(args) == given
    cfg = scenario.resolve(cli.scenario_from_args(world_args(["--run-id", "t", *passed])))
    assert cfg.agents[0].x_r == (-5.0, 0.0) and cfg.agents[0].v_r == (-0.5, -1e-3)


def test_a_run_configuration_that_no_run_could_use_is_refused() -> None:
    """--config JSON: these ran (NaN positions, a NaN spread for late joiners, a negative
    seed) or were tracebacks (a row of the wrong dimension, a world that is not a table)."""
    good = scenario.resolve(scenario.load("heterogeneous")).to_dict()
    bad = {
        "x0 of agent 1 must be 2 finite numbers": {
            "x0": [good["x0"][0], [float("nan"), 0.0], *good["x0"][2:]]
        },
        "v0 of agent 0 must be 2 finite numbers": {"v0": [[0.0, 0.0, 0.0], *good["v0"][1:]]},
        "spread must be finite and > 0": {"spread": float("nan")},
        "seed must be >= 0 and < 2^63": {"seed": -3},
        "run configuration is malformed": {"world": [1]},
    }
    for message, change in bad.items():
        with pytest.raises(ConfigError, match=re.escape(message)):
            RunConfig.from_dict({**good, **change}).validate()
    RunConfig.from_dict(good).validate()


def test_adversary_flags_change_a_scenario_files_table_key_by_key(tmp_path: Path) -> None:
    """--adversaries 0 left a file's adversaries in, --adversary-kind was ignored, and
    --adversaries 1 replaced the file's kind and parameters with the default kind's."""
    from agent.process import parse_args as agent_args
    from world.process import parse_args as world_args

    path = tmp_path / "adv.toml"
    path.write_text('n = 5\n[adversaries]\ncount = 2\nkind = "far"\nseparation = 30.0\n')

    def run(*argv: str) -> RunConfig:
        return scenario.resolve(cli.scenario_from_args(parse(["--scenario", str(path), *argv])))

    def roles(cfg: RunConfig) -> list[tuple[str, dict]]:
        return [(cfg.role(i), cfg.adversary_params(i)) for i in range(cfg.n)]

    honest = ("honest", {})
    assert roles(run()) == [honest] * 3 + [("far", {"separation": 30.0})] * 2
    assert roles(run("--adversaries", "0")) == [honest] * 5
    assert roles(run("--adversaries", "1")) == [honest] * 4 + [("far", {"separation": 30.0})]
    assert (
        roles(run("--adv-separation", "25")) == [honest] * 3 + [("far", {"separation": 25.0})] * 2
    )
    close = roles(run("--adversary-kind", "close"))  # the far table's separation is not close's
    assert [r for r, _ in close] == ["honest"] * 3 + ["close"] * 2 and close[4][1] != {
        "separation": 30.0
    }
    with pytest.raises(ConfigError, match="--adv-rate do"):
        run("--adv-rate", "1")  # drift's, and the file's kind is far
    # the flags spawn gives its processes resolve the same run there
    for argv in ([], ["--adversaries", "0"], ["--adversaries", "1"], ["--adversary-kind", "close"]):
        passed = cli.scenario_flags(parse(["--scenario", str(path), *argv]))
        there = scenario.resolve(cli.scenario_from_args(world_args(["--run-id", "t", *passed])))
        assert there == run(*argv)
    # an agent's own --adversary KIND takes the --adv-* flags: not the run's
    assert not cli.given(
        agent_args(["--run-id", "t", "--adversary", "far", "--adv-separation", "9"])
    )


def test_a_flag_replaces_a_robot_class_value_and_a_duration_a_files_steps(tmp_path: Path) -> None:
    """--r 5 on mixed-robots left each class's r (the help says: the same for every agent),
    and --duration 1 ran a file's steps = 100."""
    plain = scenario.resolve(cli.scenario_from_args(parse(["--scenario", "mixed-robots"])))
    assert len({a.r for a in plain.agents}) == 3
    flagged = scenario.resolve(
        cli.scenario_from_args(parse(["--scenario", "mixed-robots", "--r", "5", "--v-max-i", "1"]))
    )
    assert {(a.r, a.v_max_i) for a in flagged.agents} == {(5.0, 1.0)}
    assert [a.u_max_i for a in flagged.agents] == [a.u_max_i for a in plain.agents]
    path = tmp_path / "steps.toml"
    path.write_text("steps = 100\n")
    assert scenario.resolve(cli.scenario_from_args(parse(["--scenario", str(path)]))).steps == 100
    short = ["--scenario", str(path), "--duration", "1"]
    assert scenario.resolve(cli.scenario_from_args(parse(short))).steps == 50
    both = [*short, "--steps", "7"]  # --steps still wins
    assert scenario.resolve(cli.scenario_from_args(parse(both))).steps == 7
    with pytest.raises(ConfigError, match="not a number of ts steps"):
        scenario.resolve(cli.scenario_from_args(parse(["--duration", "1e300", "--ts", "1e-10"])))


def test_unknown_keys_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown field"):
        scenario.override(scenario.load("heterogeneous"), {"speed": 3})
    bad = {
        "top.toml": 'name = "x"\ncolour = "red"\n',
        "agent.toml": "[agent]\nk_z = 1.0\n",
        "world.toml": "[world]\ngravity = 9.8\n",
        "draw.toml": "[draw]\nk_q = { uniform = [1.0, 2.0] }\n",
        "rule.toml": "[draw]\nd0 = { normal = [1.0, 2.0] }\n",
        "order.toml": "[draw]\nd0 = { uniform = [3.0, 2.0] }\n",
        "clip.toml": '[draw]\nd0 = { uniform = [1.0, 2.0], clip = ["lo", "hi"] }\n',
        # these were tracebacks (TypeError, numpy's OverflowError) or taken as 1 agent
        "agent5.toml": "agent = 5\n",
        "draw5.toml": "draw = 5\n",
        "adv5.toml": "adversaries = 5\n",
        "uniform5.toml": "[draw]\nd0 = { uniform = 5 }\n",
        "clip5.toml": "[draw]\nd0 = { uniform = [1.0, 2.0], clip = 5 }\n",
        "nan.toml": "[draw]\nd0 = { uniform = [nan, 2.0] }\n",
        "true.toml": "n = true\n",
        "name.toml": "name = [1, 2]\n",
    }
    for fname, text in bad.items():
        path = tmp_path / fname
        path.write_text(text)
        with pytest.raises(ConfigError, match="scenario"):
            scenario.load(str(path))


def test_bad_toml_gives_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("n = 7\n[agent\nk_c = \n")
    with pytest.raises(ConfigError, match="not valid TOML") as e:
        scenario.load(str(path))
    assert "broken.toml" in str(e.value)


def test_missing_scenario_lists_the_bundled_ones() -> None:
    with pytest.raises(ConfigError, match="heterogeneous"):
        scenario.load("no-such-scenario")


def test_scenario_file_by_path(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(
        'name = "mine"\nn = 4\nduration = 1.0\nspread = 30.0\nseed = 9\n'
        "[agent]\nd0 = 8.0\n[draw]\nr = { uniform = [12.0, 14.0] }\n"
    )
    cfg = scenario.resolve(scenario.load(str(path)))
    assert (cfg.name, cfg.n, cfg.steps, cfg.seed) == ("mine", 4, 50, 9)
    r = per_agent(cfg, "r")
    assert np.all((r >= 12.0) & (r <= 14.0)) and all(a.d0 == 8.0 for a in cfg.agents)


def test_spread_too_small_is_refused() -> None:
    with pytest.raises(ConfigError, match="spread"):
        resolved("homogeneous", spread=5.0)
    with pytest.raises(ConfigError, match="n must be"):
        resolved("homogeneous", n=0)


# --- export -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, np.ndarray], Path]:
    path = tmp_path_factory.mktemp("export") / "run.npz"
    out = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "spawn.py"), "--in-process"]
        + ["--steps", "50", "--export", str(path), "--record-dir", str(path.parent)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=path.parent,  # nothing into the repository's runs/
    )
    assert out.returncode == 0, out.stderr
    assert path.is_file()
    with np.load(path) as z:
        return {k: z[k] for k in z.files}, path


def test_export_keys_shapes_dtypes(exported: tuple[dict[str, np.ndarray], Path]) -> None:
    z, _ = exported
    k1, n, dim = 51, 7, 2
    assert {"t", "x", "v", "pins", "d", "dhat", "r", "d0", "d_min", "d_max", "k_d", "config"} <= (
        set(z)
    )
    assert z["t"].shape == (k1,) and z["t"].dtype == np.float64
    for key in ("x", "v"):
        assert z[key].shape == (k1, n, dim) and z[key].dtype == np.float64
    assert z["pins"].shape == (k1, n) and z["pins"].dtype == np.bool_
    for key in ("d", "dhat"):
        assert z[key].shape == (k1, n, n) and z[key].dtype == np.float64
    for key in ("r", "d0", "d_min", "d_max", "k_d"):
        assert z[key].shape == (n,) and z[key].dtype == np.float64
    assert z["config"].shape == () and z["config"].dtype.kind == "U"
    np.testing.assert_allclose(z["t"], np.arange(k1) * 0.02)


def test_export_config_and_per_agent_arrays(exported: tuple[dict[str, np.ndarray], Path]) -> None:
    z, _ = exported
    cfg = RunConfig.from_dict(json.loads(str(z["config"])))
    want = resolved("heterogeneous", steps=50)
    assert cfg.to_dict() == want.to_dict()
    for key in ("r", "d0", "d_min", "d_max", "k_d"):
        np.testing.assert_array_equal(z[key], per_agent(cfg, key))


def test_export_row_0_is_the_initial_state(exported: tuple[dict[str, np.ndarray], Path]) -> None:
    z, _ = exported
    cfg = RunConfig.from_dict(json.loads(str(z["config"])))
    assert z["t"][0] == 0.0
    np.testing.assert_array_equal(z["x"][0], np.array(cfg.x0))
    np.testing.assert_array_equal(z["v"][0], np.array(cfg.v0))
    assert np.isnan(z["d"][0]).all() and np.isnan(z["dhat"][0]).all()  # nobody seen yet
    s, _ = sense(z["x"][0], z["r"])
    np.testing.assert_array_equal(z["pins"][0], select_pins(graph(s)))


def test_export_rows_follow_the_model(exported: tuple[dict[str, np.ndarray], Path]) -> None:
    z, _ = exported
    x, v, d, dhat, r = z["x"], z["v"], z["d"], z["dhat"], z["r"]
    # step 8: position first, with the old velocity
    np.testing.assert_array_equal(x[1:], x[:-1] + 0.02 * v[:-1])
    # NaN exactly where i has never seen j before step k; memory kept once seen
    seen = np.zeros(d.shape[1:], dtype=bool)
    d0 = z["d0"][:, None]
    for k in range(d.shape[0]):
        assert np.array_equal(~np.isnan(d[k]), seen), k
        assert np.array_equal(~np.isnan(dhat[k]), seen), k
        s, dist = sense(x[k], r)
        if k + 1 < d.shape[0]:
            # first seen at step k: dhat_ji starts from d0_i and is filtered once (tau = 0.5)
            new = s & ~seen
            want = d0 + (0.02 / 0.5) * (dist - d0)
            np.testing.assert_allclose(dhat[k + 1][new], np.broadcast_to(want, new.shape)[new])
        seen = seen | s
    # d stays inside each agent's bounds (heterogeneous, d0 clipped)
    lo, hi = z["d_min"][None, :, None], z["d_max"][None, :, None]
    fin = ~np.isnan(d)
    assert np.all((d >= lo)[fin] & (d <= hi)[fin])
    # pins are only recomputed every pin_period = 10 steps
    for k in range(1, 51):
        if k % 10:
            np.testing.assert_array_equal(z["pins"][k], z["pins"][k - 1])


def test_spawn_refuses_bad_values_with_the_name() -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "spawn.py"), "--in-process", "--tau", "0"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert out.returncode == 2
    assert "tau" in out.stderr and "Traceback" not in out.stderr


def test_a_scenario_file_without_toml_is_read_as_a_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A TOML file named without .toml was looked up as a bundled scenario's name: 'no
    scenario', though the file was there."""
    path = tmp_path / "mine"
    path.write_text('name = "mine"\nn = 3\n')
    assert scenario.load(str(path)).n == 3
    with pytest.raises(ConfigError, match="no scenario 'mine'"):
        scenario.load("mine")  # a bare name is still a bundled one's
    monkeypatch.chdir(tmp_path)  # ... with a hint when a file of that name is here
    with pytest.raises(ConfigError, match=re.escape("no scenario 'mine' (the file here: ./mine)")):
        scenario.load("mine")
