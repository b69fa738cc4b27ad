"""Read a recording written by :class:`recorder.rrd.RunRecorder` back through the Rerun SDK.

:func:`load` returns a :class:`Recording`: the run's configuration (from the recording's
properties), the exact float64 state of every recorded step (from ``/state``) and the metrics
(from ``/metrics/*``).  It uses the SDK's chunk reader (``rerun.chunk.RrdReader``), the reading
API of rerun-sdk 0.41 (the older ``rr.dataframe`` module is gone, and the catalog/DataFusion
reader needs the extra ``datafusion`` package).

A file cut short (a recorder killed with kill -9, a copy interrupted) makes the SDK refuse the
whole file ("Message payload ... exceeds file size").  :func:`load` then reads the longest
prefix made of complete frames (found by walking the RRD frame headers: a 12-byte stream
header, then frames of ``kind: u64, length: u64, payload``), so the data up to the recorder's
last flush still loads; :attr:`Recording.truncated` says so.  A clean close ends with the
``closed`` property (and, for runs with Rerun's footer, the end-of-stream frame).
"""

from __future__ import annotations

import json
import math
import struct
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rerun.chunk import RrdReader  # (recorder/__init__.py sets Rerun's environment first)

from protocol.config import ConfigError
from recorder.rrd import CLOSED
from runconfig.outputs import available_bytes
from runconfig.run import RunConfig
from world.metrics import METRIC_NAMES
from world.pairs import SensedPairs

CLOSED_ENTITY = f"/__properties/{CLOSED}"

STREAM_HEADER = 12  # "RRF2", version, options
FRAME_HEADER = 16  # kind: u64, payload length: u64 (little endian)


class RecordingError(Exception):
    """The file is not a readable recording of a run; the message names the problem."""


@dataclass
class Recording:
    """A run as read back from its recording, steps in ascending k.

    ``x``, ``v`` (K, N, dim), ``pins`` (K, N), ``d``, ``dhat`` (K, N, N) are indexed by agent id
    (N = max(n, largest id + 1)); NaN (False for pins) where an agent was not live.  A large
    flock recorded sparse (``world.pairs``) has ``d`` and ``dhat`` None and ``pairs``, one
    :class:`world.pairs.SensedPairs` per step (D left NaN: it follows from x).
    """

    path: Path
    run_id: str
    config: RunConfig
    properties: dict[str, Any]
    k: np.ndarray
    t: np.ndarray
    ids: list[np.ndarray]
    x: np.ndarray
    v: np.ndarray
    pins: np.ndarray
    d: np.ndarray | None
    dhat: np.ndarray | None
    metrics: np.ndarray  # (K, len(METRIC_NAMES)), NaN where not recorded
    truncated: bool = False  # not closed cleanly: no end-of-stream frame, no ``closed`` property
    complete_bytes: int = 0
    file_bytes: int = 0
    agent_params: dict[str, list[Any]] = field(default_factory=dict)
    pairs: list[SensedPairs] | None = None  # a large flock's sensed pairs, per step
    trust: np.ndarray | None = None  # (K, N, N) w_ij of the trust extension; None: not recorded

    @property
    def steps(self) -> int:
        """Number of recorded steps (rows k = 0..K-1 when complete)."""
        return len(self.k)

    @property
    def n(self) -> int:
        return self.x.shape[1]

    @property
    def roles(self) -> list[str]:
        """Per agent slot: ``honest`` or an adversary kind; honest beyond the configuration's
        n, as the world makes an agent that joins with such an id (docs/model.md)."""
        return [self.config.role(i) if i < self.config.n else "honest" for i in range(self.n)]

    def metric(self, name: str) -> np.ndarray:
        return self.metrics[:, METRIC_NAMES.index(name)]


def load(path: str | Path) -> Recording:
    """Read the recording at ``path``; raises :class:`RecordingError` naming the problem."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if not path.is_file():
        raise RecordingError(f"{path}: not a file")
    size = path.stat().st_size
    try:
        with path.open("rb") as f:
            head = f.read(4)
    except OSError as e:  # unreadable (permissions)
        raise RecordingError(f"{path}: cannot read it ({e.strerror})") from None
    if size == 0:
        raise RecordingError(f"{path}: empty file")
    if head != b"RRF2":
        raise RecordingError(f"{path}: not a Rerun recording (no RRF2 header)")
    complete, clean = _scan(path)
    try:
        chunks = _read_chunks(path)
    except RuntimeError as e:
        if complete >= size:
            raise RecordingError(f"{path}: unreadable recording: {_short(e)}") from None
        if complete <= STREAM_HEADER:
            raise RecordingError(
                f"{path}: truncated ({size} bytes) before its first complete frame"
            ) from None
        with tempfile.TemporaryDirectory() as tmp:
            cut = Path(tmp) / "prefix.rrd"
            with path.open("rb") as src, cut.open("wb") as dst:
                dst.write(src.read(complete))
            try:
                chunks = _read_chunks(cut)
            except RuntimeError as e2:
                raise RecordingError(
                    f"{path}: truncated at byte {size} and unreadable: {_short(e2)}"
                ) from None
    closed = any(ent == CLOSED_ENTITY for ent, _ in chunks)
    try:
        rec = _assemble(path, chunks)
    except RecordingError as e:
        if not (clean or closed):  # (a file closed cleanly with no step is not cut)
            raise RecordingError(
                f"{e} (the file is truncated: cut before the first flush)"
            ) from None
        raise
    # a clean close ends with Rerun's end-of-stream frame (and its footer), or, for a file
    # written without a footer (recorder.rrd.FOOTER_MAX_STEPS), with the ``closed`` property
    rec.truncated = not (clean or closed)
    rec.complete_bytes = complete
    rec.file_bytes = size
    return rec


def complete_prefix(path: str | Path) -> int:
    """Length in bytes of the longest prefix of ``path`` made of complete RRD frames."""
    return _scan(Path(path))[0]


def _scan(path: Path) -> tuple[int, bool]:
    """(bytes of complete frames, whether the stream ends with its end-of-stream frame)."""
    data = path.read_bytes()
    if len(data) < STREAM_HEADER or data[:4] != b"RRF2":
        return 0, False
    off = STREAM_HEADER
    while off + FRAME_HEADER <= len(data):
        kind, length = struct.unpack_from("<QQ", data, off)
        end = off + FRAME_HEADER + length
        if end > len(data):
            break
        off = end
        if kind == 0:  # end of stream; the footer follows
            return len(data), True
    return off, False


def _short(e: Exception) -> str:
    return str(e).splitlines()[0] if str(e) else type(e).__name__


def _read_chunks(path: Path) -> list[tuple[str, Any]]:
    """(entity path, record batch) of every chunk of the first recording store."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "RRD file has no footer" for a killed recorder
        reader = RrdReader(path)
        if not reader.recordings():
            raise RecordingError(f"{path}: contains no recording")
        return [(ch.entity_path, ch.to_record_batch()) for ch in reader.stream()]


def _column_rows(batch: Any, name: str) -> list[tuple[int, Any]] | None:
    """(step, values) for every row of ``batch`` where component ``name`` is set."""
    if name not in batch.schema.names or "step" not in batch.schema.names:
        return None
    steps = batch.column("step").to_numpy(zero_copy_only=False)
    col = batch.column(name)
    offsets = col.offsets.to_numpy()
    values = col.values
    valid = col.is_valid().to_numpy(zero_copy_only=False)
    flat = values.to_numpy(zero_copy_only=False)
    return [
        (int(steps[r]), flat[offsets[r] : offsets[r + 1]]) for r in range(len(steps)) if valid[r]
    ]


def _static_values(batches: list[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for b in batches:
        for name in b.schema.names:
            if name.startswith("rerun."):
                continue
            val = b.column(name)[0].as_py()
            if val is not None:
                out[name] = val
    return out


def _assemble(path: Path, chunks: list[tuple[str, Any]]) -> Recording:
    by_entity: dict[str, list[Any]] = {}
    for ent, batch in chunks:
        by_entity.setdefault(ent, []).append(batch)
    scalar, config = _run_properties(path, by_entity)
    ks, ids, arrays = _state(path, config, by_entity.get("/state", []))
    k_arr = np.asarray(ks, dtype=np.int64)
    # k ts exactly, as the runner computes it (the recording's ``time`` timeline is in whole
    # nanoseconds, so 205 x 0.02 s would read back as 4.0999999990000005)
    t = k_arr * config.world.ts
    return Recording(
        path=path,
        run_id=str(scalar.get("run_id", "")),
        config=config,
        properties=scalar,
        k=k_arr,
        t=t,
        ids=ids,
        **arrays,
        metrics=_metrics(ks, by_entity),
        agent_params=_static_values(by_entity.get("/__properties/agents", [])),
    )


def _run_properties(
    path: Path, by_entity: dict[str, list[Any]]
) -> tuple[dict[str, Any], RunConfig]:
    """The run's properties (one value each) and its configuration."""
    props = _static_values(by_entity.get("/__properties/run", []))
    if "config" not in props:
        raise RecordingError(
            f"{path}: not a recording of this project (no run configuration in its properties)"
        )
    scalar = {k: v[0] if isinstance(v, list) and len(v) == 1 else v for k, v in props.items()}
    try:
        config = RunConfig.from_dict(json.loads(scalar["config"]))
    except (json.JSONDecodeError, ConfigError, TypeError, ValueError, AttributeError) as e:
        raise RecordingError(f"{path}: its run configuration does not parse: {e}") from None
    return scalar, config


def _check_room(path: Path, steps: int, slots: int, arrays: int) -> None:
    """Refuse, in one line, (steps, slots, slots) memory arrays that cannot fit: an agent
    that joined with id 1,500 makes 1,501 slots, and numpy's fill would meet the kernel's
    out-of-memory killer rather than raise."""
    need = 8.0 * steps * slots * slots * arrays
    avail = available_bytes()
    if avail is None:
        return
    if need > 0.8 * avail:
        raise RecordingError(
            f"{path}: its d_ij and dhat_ji as (steps, ids, ids) arrays would take "
            f"{need / 2**30:.1f} GiB ({steps} steps, ids up to {slots - 1}), and "
            f"{avail / 2**30:.1f} GiB are free: review it on a larger machine"
        )


def _state(
    path: Path, config: RunConfig, batches: list[Any]
) -> tuple[list[int], list[np.ndarray], dict[str, np.ndarray]]:
    """(steps, live ids per step, the arrays x, v, pins, d, dhat by agent id) of ``/state``."""
    state: dict[str, dict[int, np.ndarray]] = {}
    for batch in batches:
        for name in ("ids", "pins", "x", "v", "d", "dhat", "trust", "pair_i", "pair_j"):
            rows = _column_rows(batch, name)
            if rows:
                state.setdefault(name, {}).update(rows)
    if not state.get("ids"):
        raise RecordingError(f"{path}: the recording has no steps")
    ks = sorted(k for k in state["ids"] if all(k in state.get(c, {}) for c in ("x", "v", "pins")))
    if not ks:
        raise RecordingError(f"{path}: the recording has no complete step")
    dim = config.dim
    ids = [np.asarray(state["ids"][k], dtype=np.int64) for k in ks]
    nmax = max([config.n] + [int(i.max()) + 1 for i in ids if i.size])
    K = len(ks)
    x = np.full((K, nmax, dim), math.nan)
    v = np.full((K, nmax, dim), math.nan)
    pins = np.zeros((K, nmax), dtype=bool)
    if state.get("pair_i"):  # a large flock, recorded sparse (world.pairs): no (N, N) array
        pairs = []
        for a, (k, g) in enumerate(zip(ks, ids, strict=True)):
            m = len(g)
            x[a, g] = np.asarray(state["x"][k], dtype=float).reshape(m, dim)
            v[a, g] = np.asarray(state["v"][k], dtype=float).reshape(m, dim)
            pins[a, g] = np.asarray(state["pins"][k], dtype=bool)
            pi, pj = state["pair_i"].get(k, ()), state["pair_j"].get(k, ())
            pd, ph = state.get("d", {}).get(k, ()), state.get("dhat", {}).get(k, ())
            pw = state.get("trust", {}).get(k)  # the trust extension's w_ij, per pair
            pairs.append(SensedPairs.of(pi, pj, pd, ph, pw))
        arrays = {"x": x, "v": v, "pins": pins, "d": None, "dhat": None, "pairs": pairs}
        return ks, ids, {**arrays, "trust": None}  # a large flock's trust is in its pairs (w)
    _check_room(path, K, nmax, 3 if state.get("trust") else 2)
    d = np.full((K, nmax, nmax), math.nan)
    dhat = np.full((K, nmax, nmax), math.nan)
    trust = np.full((K, nmax, nmax), math.nan) if state.get("trust") else None
    for a, (k, g) in enumerate(zip(ks, ids, strict=True)):
        m = len(g)
        x[a, g] = np.asarray(state["x"][k], dtype=float).reshape(m, dim)
        v[a, g] = np.asarray(state["v"][k], dtype=float).reshape(m, dim)
        pins[a, g] = np.asarray(state["pins"][k], dtype=bool)
        if k in state.get("d", {}):
            d[a][np.ix_(g, g)] = np.asarray(state["d"][k], dtype=float).reshape(m, m)
        if k in state.get("dhat", {}):
            dhat[a][np.ix_(g, g)] = np.asarray(state["dhat"][k], dtype=float).reshape(m, m)
        if trust is not None and k in state["trust"]:
            trust[a][np.ix_(g, g)] = np.asarray(state["trust"][k], dtype=float).reshape(m, m)
    return ks, ids, {"x": x, "v": v, "pins": pins, "d": d, "dhat": dhat, "trust": trust}


def _metrics(ks: list[int], by_entity: dict[str, list[Any]]) -> np.ndarray:
    """(len(ks), len(METRIC_NAMES)) of ``/metrics/*``, NaN where not recorded."""
    metrics = np.full((len(ks), len(METRIC_NAMES)), math.nan)
    pos = {k: a for a, k in enumerate(ks)}
    for c, name in enumerate(METRIC_NAMES):
        for batch in by_entity.get(f"/metrics/{name}", []):
            for k, vals in _column_rows(batch, "Scalars:scalars") or []:
                if k in pos and len(vals):
                    metrics[pos[k], c] = float(vals[0])
    return metrics
