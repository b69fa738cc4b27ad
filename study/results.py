"""``results.csv``: one row per finished run of a study, appended as each run ends, so a study
resumes where it stopped (rows are keyed by a hash of the run's configuration)."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from protocol.config import ConfigError

KEY_COLS = ("key", "scenario", "kind", "adversaries", "negotiate", "bump", "trust", "seed", "steps")
METRIC_COLS = (
    "settled_time",
    "honest_viol",
    "honest_excursion",
    "paper_viol_end",
    "paper_viol_max",
    "honest_components",
    "honest_sep_error",
    "closest_adv",
    "centroid_end",
    "obstacle_min",  # issue 16 (world/envmetrics.py RUN_ENV_COLUMNS): NaN in open space
    "collisions_max",
    "track_mean",
    "honest_settled_time",
    "honest_speed_end",
    "false_distrust_end",
    "false_distrust_max",
    "distrust_time",
    "wall_s",
)
COLUMNS = KEY_COLS + METRIC_COLS


def read_rows(path: Path) -> list[dict[str, str]]:
    """Rows of a results CSV (empty if it does not exist)."""
    return _read(path)[1]


def _read(path: Path) -> tuple[tuple[str, ...] | None, list[dict[str, str]]]:
    """(column names, rows) of a results CSV: names None if it does not exist or is empty
    (a file of a header alone has its names and no row)."""
    if not path.is_file():
        return None, []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    return (None if reader.fieldnames is None else tuple(reader.fieldnames)), rows


def _drop_partial_row(path: Path) -> bool:
    """A study cut while it wrote a row (a crash, a full disk) leaves a last line without its
    newline: the next row would be glued to it, and its run's key counted done.  Cut it off
    (its run runs again); True when there was one."""
    if not path.is_file():
        return False
    with path.open("rb+") as f:
        data = f.read()
        if not data or data.endswith(b"\n"):
            return False
        f.truncate(data.rfind(b"\n") + 1)
    return True


def fmt_cell(v: Any) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


class ResultsFile:
    """``results.csv``: one row per finished run, appended and flushed as each run ends."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = _drop_partial_row(path)
        header, rows = _read(path)  # the header, even of a file that holds no row yet
        if header is not None and header != COLUMNS:
            raise ConfigError(f"{path}: written by another version of trials.py (columns differ)")
        self.done = {r["key"] for r in rows}
        new = not path.is_file() or path.stat().st_size == 0
        self._f = path.open("a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=COLUMNS)
        if new:
            self._w.writeheader()
            self._f.flush()

    def append(self, row: dict[str, Any]) -> None:
        self._w.writerow({k: fmt_cell(row[k]) for k in COLUMNS})
        self._f.flush()
        self.done.add(row["key"])

    def close(self) -> None:
        self._f.close()
