"""The world's ``--trace``: every step's t, x, v and pins, streamed to disk as the run goes.

A run of hours keeps none of it in memory (issue 15: what grows with time goes to disk).  Each
step is appended, as raw bytes, to ``<trace>.part`` beside the trace; at the end the steps are
laid out in ``.npy`` files on disk (memory-mapped, in a temporary folder beside the trace) and
written into the ``.npz``, so the end costs no more memory than a step either.  The arrays
are those the world always wrote: ``t`` (steps,), ``x`` and ``v`` (steps, width, dim) with NaN
where an agent was not in the flock, ``pins`` (steps, width), and ``ids`` (width,): the id of
each column, every agent ever in the flock and at least 0..n-1 (the configuration's), in
ascending order.  Column i is agent i when no id of n or more joined; one agent with id 9,999
in a run of 7 adds one column, not 9,993 (an hour of it took 29 GB for x alone).

The part file describes itself (a header with n, dim and ts), and the ``.npz`` is written
beside the trace and moved into place: a trace that could not be written (a full disk, a
second Ctrl-C during the end, a world killed with -9) keeps its part file, and
``python -m world.trace <trace>.npz.part`` writes the ``.npz`` from it later (a step cut off
at the end of the file is left out).
"""

from __future__ import annotations

import os
import struct
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.parser import Parser

_MAGIC = b"disagree-trace-1"  # the part file's first bytes
_FILE = struct.Struct("<qqd")  # n (the configuration's agents), dim, ts
_HEAD = struct.Struct("<qqq")  # step k, agents in the flock, pinned agents


class TraceError(ValueError):
    """A part file that is not a trace's."""


def npz_path(path: str | Path) -> Path:
    """The file ``np.savez`` writes for ``path``: ``.npz`` is added when it is not there."""
    p = Path(path)
    return p if p.suffix == ".npz" else p.with_name(p.name + ".npz")


def part_path(path: str | Path) -> Path:
    """The part file a world streams the trace ``path`` to: ``<trace>.npz.part``."""
    p = npz_path(path)
    return p.with_name(p.name + ".part")


class TraceWriter:
    """Append one step at a time (:meth:`add`); :meth:`close` writes the ``.npz``."""

    def __init__(self, path: str | Path, n: int, dim: int, ts: float) -> None:
        self.path = npz_path(path)
        self.part = part_path(path)
        self.layout = _Layout(n, dim, ts, 0, set())  # what the part file holds, as it grows
        self._f = self.part.open("wb")
        self._f.write(_MAGIC + _FILE.pack(n, dim, ts))

    @property
    def steps(self) -> int:
        """The steps written so far."""
        return self.layout.steps

    def add(self, k: int, ids: list[int], x: np.ndarray, v: np.ndarray, pins: list[int]) -> None:
        """Step k: the flock's ids and their x, v (rows in the order of ids), the pinned ids."""
        f = self._f
        f.write(_HEAD.pack(k, len(ids), len(pins)))
        if ids:
            f.write(np.asarray(ids, dtype="<i8").tobytes())
            f.write(np.ascontiguousarray(x, dtype="<f8").tobytes())
            f.write(np.ascontiguousarray(v, dtype="<f8").tobytes())
            n = self.layout.n
            if ids[-1] >= n:  # ids ascend: only then is one beyond n
                self.layout.beyond.update(i for i in ids if i >= n)
        if pins:
            f.write(np.asarray(pins, dtype="<i8").tobytes())
        self.layout.steps += 1

    def close(self) -> Path:
        """Write the ``.npz`` from the steps on disk, then remove the part file; the path
        written.  When writing fails, the part file stays (:func:`convert` writes it later)."""
        self._f.close()
        return convert(self.part, self.path, self.layout)

    def discard(self) -> None:
        """The run failed: drop what was written."""
        self._f.close()
        self.part.unlink(missing_ok=True)


@dataclass
class _Layout:
    """What a part file holds: its header (n, dim, ts), its complete steps and the ids
    beyond n that were in the flock."""

    n: int
    dim: int
    ts: float
    steps: int
    beyond: set[int]

    @property
    def ids(self) -> np.ndarray:
        """The id of each column: 0..n-1, then every id beyond n seen, ascending."""
        return np.array([*range(self.n), *sorted(self.beyond)], dtype=np.int64)


def _records(f, dim: int):  # noqa: ANN001, ANN202 (a private generator over an open file)
    """(k, agents m, pins p, the step's bytes: m ids, m x rows, m v rows, p pinned ids) of
    every complete step from the file's position; a step cut off at the end is left out."""
    while True:
        head = f.read(_HEAD.size)
        if len(head) < _HEAD.size:
            return
        k, m, p = _HEAD.unpack(head)
        if m < 0 or p < 0 or m > 10**7 or p > 10**7:
            raise TraceError(f"{f.name}: a step with {m} agents and {p} pins: not a trace")
        body = f.read(8 * m * (1 + 2 * dim) + 8 * p)
        if len(body) < 8 * m * (1 + 2 * dim) + 8 * p:
            return  # cut off: the world stopped while writing it
        yield k, m, p, body


def _layout(part: Path) -> _Layout:
    """Read a part file's header, count its complete steps and the ids beyond n."""
    with part.open("rb") as f:
        if f.read(len(_MAGIC)) != _MAGIC:
            raise TraceError(f"{part}: not a trace's part file")
        raw = f.read(_FILE.size)
        if len(raw) < _FILE.size:
            raise TraceError(f"{part}: its header is cut off")
        n, dim, ts = _FILE.unpack(raw)
        if not 0 < dim <= 3 or n < 0:
            raise TraceError(f"{part}: not a trace's part file (n = {n}, dim = {dim})")
        steps, beyond = 0, set()
        for _, m, _, body in _records(f, dim):
            ids = np.frombuffer(body[: 8 * m], dtype="<i8")
            beyond.update(int(i) for i in ids[ids >= n])
            steps += 1
    return _Layout(n, dim, ts, steps, beyond)


def convert(
    part: str | Path, path: str | Path | None = None, layout: _Layout | None = None
) -> Path:
    """Write the ``.npz`` of a part file (``path``: the part's name without ``.part`` by
    default), then remove the part file; the path written.  The arrays are laid out in
    ``.npy`` files on disk (memory-mapped) in a folder beside the trace, and the ``.npz``
    written there too and moved into place, so that a failure leaves no half-written trace
    and the part file as it was."""
    part = Path(part)
    if path is None:
        if part.suffix != ".part":
            raise TraceError(f"{part}: a part file's name ends with .part")
        path = part.with_suffix("")
    path = npz_path(path)
    lay = _layout(part) if layout is None else layout
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".trace-") as tmp:
        out = Path(tmp) / "trace.npz"
        _write(part, out, lay, Path(tmp))
        os.replace(out, path)
    part.unlink(missing_ok=True)
    return path


def _write(part: Path, out: Path, lay: _Layout, tmp: Path) -> None:
    cols = lay.ids
    steps, width, dim = lay.steps, len(cols), lay.dim
    mm = np.lib.format.open_memmap
    x = mm(tmp / "x.npy", "w+", np.float64, (steps, width, dim))
    v = mm(tmp / "v.npy", "w+", np.float64, (steps, width, dim))
    pins = mm(tmp / "pins.npy", "w+", np.bool_, (steps, width))  # zeros, as a new file is
    t = mm(tmp / "t.npy", "w+", np.float64, (steps,))
    x[:] = np.nan
    v[:] = np.nan
    with part.open("rb") as f:
        f.seek(len(_MAGIC) + _FILE.size)
        for row, (k, m, p, body) in enumerate(_records(f, dim)):
            if row == steps:
                break
            t[row] = k * lay.ts
            if m:
                at = np.searchsorted(cols, np.frombuffer(body[: 8 * m], dtype="<i8"))
                xv = np.frombuffer(body[8 * m : 8 * m * (1 + 2 * dim)], dtype="<f8")
                x[row, at] = xv[: m * dim].reshape(m, dim)
                v[row, at] = xv[m * dim :].reshape(m, dim)
            if p:
                pin_ids = np.frombuffer(body[8 * m * (1 + 2 * dim) :], dtype="<i8")
                pins[row, np.searchsorted(cols, pin_ids)] = True
    np.savez(out, t=t, x=x, v=v, pins=pins, ids=cols)
    del x, v, pins, t  # the maps closed before their folder goes


def main(argv: list[str] | None = None) -> int:
    """``python -m world.trace PART``: write the trace a world could not (from its part)."""
    ap = Parser(
        prog="python -m world.trace",
        description="Write a --trace's .npz from the part file a world left (a full disk, a "
        "world killed during its run or its end).",
    )
    ap.add_argument("part", help="the part file: <trace>.npz.part")
    ap.add_argument("--out", help="the .npz to write (default: the part's name without .part)")
    args = ap.parse_args(argv)
    if not os.access(args.part, os.R_OK) or not Path(args.part).is_file():
        print(f"world.trace: {args.part}: no part file to read there", file=sys.stderr)
        return 2
    try:
        path = convert(args.part, args.out)
    except TraceError as e:  # not a part file: bad input
        print(f"world.trace: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the trace could not be written (a full disk): a failure
        print(f"world.trace: {e}", file=sys.stderr)
        return 1
    print(f"trace written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
