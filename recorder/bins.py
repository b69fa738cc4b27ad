"""Per-pair heatmaps accumulated in time bins (paper Fig. 8's layout), shared by the recorder's
separation-error heatmap (``recorder/rrd.py``) and the trust heatmap (``recorder/trust_rrd.py``).
"""

from __future__ import annotations

import numpy as np


def pair_image(sums: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image, i, j) from (bins, n, n) sums and counts: one row per ordered pair (i, j) ever
    counted, ordered by the bin it was first counted in, then i, then j; each cell the mean
    of its bin (NaN where the pair has no count in that bin)."""
    seen = counts > 0
    ever = seen.any(axis=0)
    ii, jj = np.nonzero(ever)
    first = np.argmax(seen[:, ii, jj], axis=0)
    order = np.lexsort((jj, ii, first))
    ii, jj = ii[order], jj[order]
    cnt = counts[:, ii, jj].T
    with np.errstate(invalid="ignore", divide="ignore"):
        img = sums[:, ii, jj].T / cnt
    img[cnt == 0] = np.nan
    return img, ii, jj
