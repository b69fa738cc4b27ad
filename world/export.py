"""The export format (one ``.npz``), written by the in-process runner and by the review tool."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from runconfig.run import RunConfig

PER_AGENT = ("r", "d0", "d_min", "d_max", "k_d")


def export_arrays(
    config: RunConfig,
    t: np.ndarray,
    x: np.ndarray,
    v: np.ndarray,
    pins: np.ndarray,
    d: np.ndarray | None,
    dhat: np.ndarray | None,
    extra: dict[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """The arrays of the export: t, x, v, pins, d, dhat, per-agent parameters and config.

    ``d`` and ``dhat`` None (a large flock): left out; its sensed pairs come in ``extra``
    (``world.pairs.sparse_export``: ``pair_offsets``, ``pair_i``, ``pair_j``, ...)."""
    out: dict[str, np.ndarray] = {
        "t": np.asarray(t, dtype=float),
        "x": np.asarray(x, dtype=float),
        "v": np.asarray(v, dtype=float),
        "pins": np.asarray(pins, dtype=bool),
        "config": np.array(json.dumps(config.to_dict(), allow_nan=False)),
    }
    if d is not None and dhat is not None:
        out["d"] = np.asarray(d, dtype=float)
        out["dhat"] = np.asarray(dhat, dtype=float)
    for name in PER_AGENT:
        out[name] = np.array([getattr(a, name) for a in config.agents], dtype=float)
    out.update(extra or {})
    return out


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write the arrays to ``path`` (parents created); returns the path written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        np.savez_compressed(f, **arrays)
    return path
