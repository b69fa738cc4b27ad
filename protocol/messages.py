"""Message schemas of the wire: msgpack maps with a schema version, plain lists for vectors.

Every message is a map with ``"v"`` (schema version, :data:`VERSION`) and ``"type"``.  Decoding
validates everything a receiver relies on (types, version, ids, steps, finite numbers, sizes)
and raises :class:`ProtocolError` with a reason; receivers count and log those, once per
sender (:class:`RejectLog`), and go on.  ``docs/protocol.md`` documents every field.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Sequence
from typing import Any

import msgpack

VERSION = 3  # 3: the beacon carries obstacles (beta-agents) and the moving reference, the join
# reply the trust extension's parameters, telemetry an optional ``w`` (trust w_ij per
# neighbour) (docs/protocol.md, 3); 2: the join reply carries the agent's parameters
MAX_AGENTS = 10_000  # ids are 0 <= id < MAX_AGENTS; a message never lists more neighbours
MAX_STEP = 1 << 40  # steps beyond this are refused as nonsense
MAX_BYTES = 4 << 20  # a larger payload is refused before decoding
# commands and joins are a few dozen bytes: 4 MiB of one-byte empty maps decodes into ~290 MiB
# of objects in 0.4 s, which would hold up the world's callbacks; these are refused above this
SMALL_BYTES = 4096
# no world steps faster than this many steps per second: a receiver refuses a step further
# ahead of the last real one it saw than this rate allows (plus a second), so a single forged
# far-future step cannot make it wait for, or ignore, everything after
MAX_STEP_RATE = 20_000.0

_isfinite = math.isfinite


class ProtocolError(ValueError):
    """A received message is malformed; the message says why."""


# one msgpack Packer per thread, reused: ``msgpack.packb`` builds a new one for every message
# (a third of a beacon's encoding time); a Packer resets its buffer after a failed pack too
_packers = threading.local()


def _pack() -> Any:
    """This thread's Packer's ``pack``."""
    try:
        return _packers.pack
    except AttributeError:
        pack = _packers.pack = msgpack.Packer(use_bin_type=True).pack
        return pack


def encode(msg: dict[str, Any]) -> bytes:
    """msgpack bytes of ``msg`` (which must already carry ``v`` and ``type``)."""
    return _pack()(msg)


def unpack(
    payload: bytes, expected_type: str | Sequence[str], max_bytes: int = MAX_BYTES
) -> dict[str, Any]:
    """Decode msgpack bytes into a map and check ``v`` and ``type``; no other check.  A
    payload over ``max_bytes`` is refused before it is decoded."""
    if len(payload) > max_bytes:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {max_bytes}")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several types for garbage
        raise ProtocolError(f"not msgpack: {type(e).__name__}") from None
    if not isinstance(msg, dict):
        raise ProtocolError(f"expected a map, got {type(msg).__name__}")
    v = msg.get("v")
    if v != VERSION or type(v) is not int:  # 3.0 is not 3 (docs/protocol.md: integers)
        raise ProtocolError(
            f"schema version {v!r}, expected {VERSION} (the sender speaks another version of "
            "docs/protocol.md)"
        )
    t = msg.get("type")
    types = (expected_type,) if isinstance(expected_type, str) else tuple(expected_type)
    if t not in types:
        raise ProtocolError(f"type {t!r}, expected {' or '.join(types)}")
    return msg


# -- field checks ---------------------------------------------------------------------------


def _int(msg: dict[str, Any], name: str, lo: int, hi: int) -> int:
    val = msg.get(name)
    if type(val) is not int:
        raise ProtocolError(f"{name} must be an integer, got {type(val).__name__}")
    if not lo <= val < hi:
        raise ProtocolError(f"{name} = {val} out of range [{lo}, {hi})")
    return val


def _num(val: Any, name: str) -> float:
    if type(val) is float or (type(val) is int):
        if _isfinite(val):
            return float(val)
        raise ProtocolError(f"{name} is not finite")
    raise ProtocolError(f"{name} must be a number, got {type(val).__name__}")


def vector(val: Any, name: str, dim: int) -> list[float]:
    """A list of ``dim`` finite numbers."""
    if type(val) is not list or len(val) != dim:
        raise ProtocolError(f"{name} must be a list of {dim} numbers")
    out = []
    for c in val:
        if type(c) is not float:
            if type(c) is not int:
                raise ProtocolError(f"{name} must contain numbers")
            c = float(c)
        if not _isfinite(c):
            raise ProtocolError(f"{name} is not finite")
        out.append(c)
    return out


def _vectors(val: Any, name: str, count: int, dim: int) -> list[list[float]]:
    if type(val) is not list or len(val) != count:
        raise ProtocolError(f"{name} must be a list of {count} vectors")
    if _plain_rows(val, dim):
        return val  # what the calls below would build: the same floats, in new lists
    return [vector(r, name, dim) for r in val]


def _plain_rows(rows: Sequence[Any], dim: int) -> bool:
    """The common case of :func:`_vectors` (and of a beacon's vectors) in one pass with no
    call per number: every row a list of ``dim`` finite floats.  False leaves the checks row
    by row to convert ints or to say what is wrong."""
    for row in rows:
        if type(row) is not list or len(row) != dim:
            return False
        for c in row:
            if type(c) is not float or c - c != 0.0:  # inf - inf and nan - nan are nan
                return False
    return True


def _ids(val: Any, name: str) -> list[int]:
    if type(val) is not list or len(val) > MAX_AGENTS:
        raise ProtocolError(f"{name} must be a list of at most {MAX_AGENTS} ids")
    prev = -1
    for j in val:
        if type(j) is not int or not 0 <= j < MAX_AGENTS:
            raise ProtocolError(f"{name} must contain ids in [0, {MAX_AGENTS})")
        if j <= prev:
            raise ProtocolError(f"{name} must be strictly ascending")
        prev = j
    return val


def _nums(val: Any, name: str, count: int) -> list[float]:
    if type(val) is not list or len(val) != count:
        raise ProtocolError(f"{name} must be a list of {count} numbers")
    for c in val:  # the common case in one pass: every one a finite float, kept as it is
        if type(c) is not float or c - c != 0.0:  # inf - inf and nan - nan are nan
            return [_num(c, name) for c in val]  # ints become floats, or say what is wrong
    return val


def _bool(msg: dict[str, Any], name: str) -> bool:
    val = msg.get(name)
    if type(val) is not bool:
        raise ProtocolError(f"{name} must be a boolean")
    return val


def _sender(msg: dict[str, Any], key_id: int | None) -> int:
    """The message's ``id``, which must be the id its key ends in (None: a key without one)."""
    i = _int(msg, "id", 0, MAX_AGENTS)
    if key_id is None:
        raise ProtocolError("the key does not end in a canonical agent id")
    if i != key_id:
        raise ProtocolError(f"id {i} does not match the key's id {key_id}")
    return i


# -- beacon: world -> agent i ---------------------------------------------------------------


def beacon(
    step: int,
    i: int,
    x: list[float],
    v: list[float],
    pinned: bool,
    nb: list[int],
    xs: list[list[float]],
    vs: list[list[float]],
    bx: list[list[float]] | None = None,
    bv: list[list[float]] | None = None,
    ref: tuple[list[float], list[float]] | None = None,
) -> bytes:
    """Model step 4: agent i's own state, its pin flag and its neighbours, ordered by id;
    the beta-agents of the obstacles it senses (``bx``, ``bv``, empty in open space) and,
    when the run's target moves, the reference (x_r, v_r) at this step."""
    msg = {
        "v": VERSION,
        "type": "beacon",
        "step": step,
        "id": i,
        "x": x,
        "vel": v,
        "pinned": pinned,
        "nb": nb,
        "nx": xs,
        "nv": vs,
        "bx": bx if bx is not None else [],
        "bv": bv if bv is not None else [],
    }
    if ref is not None:
        msg["xr"], msg["vr"] = ref
    return encode(msg)


def _array_header(k: int) -> bytes:
    """msgpack's header of an array of k items (fixarray, array 16 or array 32)."""
    if k < 16:
        return bytes((0x90 | k,))
    if k < 65536:
        return b"\xdc" + k.to_bytes(2, "big")
    return b"\xdd" + k.to_bytes(4, "big")


class Beacons:
    """One step's beacons, each the very bytes of :func:`beacon` (same fields, same order),
    built faster: every agent's x and v are packed once for the step, and a beacon joins its
    neighbours' packed vectors as bytes instead of packing them again (the world sends n
    beacons of k neighbours each: 1.3x faster at n = 7, 1.7x at n = 100 with 20 neighbours,
    2.5x at n = 300 with 50).  ``xl``, ``vl``: every agent's x and v, rows of Python floats."""

    _FIELDS = ("id", "x", "vel", "pinned", "nb", "nx", "nv", "bx", "bv", "xr", "vr")
    _KEYS = {k: msgpack.packb(k) for k in _FIELDS}
    _BOOL = {True: msgpack.packb(True), False: msgpack.packb(False)}

    def __init__(self, step: int, xl: list[list[float]], vl: list[list[float]]) -> None:
        pack = _pack()
        head = {"v": VERSION, "type": "beacon", "step": step}
        # the map's first three fields, without the map's header (12 or 14 fields)
        self._head = pack(head)[1:]
        self._x = [pack(r) for r in xl]
        self._v = [pack(r) for r in vl]
        self._pack = pack

    def beacon(
        self,
        a: int,
        i: int,
        pinned: bool,
        nb: list[int],
        rows: list[int],
        bx: list[list[float]] | None = None,
        bv: list[list[float]] | None = None,
        ref: tuple[list[float], list[float]] | None = None,
    ) -> bytes:
        """:func:`beacon` of agent i, row ``a`` of ``xl`` / ``vl``, whose neighbours are the
        ids ``nb`` at the rows ``rows``."""
        pack, key, xs, vs = self._pack, self._KEYS, self._x, self._v
        k = _array_header(len(rows))
        parts = [
            b"\x8e" if ref is not None else b"\x8c",  # a map of 14 or 12 fields
            self._head,
            key["id"],
            pack(i),
            key["x"],
            xs[a],
            key["vel"],
            vs[a],
            key["pinned"],
            self._BOOL[bool(pinned)],
            key["nb"],
            pack(nb),
            key["nx"],
            k,
            *[xs[b] for b in rows],
            key["nv"],
            k,
            *[vs[b] for b in rows],
            key["bx"],
            pack(bx if bx is not None else []),
            key["bv"],
            pack(bv if bv is not None else []),
        ]
        if ref is not None:
            parts += [key["xr"], pack(ref[0]), key["vr"], pack(ref[1])]
        return b"".join(parts)


def end_beacon(step: int, i: int, reason: str) -> bytes:
    """The run is over: sent on the agent's beacon key, the only key an agent listens to."""
    return encode({"v": VERSION, "type": "end", "step": step, "id": i, "reason": reason})


def decode_beacon(payload: bytes, my_id: int, dim: int) -> dict[str, Any]:
    """Validate a beacon (or an end message) addressed to ``my_id``."""
    msg = unpack(payload, ("beacon", "end"))
    if _int(msg, "id", 0, MAX_AGENTS) != my_id:
        raise ProtocolError(f"addressed to agent {msg['id']}, not {my_id}")
    _int(msg, "step", 0, MAX_STEP)
    if msg["type"] == "end":
        if type(msg.get("reason")) is not str:
            raise ProtocolError("reason must be a string")
        return msg
    if _plain_beacon(msg, my_id, dim) and _plain_surroundings(msg, dim):
        return msg
    # field by field: accepts ints as numbers, or says what is wrong
    msg["x"] = vector(msg.get("x"), "x", dim)
    msg["vel"] = vector(msg.get("vel"), "vel", dim)
    _bool(msg, "pinned")
    nb = _ids(msg.get("nb"), "nb")
    if my_id in nb:
        raise ProtocolError("an agent is not its own neighbour")
    msg["nx"] = _vectors(msg.get("nx"), "nx", len(nb), dim)
    msg["nv"] = _vectors(msg.get("nv"), "nv", len(nb), dim)
    bx = msg.get("bx")
    if type(bx) is not list or len(bx) > MAX_OBSTACLES:
        raise ProtocolError(f"bx must be a list of at most {MAX_OBSTACLES} vectors")
    msg["bx"] = _vectors(bx, "bx", len(bx), dim)
    msg["bv"] = _vectors(msg.get("bv"), "bv", len(bx), dim)
    if ("xr" in msg) != ("vr" in msg):
        raise ProtocolError("xr and vr come together")
    if "xr" in msg:
        msg["xr"] = vector(msg["xr"], "xr", dim)
        msg["vr"] = vector(msg["vr"], "vr", dim)
    return msg


MAX_OBSTACLES = 10_000  # beta-agents in one beacon


def _plain_surroundings(msg: dict[str, Any], dim: int) -> bool:
    """The common case of the beacon's obstacle fields: ``bx`` and ``bv`` equally long lists of
    ``dim`` finite floats (empty in open space), and no reference or both ``xr``, ``vr``."""
    bx, bv = msg.get("bx"), msg.get("bv")
    if not (type(bx) is list and type(bv) is list and len(bx) == len(bv) <= MAX_OBSTACLES):
        return False
    has_ref = "xr" in msg
    if has_ref != ("vr" in msg):
        return False
    return _plain_rows((*bx, *bv, msg["xr"], msg["vr"]) if has_ref else (*bx, *bv), dim)


def _plain_beacon(msg: dict[str, Any], my_id: int, dim: int) -> bool:
    """The common case of :func:`decode_beacon` in one pass with no call per number: every
    vector a list of ``dim`` finite floats, ids ascending ints.  It runs for every agent at
    every step; False leaves the field-by-field checks to accept or to say why not."""
    nb, nx, nv = msg.get("nb"), msg.get("nx"), msg.get("nv")
    if not (
        type(nb) is list
        and type(nx) is list
        and type(nv) is list
        and len(nx) == len(nb) == len(nv) <= MAX_AGENTS
        and type(msg.get("pinned")) is bool
    ):
        return False
    prev = -1
    for j in nb:
        if type(j) is not int or j <= prev or j == my_id:
            return False
        prev = j
    if prev >= MAX_AGENTS:
        return False
    return _plain_rows((msg.get("x"), msg.get("vel"), *nx, *nv), dim)


# -- command: agent i -> world --------------------------------------------------------------


def command(step: int, i: int, u: list[float]) -> bytes:
    """Agent i's acceleration command for step k."""
    return encode({"v": VERSION, "type": "command", "step": step, "id": i, "u": u})


def decode_command(payload: bytes, key_id: int | None, dim: int) -> dict[str, Any]:
    """Validate a command; its id must match the key it came on (``key_id``, None if none)."""
    msg = unpack(payload, "command", SMALL_BYTES)
    _sender(msg, key_id)
    _int(msg, "step", 0, MAX_STEP)
    msg["u"] = vector(msg.get("u"), "u", dim)
    return msg


# -- telemetry: agent i -> recorder ---------------------------------------------------------


def telemetry(
    step: int,
    i: int,
    ids: list[int],
    d: list[float],
    dhat: list[float],
    params: dict[str, Any] | None,
) -> bytes:
    """Agent i's memory at the start of step k: d_ij and dhat_ji for every j it has seen."""
    msg: dict[str, Any] = {
        "v": VERSION,
        "type": "telemetry",
        "step": step,
        "id": i,
        "nb": ids,
        "d": d,
        "dhat": dhat,
    }
    if params is not None:
        msg["params"] = params
    return encode(msg)


def decode_telemetry(payload: bytes, key_id: int | None) -> dict[str, Any]:
    """Validate one step's telemetry (type ``telemetry``)."""
    return _check_telemetry(unpack(payload, "telemetry"), key_id)


def _check_telemetry(msg: dict[str, Any], key_id: int | None) -> dict[str, Any]:
    _sender(msg, key_id)
    return _check_entry(msg)


def _check_entry(msg: dict[str, Any]) -> dict[str, Any]:
    """One step of telemetry, its sender checked already."""
    _int(msg, "step", 0, MAX_STEP)
    nb = _ids(msg.get("nb"), "nb")
    msg["d"] = _nums(msg.get("d"), "d", len(nb))
    msg["dhat"] = _nums(msg.get("dhat"), "dhat", len(nb))
    if "w" in msg:  # the trust extension's w_ij (version 3), each in [0, 1]
        msg["w"] = _nums(msg.get("w"), "w", len(nb))
        if not all(0.0 <= x <= 1.0 for x in msg["w"]):
            raise ProtocolError("w must be numbers in [0, 1]")
    if "params" in msg and type(msg["params"]) is not dict:
        raise ProtocolError("params must be a map")
    return msg


MAX_BATCH = 1000  # steps in one telemetry or state batch


def telemetry_batch(i: int, entries: list[dict[str, Any]], params: dict[str, Any] | None) -> bytes:
    """Several steps of agent i's telemetry in one message: ``entries`` are maps with
    ``step``, ``nb``, ``d``, ``dhat`` as in :func:`telemetry`."""
    msg: dict[str, Any] = {"v": VERSION, "type": "telemetry_batch", "id": i, "entries": entries}
    if params is not None:
        msg["params"] = params
    return encode(msg)


def _entries(msg: dict[str, Any], what: str) -> list[dict[str, Any]]:
    """A batch message's ``entries``: a list of 1 to MAX_BATCH maps."""
    entries = msg.get("entries")
    if type(entries) is not list or not 0 < len(entries) <= MAX_BATCH:
        raise ProtocolError(f"entries must be a list of 1 to {MAX_BATCH} {what}")
    if any(type(e) is not dict for e in entries):
        raise ProtocolError("each entry must be a map")
    return entries


def decode_telemetry_any(payload: bytes, key_id: int | None) -> list[dict[str, Any]]:
    """Validate a ``telemetry`` or ``telemetry_batch`` message: one map per step, each with
    ``id`` (and ``params`` on the first, when the message carries them)."""
    msg = unpack(payload, ("telemetry", "telemetry_batch"))
    if msg["type"] == "telemetry":
        return [_check_telemetry(msg, key_id)]
    entries = _entries(msg, "steps")
    i = _sender(msg, key_id)
    if "params" in msg and type(msg["params"]) is not dict:
        raise ProtocolError("params must be a map")
    out = []
    for e in entries:
        e["id"] = i  # the batch's sender, whatever the entry says (a map of our own)
        out.append(_check_entry(e))
    if "params" in msg:
        out[0]["params"] = msg["params"]
    return out


# -- world state, lifecycle, summary --------------------------------------------------------


def state_fields(
    step: int,
    t: float,
    ids: list[int],
    x: list[list[float]],
    v: list[list[float]],
    pins: list[int],
    stats: dict[str, Any],
    r: list[list[Any]] | None = None,
) -> dict[str, Any]:
    """The world's true state at the start of step k (before its commands), as the map of
    a ``state`` message's fields (docs/protocol.md, 4), in their wire order; ``r``: the
    [id, r_i] of the live agents it senses with another range than the run's configuration
    gives (a join's own r), sent only when there are some."""
    out = {"step": step, "t": t, "ids": ids, "x": x, "vel": v, "pins": pins, "stats": stats}
    if r:
        out["r"] = r
    return out


def state(*fields: Any, r: list[list[Any]] | None = None) -> bytes:
    """A ``state`` message: one step's state, :func:`state_fields` of ``fields``."""
    return encode({"v": VERSION, "type": "state", **state_fields(*fields, r=r)})


def state_entry(*fields: Any, r: list[list[Any]] | None = None) -> bytes:
    """One step's state as an entry of :func:`state_batch` (:func:`state_fields` of
    ``fields``, without ``v`` and ``type``), encoded now: the batch only joins the bytes."""
    return encode(state_fields(*fields, r=r))


def state_batch(entries: list[bytes]) -> bytes:
    """Several steps' states in one message, from :func:`state_entry` bytes in step order:
    a msgpack map whose ``entries`` array is those encodings, joined as they are."""
    if not 0 < len(entries) <= MAX_BATCH:
        raise ValueError(f"a state batch holds 1 to {MAX_BATCH} entries, got {len(entries)}")
    array = msgpack.Packer().pack_array_header(len(entries))
    return _STATE_BATCH_HEAD + array + b"".join(entries)


# a state batch's map up to its entries' array, packed once
_STATE_BATCH_HEAD = b"\x83" + b"".join(
    msgpack.packb(o, use_bin_type=True) for o in ("v", VERSION, "type", "state_batch", "entries")
)


def decode_state_any(payload: bytes, dim: int) -> list[dict[str, Any]]:
    """Validate a ``state`` or ``state_batch`` message: one state map per step, in the
    message's order (all checked before any is returned)."""
    msg = unpack(payload, ("state", "state_batch"))
    if msg["type"] == "state":
        return [_check_state(msg, dim)]
    return [_check_state(e, dim) for e in _entries(msg, "states")]


def decode_state(payload: bytes, dim: int) -> dict[str, Any]:
    return _check_state(unpack(payload, "state"), dim)


def _check_state(msg: dict[str, Any], dim: int) -> dict[str, Any]:
    _int(msg, "step", 0, MAX_STEP)
    _num(msg.get("t"), "t")
    ids = _ids(msg.get("ids"), "ids")
    msg["x"] = _vectors(msg.get("x"), "x", len(ids), dim)
    msg["vel"] = _vectors(msg.get("vel"), "vel", len(ids), dim)
    pins = _ids(msg.get("pins"), "pins")
    if not set(pins) <= set(ids):
        raise ProtocolError("pins must be live ids")
    if type(msg.get("stats")) is not dict:
        raise ProtocolError("stats must be a map")
    if "r" in msg:  # optional: {id: r_i} of the agents sensed with their own range
        own = msg["r"]
        if type(own) is not list or not own or len(own) > len(ids):
            raise ProtocolError("r must be a non-empty list of [id, r] pairs, one per agent")
        live, out = set(ids), {}
        for pair in own:
            if type(pair) is not list or len(pair) != 2 or type(pair[0]) is not int:
                raise ProtocolError("r must hold [id, r] pairs")
            if pair[0] not in live or pair[0] in out:
                raise ProtocolError("r must name live ids, once each")
            val = _num(pair[1], "r")
            if val <= 0:
                raise ProtocolError("r must be > 0")
            out[pair[0]] = val
        msg["r"] = out
    return msg


def progress(step: int, t: float, stats: dict[str, Any]) -> bytes:
    """How far the run is, for a progress display: no positions, so the ACL can give it to
    processes that may not see the world's state."""
    return encode({"v": VERSION, "type": "progress", "step": step, "t": t, "stats": stats})


def decode_progress(payload: bytes) -> dict[str, Any]:
    msg = unpack(payload, "progress")
    _int(msg, "step", 0, MAX_STEP)
    _num(msg.get("t"), "t")
    if type(msg.get("stats")) is not dict:
        raise ProtocolError("stats must be a map")
    return msg


def lifecycle(kind: str, **fields: Any) -> bytes:
    """``start`` (with ``config``, ``mode``) or ``end`` (with ``step``, ``reason``, ``stats``)."""
    return encode({"v": VERSION, "type": kind, **fields})


def decode_lifecycle(payload: bytes) -> dict[str, Any]:
    msg = unpack(payload, ("start", "end"))
    if msg["type"] == "start" and type(msg.get("config")) is not dict:
        raise ProtocolError("start must carry the run's config map")
    if msg["type"] == "end":
        _int(msg, "step", 0, MAX_STEP)
    return msg


def summary(fields: dict[str, Any]) -> bytes:
    return encode({"v": VERSION, "type": "summary", **fields})


def decode_summary(payload: bytes) -> dict[str, Any]:
    return unpack(payload, "summary")


# -- join handshake: agent -> world (query) -------------------------------------------------


def join(i: int | None, r: float | None, nonce: str) -> bytes:
    """Ask to join; ``i`` None asks for the lowest free id (``--id auto``).

    ``r`` is the agent's sensing range r_i for the world's sensor model (None: the world
    takes the run's configuration for that id).
    """
    return encode({"v": VERSION, "type": "join", "id": i, "r": r, "nonce": nonce})


def decode_join(payload: bytes) -> dict[str, Any]:
    msg = unpack(payload, "join", SMALL_BYTES)
    if msg.get("id") is not None:
        _int(msg, "id", 0, MAX_AGENTS)
    if msg.get("r") is not None and _num(msg.get("r"), "r") <= 0:
        raise ProtocolError("r must be > 0")
    if type(msg.get("nonce")) is not str or not 0 < len(msg["nonce"]) <= 64:
        raise ProtocolError("nonce must be a string of 1 to 64 characters")
    return msg


def nonce_of(payload: bytes) -> str:
    """The nonce of a join that failed validation, if one can be read (else "")."""
    try:
        msg = msgpack.unpackb(payload, raw=False) if len(payload) <= SMALL_BYTES else None
    except Exception:
        return ""
    nonce = msg.get("nonce") if isinstance(msg, dict) else None
    return nonce if isinstance(nonce, str) and len(nonce) <= 64 else ""


def agent_spec(
    params: dict[str, Any],
    world: dict[str, Any],
    role: str,
    adversary: dict[str, Any],
    seed: int,
) -> dict[str, Any]:
    """The fields of a join reply that tell an agent everything it runs with: its law's
    parameters (``AgentParams.to_dict()``), the world's (``WorldParams.to_dict()``: ``ts``,
    ``dim``, ...), its role (``honest`` or an adversary kind), that kind's parameters and the
    run's seed (an erratic adversary's draws)."""
    return {"params": params, "world": world, "role": role, "adversary": adversary, "seed": seed}


def join_reply(
    ok: bool,
    i: int | None,
    nonce: str,
    step: int,
    reason: str = "",
    agent: dict[str, Any] | None = None,
) -> bytes:
    """The world's answer to a join; an admitted agent also gets :func:`agent_spec`."""
    msg = {
        "v": VERSION,
        "type": "join_reply",
        "ok": ok,
        "id": i,
        "nonce": nonce,
        "step": step,
        "reason": reason,
    }
    if ok and agent is not None:
        msg.update(agent)
    return encode(msg)


def decode_join_reply(payload: bytes) -> dict[str, Any]:
    """Validate a join reply; an admitted one must carry the fields of :func:`agent_spec`
    (their values are checked by the agent when it builds its law from them)."""
    msg = unpack(payload, "join_reply")
    _bool(msg, "ok")
    if msg["ok"]:
        _int(msg, "id", 0, MAX_AGENTS)
        for name in ("params", "world", "adversary"):
            if type(msg.get(name)) is not dict:
                raise ProtocolError(f"{name} must be a map")
        if type(msg.get("role")) is not str:
            raise ProtocolError("role must be a string")
        _int(msg, "seed", 0, 1 << 63)
        world = msg["world"]
        if world.get("dim") not in (2, 3) or type(world.get("dim")) is not int:
            raise ProtocolError("world.dim must be 2 or 3")
        if _num(world.get("ts"), "world.ts") <= 0:
            raise ProtocolError("world.ts must be > 0")
    return msg


class RejectLog:
    """Counts rejected messages and logs the first reason from each sender.

    At most ``MAX_SENDERS`` senders are told apart: a wildcard subscription takes any key
    under it (``command/<junk>``), and one entry (and one log line) per junk key would grow
    without bound; the rest are counted under ``OTHER``, logged once."""

    MAX_SENDERS = 10_000
    OTHER = "(other senders)"

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger
        self.count = 0
        self.by_sender: dict[str, int] = {}
        self._lock = threading.Lock()

    def reject(self, sender: str, reason: str) -> None:
        with self._lock:
            self.count += 1
            if sender not in self.by_sender and len(self.by_sender) >= self.MAX_SENDERS:
                sender = self.OTHER
            n = self.by_sender.get(sender, 0)
            self.by_sender[sender] = n + 1
        if n == 0:
            self.logger.warning("rejected message from %s: %s", sender, reason)
