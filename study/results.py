"""``results.csv``: one row per finished run of a study, appended as each run ends, so a study
resumes where it stopped (rows are keyed by a hash of the run's configuration).

A row read back is used only if it is one trials.py writes (every column, numbers that parse):
a row cut or edited by hand must not count its run done, nor reach the summary.  One study at
a time writes a folder (:func:`lock`): two would both run every run and interleave lines.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.config import ConfigError

KEY_COLS = ("key", "scenario", "kind", "adversaries", "negotiate", "bump", "trust", "seed", "steps")
# the runner of a row (study.runs.LABELS): the batch engine, the reference and real processes
# agree to ~1e-15 a step, which chaotic runs grow to whole metres, so one results.csv holds
# rows of one runner only (ResultsFile refuses another)
RUNNER_FLAGS = {
    "batch": "--engine batch",
    "reference": "--engine reference",
    "processes": "--processes",
}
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
COLUMNS = KEY_COLS + ("runner",) + METRIC_COLS
INT_COLS = ("adversaries", "seed", "steps")
SWITCH_COLS = ("negotiate", "bump", "trust")
LOCK_NAME = ".trials.lock"  # in the study's folder, see lock()


def row_problem(row: dict[Any, Any]) -> str | None:
    """Why ``row`` (as ``csv.DictReader`` reads it) is not a row trials.py writes, or None.

    The writer writes every column, integers for the counts, ``on``/``off`` for the switches
    and, for a metric, ``repr`` of a float (``inf`` included) or nothing for NaN."""
    if None in row:
        return "more fields than columns"
    missing = [c for c in COLUMNS if row.get(c) is None]
    if missing:
        return f"fields missing ({missing[0]} and after)"
    if not row["key"]:
        return "no key"
    for c in INT_COLS:
        try:
            int(row[c])
        except ValueError:
            return f"{c} {row[c]!r} is not an integer"
    for c in SWITCH_COLS:
        if row[c] not in ("on", "off"):
            return f"{c} {row[c]!r} is not on or off"
    if row["runner"] not in RUNNER_FLAGS:
        return f"runner {row['runner']!r} is not one of {', '.join(RUNNER_FLAGS)}"
    for c in METRIC_COLS:
        if row[c] != "":
            try:
                float(row[c])
            except ValueError:
                return f"{c} {row[c]!r} is not a number"
    return None


@dataclass
class Contents:
    """A results CSV as read: its header (None: no file, or an empty one), its valid rows,
    the (line, problem) of each other row, and whether its last line lacks its newline (a
    row cut while it was written: left out of the rows, whatever it holds)."""

    header: tuple[str, ...] | None = None
    rows: list[dict[str, str]] = field(default_factory=list)
    bad: list[tuple[int, str]] = field(default_factory=list)
    partial: bool = False
    whole_bytes: int = 0  # bytes up to the last newline


def read(path: Path) -> Contents:
    """Read ``path`` without changing it; :class:`ConfigError` (one line) if it is not a
    readable text file (a folder, binary, unreadable)."""
    if not path.exists():
        return Contents()
    if not path.is_file():
        raise ConfigError(f"{path}: not a file (trials.py keeps its results there)")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read it ({e.strerror})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(
            f"{path}: not a results file of trials.py (not UTF-8 text); give another --out"
        ) from None
    whole = data.rfind(b"\n") + 1
    got = Contents(partial=bool(data) and not data.endswith(b"\n"), whole_bytes=whole)
    # line by line: trials never writes a newline inside a field, and a whole-file reader
    # took a stray quote as the start of one field running to the end of the file (every
    # later row, new ones too, lost in it, and the file refused once it passed csv's limit)
    lines = text.split("\n")
    # the header from the first line even if it is the partial one (refused if it differs)
    head = _fields(lines[0]) if text else None
    if text and head is None:
        raise ConfigError(f"{path}: not a results file of trials.py (its first line is no CSV)")
    got.header = None if head is None else tuple(head)
    if got.header is not None:
        for num, line in enumerate(lines[1:-1], start=2):  # the complete lines after it
            if not line.strip("\r"):
                continue  # a blank line: no row (as csv.DictReader skips it)
            fields = _fields(line)
            if fields is None:
                got.bad.append((num, "not a line of CSV"))
                continue
            row: dict[Any, Any] = dict(zip(got.header, fields, strict=False))
            if len(fields) > len(got.header):
                row[None] = fields[len(got.header) :]  # as csv.DictReader's restkey
            problem = row_problem(row)
            if problem is None:
                got.rows.append(row)
            else:
                got.bad.append((num, problem))
    return got


def _fields(line: str) -> list[str] | None:
    """The fields of one line of CSV (its "\\r" left out); None if csv refuses it (a field
    longer than csv's limit)."""
    try:
        return next(csv.reader([line.rstrip("\r")]), [])
    except csv.Error:
        return None


def read_rows(path: Path) -> list[dict[str, str]]:
    """The valid rows of a results CSV (empty if it does not exist), in file order."""
    return read(path).rows


def fmt_cell(v: Any) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


@contextlib.contextmanager
def lock(out: Path) -> Iterator[None]:
    """Hold ``out``'s lock file (an exclusive ``flock``) for the block: two studies writing
    one results.csv would both run every run and could interleave their lines.  Refuses
    (:class:`ConfigError`) when another process holds it; the kernel lets it go when the
    holder ends, however it ends (the file itself stays: removing it would race)."""
    path = out / LOCK_NAME
    try:
        f = path.open("a")
    except OSError as e:
        raise ConfigError(f"{path}: cannot open the lock file ({e.strerror})") from None
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(
                f"another trials run is writing to {out}: wait for it to end, or give another --out"
            ) from None
        yield


class ResultsFile:
    """``results.csv``: one row per finished run, appended and flushed as each run ends.

    Opening it checks (before anything is written to it) that its header is this version's
    and that its rows are of ``runner`` (a label of :data:`RUNNER_FLAGS`); then a partial last
    line is cut off.  ``done`` holds the keys of its valid rows: a run whose row is invalid
    (``bad``: line and problem) runs again."""

    def __init__(self, path: Path, runner: str) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        got = read(path)
        if got.header is not None and got.header != COLUMNS:
            raise ConfigError(f"{path}: written by another version of trials.py (columns differ)")
        theirs = sorted({r["runner"] for r in got.rows} - {runner})
        if theirs:
            raise ConfigError(
                f"--out {path.parent} holds runs of {' and '.join(RUNNER_FLAGS[r] for r in theirs)}"
                f", this one is of {RUNNER_FLAGS[runner]} (the runners differ in the last bits, "
                f"and chaotic runs by metres): give {RUNNER_FLAGS[theirs[0]]}, or another --out"
            )
        self.bad = got.bad
        self.partial = got.partial
        if got.partial:
            # a study cut while it wrote a row (a crash, a full disk) leaves a last line
            # without its newline: the next row would be glued to it.  Cut it off (its run
            # runs again)
            with path.open("rb+") as f:
                f.truncate(got.whole_bytes)
        self.done = {r["key"] for r in got.rows}
        new = not path.is_file() or path.stat().st_size == 0
        self._f = path.open("a", newline="", encoding="utf-8")
        self._w = csv.DictWriter(self._f, fieldnames=COLUMNS)
        if new:
            self._w.writeheader()
            self._f.flush()

    def append(self, row: dict[str, Any]) -> None:
        self._w.writerow({k: fmt_cell(row[k]) for k in COLUMNS})
        self._f.flush()
        self.done.add(row["key"])

    def close(self) -> None:
        """Close the file; every row is already flushed, so an error here (the disk that
        failed an append fails its close again) loses nothing more and is not raised."""
        with contextlib.suppress(OSError):
            self._f.close()
