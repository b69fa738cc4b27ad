"""The grid of a study: cells (adversary kind and count, the law's switches) times seeds.

Each (cell, seed) is a :class:`Task`: its resolved configuration and the key a results file
resumes by (a hash of that configuration).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace
from pathlib import Path

from protocol.config import ConfigError
from runconfig import scenario
from runconfig.kinds import KINDS
from runconfig.roles import assign
from runconfig.run import RunConfig

NONE_KIND = "none"  # the kind label of a cell without adversaries


@dataclass(frozen=True)
class Cell:
    """One grid cell: adversary kind and count, and the honest law's switches."""

    kind: str
    adversaries: int
    negotiate: bool
    bump: bool
    trust: bool = False  # the trust extension (agent/trust.py)

    @property
    def label(self) -> str:
        adv = "honest" if not self.adversaries else f"{self.adversaries} {self.kind}"
        tr = ", trust on" if self.trust else ""
        return f"{adv}, neg {onoff(self.negotiate)}, bump {onoff(self.bump)}{tr}"

    @property
    def slug(self) -> str:
        tr = "-trust" if self.trust else ""
        neg, bump = onoff(self.negotiate), onoff(self.bump)
        return f"{self.kind}{self.adversaries}-neg{neg}-bump{bump}{tr}"


@dataclass(frozen=True)
class Task:
    """One run of the grid: its cell, seed, resolved configuration and key."""

    cell: Cell
    seed: int
    config: RunConfig
    key: str
    record: str | None  # path stem of the kept recording, or None


def onoff(b: bool) -> str:
    return "on" if b else "off"


MAX_VALUES = 1_000_000  # values in one list: a grid of more would not finish


def parse_ints(text: str, what: str) -> list[int]:
    """``0-9``, ``0,2,5-7``: a sorted list of distinct non-negative integers (at most
    ``MAX_VALUES``, refused before a range is built)."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            lo, hi = part.split("-", 1) if "-" in part[1:] else (part, part)
            values = range(int(lo), int(hi) + 1)
        except ValueError:
            values = range(0)
        if not values:
            raise ConfigError(f"--{what}: cannot read {part!r} (use e.g. 0-9 or 0,2,5)")
        if len(values) <= MAX_VALUES:  # a range's length is known before it is built
            out.update(values)
        if len(values) > MAX_VALUES or len(out) > MAX_VALUES:
            raise ConfigError(
                f"--{what}: {text!r} has more than {MAX_VALUES:,} values, which no grid of "
                "runs would finish"
            )
    if not out or min(out) < 0:
        raise ConfigError(f"--{what}: expected non-negative integers, got {text!r}")
    return sorted(out)


def parse_switch(text: str, what: str) -> list[bool]:
    """``on``, ``off``, ``on,off``: the values of one of the law's switches."""
    vals = []
    for part in text.split(","):
        part = part.strip().lower()
        if part not in ("on", "off"):
            raise ConfigError(f"--{what}: expected on, off or on,off, got {text!r}")
        if (part == "on") not in vals:
            vals.append(part == "on")
    return vals


def parse_kinds(text: str) -> list[str]:
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ConfigError(f"--kinds: expected some of {', '.join(KINDS)}, got {text!r}")
    return list(dict.fromkeys(kinds))


def grid(
    kinds: list[str],
    counts: list[int],
    negotiate: list[bool],
    bump: list[bool],
    trust: list[bool] | None = None,
) -> list[Cell]:
    """Every cell, in table order; a count of 0 is one cell (kind ``none``) whatever the kinds."""
    cells: list[Cell] = []
    for tr in trust or [False]:
        for neg in negotiate:
            for b in bump:
                for c in counts:
                    for k in [NONE_KIND] if c == 0 else kinds:
                        cells.append(Cell(k, c, neg, b, tr))
    return list(dict.fromkeys(cells))


def config_key(config: RunConfig) -> str:
    """A short hash of the whole resolved configuration: the resume key of a run."""
    text = json.dumps(config.to_dict(), sort_keys=True, allow_nan=True)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def build_tasks(
    base: scenario.Scenario,
    cells: list[Cell],
    seeds: list[int],
    kind_params: dict[str, dict[str, float]],
    record_dir: Path | None = None,
) -> list[Task]:
    """Resolve every (cell, seed) into a run (validated; adversaries by runconfig.roles.assign)."""
    tasks = []
    for cell in cells:
        # every switch as the cell says, whatever the scenario file had (its trust = true or
        # its [adversaries] table would have run in the cells labelled off and 0)
        sw = {"negotiate": cell.negotiate, "bump": cell.bump, "trust": cell.trust}
        sc = scenario.override(base, sw)
        for seed in seeds:
            config = scenario.resolve(replace(sc, seed=seed))
            config = assign(config, cell.adversaries, cell.kind, kind_params.get(cell.kind))
            key = config_key(config)
            # the key's start names the configuration too: a grid of other --steps (or any
            # other flag) in the same --out records beside this one, not over it
            rec = str(record_dir / f"{cell.slug}-s{seed}-{key[:8]}") if record_dir else None
            tasks.append(Task(cell, seed, config, key, rec))
    return tasks
