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
"""

from __future__ import annotations

import struct
import tempfile
from pathlib import Path

import numpy as np

_HEAD = struct.Struct("<qqq")  # step k, agents in the flock, pinned agents


def npz_path(path: str | Path) -> Path:
    """The file ``np.savez`` writes for ``path``: ``.npz`` is added when it is not there."""
    p = Path(path)
    return p if p.suffix == ".npz" else p.with_name(p.name + ".npz")


class TraceWriter:
    """Append one step at a time (:meth:`add`); :meth:`close` writes the ``.npz``."""

    def __init__(self, path: str | Path, n: int, dim: int, ts: float) -> None:
        self.path = npz_path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self.dim, self.ts = dim, ts
        self.n = n
        self.beyond: set[int] = set()  # ids >= n that were in the flock
        self.steps = 0
        self._f = self.part.open("wb")

    def add(self, k: int, ids: list[int], x: np.ndarray, v: np.ndarray, pins: list[int]) -> None:
        """Step k: the flock's ids and their x, v (rows in the order of ids), the pinned ids."""
        f = self._f
        f.write(_HEAD.pack(k, len(ids), len(pins)))
        if ids:
            f.write(np.asarray(ids, dtype="<i8").tobytes())
            f.write(np.ascontiguousarray(x, dtype="<f8").tobytes())
            f.write(np.ascontiguousarray(v, dtype="<f8").tobytes())
            if ids[-1] >= self.n:  # ids ascend: only then is one beyond n
                self.beyond.update(i for i in ids if i >= self.n)
        if pins:
            f.write(np.asarray(pins, dtype="<i8").tobytes())
        self.steps += 1

    def close(self) -> Path:
        """Write the ``.npz`` from the steps on disk, remove the part file; the path written."""
        self._f.close()
        try:
            with tempfile.TemporaryDirectory(dir=self.path.parent, prefix=".trace-") as tmp:
                self._write(Path(tmp))
        finally:
            self.part.unlink(missing_ok=True)
        return self.path

    def discard(self) -> None:
        """The run failed: drop what was written."""
        self._f.close()
        self.part.unlink(missing_ok=True)

    @property
    def ids(self) -> np.ndarray:
        """The id of each column: 0..n-1, then every id beyond n seen, ascending."""
        return np.array([*range(self.n), *sorted(self.beyond)], dtype=np.int64)

    def _write(self, tmp: Path) -> None:
        cols = self.ids
        steps, width, dim = self.steps, len(cols), self.dim
        mm = np.lib.format.open_memmap
        x = mm(tmp / "x.npy", "w+", np.float64, (steps, width, dim))
        v = mm(tmp / "v.npy", "w+", np.float64, (steps, width, dim))
        pins = mm(tmp / "pins.npy", "w+", np.bool_, (steps, width))  # zeros, as a new file is
        t = mm(tmp / "t.npy", "w+", np.float64, (steps,))
        x[:] = np.nan
        v[:] = np.nan
        with self.part.open("rb") as f:
            for row in range(steps):
                k, m, p = _HEAD.unpack(f.read(_HEAD.size))
                t[row] = k * self.ts
                if m:
                    at = np.searchsorted(cols, np.frombuffer(f.read(8 * m), dtype="<i8"))
                    x[row, at] = np.frombuffer(f.read(8 * m * dim), dtype="<f8").reshape(m, dim)
                    v[row, at] = np.frombuffer(f.read(8 * m * dim), dtype="<f8").reshape(m, dim)
                if p:
                    pins[row, np.searchsorted(cols, np.frombuffer(f.read(8 * p), dtype="<i8"))] = (
                        True
                    )
        np.savez(self.path, t=t, x=x, v=v, pins=pins, ids=cols)
        del x, v, pins, t  # the maps closed before their folder goes
