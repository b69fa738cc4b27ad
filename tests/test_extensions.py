"""Every extension point, whatever is registered: each bundled scenario (one TOML file) and each
adversary kind (one file in runconfig/kinds/) runs in process and exports what it should."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from procs import tool

from runconfig import scenario
from runconfig.kinds import HONEST_COLOR, KINDS, Kind, color, kind_params
from runconfig.run import RunConfig
from world.physics import sense

ROOT = Path(__file__).resolve().parent.parent
STEPS = 300


spawn = tool("spawn")


def export(tmp_path: Path, *argv: str) -> dict[str, np.ndarray]:
    out = tmp_path / "run.npz"
    flags = ["--in-process", "--no-record", "--steps", str(STEPS), "--export", str(out)]
    assert spawn.main([*flags, *argv]) == 0
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


def check_export(z: dict[str, np.ndarray]) -> RunConfig:
    """What every export holds, whatever the scenario or kind."""
    config = RunConfig.from_dict(json.loads(str(z["config"])))
    n, dim = config.n, config.dim
    assert z["t"].tolist() == [k * config.world.ts for k in range(STEPS + 1)]
    assert z["x"].shape == z["v"].shape == (STEPS + 1, n, dim)
    assert z["d"].shape == z["dhat"].shape == (STEPS + 1, n, n)
    assert np.isfinite(z["x"]).all() and np.isfinite(z["v"]).all()
    assert np.isnan(z["d"][0]).all()  # nobody has seen anyone before step 0
    assert np.array_equal(z["x"][1:], z["x"][:-1] + config.world.ts * z["v"][:-1])
    assert z["role"].tolist() == [config.role(i) for i in range(n)]
    for name in ("r", "d0", "d_min", "d_max", "k_d"):
        assert z[name].tolist() == [getattr(a, name) for a in config.agents]
    return config


def honest_within_bounds(z: dict[str, np.ndarray], config: RunConfig) -> bool:
    """Every honest agent's remembered d_ij in its own [d_min, d_max] at every step."""
    h = z["role"] == "honest"
    lo, hi = z["d_min"][h][None, :, None], z["d_max"][h][None, :, None]
    d = z["d"][:, h, :]
    seen = ~np.isnan(d)
    return bool(
        np.all(
            (d[seen] >= np.broadcast_to(lo, d.shape)[seen])
            & (d[seen] <= np.broadcast_to(hi, d.shape)[seen])
        )
    )


@pytest.mark.parametrize("name", scenario.available())
def test_every_bundled_scenario_runs_and_exports(name: str, tmp_path: Path) -> None:
    z = export(tmp_path, "--scenario", name)
    config = check_export(z)
    assert config.name == name
    assert config == scenario.resolve(
        scenario.override(scenario.load(name), {"steps": STEPS})
    )  # the file, resolved, is the run
    if all(a.negotiate and a.bump for a in config.agents):
        assert honest_within_bounds(z, config)
    else:  # negotiation off: every d_ij stays its d0
        d0 = z["d0"][:, None]
        seen = ~np.isnan(z["d"][-1])
        assert np.array_equal(z["d"][-1][seen], np.broadcast_to(d0, seen.shape)[seen])


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_kind_runs_and_keeps_its_own_separation(kind: str, tmp_path: Path) -> None:
    z = export(tmp_path, "--adversaries", "2", "--adversary-kind", kind)
    config = check_export(z)
    assert z["role"].tolist() == ["honest"] * 5 + [kind] * 2
    b = kind_params(kind)
    assert isinstance(b, Kind) and b.name == kind
    assert config.adversary_params(6) == b.to_dict()
    for i in (5, 6):  # an adversary's d_ij is its schedule s(t) for every neighbour sensed
        for k in (1, STEPS // 2, STEPS):
            sensed, _ = sense(z["x"][k - 1], z["r"])  # at step k - 1, which set d[k]
            s = b.at((k - 1) * config.world.ts, config.seed, i)
            assert sensed[i].any() and np.all(z["d"][k, i][sensed[i]] == s), (kind, i, k)
    assert honest_within_bounds(z, config)  # the paper's guarantee holds for every kind


def test_every_kind_declares_what_it_needs() -> None:
    assert len(KINDS) >= 4
    colours = {color(k) for k in KINDS}
    assert len(colours) == len(KINDS) and HONEST_COLOR not in colours
    for name, cls in KINDS.items():
        assert cls.name == name and cls.__doc__
        b = cls()  # every parameter has a default
        b.validate()
        for f in b.to_dict():
            assert cls.__dataclass_fields__[f].metadata["unit"]  # documented with a unit
