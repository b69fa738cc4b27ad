"""Per-pair data of one step, sparse: the sensed pairs of a large flock, for the recording,
the export and the review (no (n, n) array).

Up to ``DENSE_PAIRS_MAX_N`` agents the recording and the export keep every step's d and dhat
as (n, n) arrays; above it they keep only the sensed pairs (j in N_i) with their d_ij,
dhat_ji and D_ij (``docs/model.md``, "Large flocks"), and a step is recorded only every
``record_every`` steps (:func:`default_record_every`).  Pure: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DENSE_PAIRS_MAX_N = 256  # agents up to which d, dhat are (n, n) per recorded step; else sparse
RECORD_AGENTS_PER_STEP = 1_000  # default: record every ceil(n / this)-th step (bounded size)
ERROR_BINS = 40  # the large flock's separation-error histogram: bins of |e_ij| ...
ERROR_BIN_WIDTH = 0.05  # m per bin (the last bin holds everything above)


def sparse(n: int) -> bool:
    """True when a flock of n keeps per-pair data sparse (:class:`SensedPairs`)."""
    return n > DENSE_PAIRS_MAX_N


def default_record_every(n: int) -> int:
    """The default K of ``--record-every``: 1 up to 1,000 agents, then ceil(n / 1,000), so a
    recorded second of flight costs about the same at any n (10 at n = 10,000)."""
    return max(1, math.ceil(n / RECORD_AGENTS_PER_STEP))


def recorded(k: int, steps: int, every: int) -> bool:
    """Whether step k of a run of ``steps`` steps is recorded: every ``every``-th step from 0,
    and always the last one (the final state)."""
    return k % every == 0 or k == steps


_NONE, _NO = np.zeros(0), np.zeros(0, dtype=bool)


@dataclass
class SensedPairs:
    """The sensed pairs (i, j), j in N_i, of one flock at the start of a step, sorted by
    (i, j), local ids: D_ij, agent i's d_ij and dhat_ji (NaN when i has not seen j before
    this step), and whether j senses i too (an edge, model step 2); with the trust extension,
    agent i's w_ij (NaN where i has not seen j, or has no trust)."""

    i: np.ndarray  # (P,) int64
    j: np.ndarray  # (P,) int64
    dist: np.ndarray  # (P,) D_ij
    d: np.ndarray  # (P,) d_ij
    dhat: np.ndarray  # (P,) dhat_ji
    edge: np.ndarray  # (P,) bool
    w: np.ndarray | None = None  # (P,) w_ij of the trust extension; None without it

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(i, j) of every edge {i, j} once, i < j."""
        e = self.edge & (self.i < self.j)
        return self.i[e], self.j[e]

    def error(self) -> np.ndarray:
        """|e_ij| = |dhat_ji - d_ij| of the pairs i remembers (paper Fig. 8)."""
        e = np.abs(self.dhat - self.d)
        return e[~np.isnan(e)]

    def compact(self) -> SensedPairs:
        """What the export keeps (``sparse_export``): ids as int32, d and dhat; D and the edges
        dropped (empty), 24 bytes a pair instead of 41."""
        return SensedPairs(
            self.i.astype(np.int32), self.j.astype(np.int32), _NONE, self.d, self.dhat, _NO, self.w
        )

    @classmethod
    def of(
        cls,
        i: np.ndarray,
        j: np.ndarray,
        d: np.ndarray,
        dhat: np.ndarray,
        w: np.ndarray | None = None,
    ) -> SensedPairs:
        """From recorded (i, j, d, dhat[, w]) alone: the edges are the pairs listed both ways;
        D is left NaN (the reader recomputes it from x when it needs it)."""
        i, j = np.asarray(i, dtype=np.int64), np.asarray(j, dtype=np.int64)
        n = int(max(i.max(initial=-1), j.max(initial=-1))) + 1
        keys = i * n + j
        edge = np.isin(j * n + i, keys)
        nan = np.full(i.size, math.nan)
        w = None if w is None else np.asarray(w, float)
        return cls(i, j, nan, np.asarray(d, float), np.asarray(dhat, float), edge, w)


def error_histogram(pairs: SensedPairs) -> np.ndarray:
    """(ERROR_BINS,) counts of |e_ij| in bins of ERROR_BIN_WIDTH m from 0; the last bin takes
    everything above (the large flock's stand-in for the per-pair heatmap)."""
    b = np.minimum((pairs.error() / ERROR_BIN_WIDTH).astype(np.int64), ERROR_BINS - 1)
    return np.bincount(b, minlength=ERROR_BINS)


def sparse_export(steps: list[SensedPairs]) -> dict[str, np.ndarray]:
    """The export's per-pair arrays of a large flock: ``pair_offsets`` (K+1,) and, for the
    exported steps concatenated, ``pair_i``, ``pair_j`` (int32), ``pair_d``, ``pair_dhat``,
    and with the trust extension ``pair_w``: row a's pairs are
    ``pair_offsets[a]:pair_offsets[a + 1]``."""
    lens = [p.i.size for p in steps]
    cat = np.concatenate
    empty = np.zeros(0)
    out = {
        "pair_offsets": np.concatenate([[0], np.cumsum(lens)]).astype(np.int64),
        "pair_i": cat([p.i for p in steps] or [empty]).astype(np.int32),
        "pair_j": cat([p.j for p in steps] or [empty]).astype(np.int32),
        "pair_d": cat([p.d for p in steps] or [empty]).astype(float),
        "pair_dhat": cat([p.dhat for p in steps] or [empty]).astype(float),
    }
    if any(p.w is not None for p in steps):
        out["pair_w"] = cat([pair_trust(p) for p in steps]).astype(float)
    return out


def pair_trust(pairs: SensedPairs) -> np.ndarray:
    """(P,) w_ij of the pairs, NaN throughout when they carry none."""
    return pairs.w if pairs.w is not None else np.full(pairs.i.size, math.nan)
