"""The trust extension in a recording (``agent/trust.py``): every pair's w_ij as a series and
as a heatmap of pairs x time (the idea of paper Fig. 8, for trust), written by
:class:`recorder.rrd.RunRecorder` when the run has trust on.

==========================  ========================================================
entity                      content
==========================  ========================================================
``/agents/trust``           every agent's w_ij, one series per ordered pair of slots
``/trust/w``                heatmap of w_ij (pairs x time bins, mean per bin; NaN
                            where i did not sense j), updated with the error heatmap
``/state``                  gains ``trust`` (m * m, row-major; NaN where never seen)
==========================  ========================================================
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import rerun as rr  # (recorder/__init__.py sets its environment first)
import rerun.blueprint as rrb

from recorder.bins import pair_image

HEATMAP = "/trust/w"
SERIES = "/agents/trust"


def has_trust(config: Any) -> bool:
    """Whether any honest agent of the run has the trust extension on."""
    return any(a.trust for i, a in enumerate(config.agents) if config.role(i) == "honest")


def views() -> list[Any]:
    """The blueprint's trust views: the heatmap and the series."""
    return [
        rrb.TensorView(
            name="trust w_ij (pairs x time)",
            origin=HEATMAP,
            scalar_mapping=rrb.TensorScalarMapping(colormap="viridis"),
        ),
        rrb.TimeSeriesView(name="trust w_ij per agent", contents=[SERIES]),
    ]


class TrustTrack:
    """Accumulates w_ij per time bin (pairs of slots 0..slots-1) and sends the series."""

    def __init__(self, slots: int, steps: int, columns: int) -> None:
        self.slots = slots
        total = max(steps + 1, 1)
        self.bin = max(1, math.ceil(total / columns))
        nbins = math.ceil(total / self.bin)
        self.sum = np.full((nbins, slots, slots), 0.0)  # committed now (see rrd.py's heatmap)
        self.cnt = np.full((nbins, slots, slots), 0, dtype=np.int32)
        self.mask = ~np.eye(slots, dtype=bool)

    def dense(self, ids: np.ndarray, w: np.ndarray | None) -> np.ndarray:
        """(slots, slots) w of one row, NaN where unknown."""
        out = np.full((self.slots, self.slots), np.nan)
        if w is None:
            return out
        inside = ids < self.slots
        g = ids[inside]
        out[np.ix_(g, g)] = np.asarray(w, dtype=float)[np.ix_(inside, inside)]
        return out

    def accumulate(self, rows: list[Any]) -> None:
        """Add every row's w (where i senses j) to its time bin."""
        nb = self.sum.shape[0]
        for r in rows:
            if r.w is None:
                continue
            b = min(max(r.k, 0) // self.bin, nb - 1)
            inside = r.ids < self.slots
            ok = r.s & ~np.isnan(r.w) & inside[:, None] & inside[None, :]
            a, c = np.nonzero(ok)
            self.sum[b, r.ids[a], r.ids[c]] += r.w[a, c]
            self.cnt[b, r.ids[a], r.ids[c]] += 1

    def heatmap(self) -> np.ndarray:
        """(pairs x time bins) mean w_ij per bin over the pairs ever sensed, NaN elsewhere."""
        return pair_image(self.sum, self.cnt)[0]

    def log_heatmap(self, rec: rr.RecordingStream) -> None:
        img = self.heatmap()
        if img.size:
            rec.log(HEATMAP, rr.Tensor(img.astype(np.float32), dim_names=["pair", "time bin"]))

    def send(self, rec: rr.RecordingStream, rows: list[Any], index: list[Any]) -> None:
        """``/agents/trust``: every row's w over the pair slots."""
        ww = np.stack([self.dense(r.ids, r.w) for r in rows])[:, self.mask]
        rec.send_columns(
            SERIES,
            indexes=index,
            columns=rr.Scalars.columns(scalars=ww.ravel()).partition(
                np.full(len(rows), ww.shape[1])
            ),
        )
