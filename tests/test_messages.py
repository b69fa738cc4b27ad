"""The beacon's fast check accepts exactly what the field-by-field checks accept."""

from __future__ import annotations

import copy
import math
from typing import Any

import msgpack
import pytest

from protocol import messages as m

DIM = 2
BASE: dict[str, Any] = {
    "v": m.VERSION,
    "type": "beacon",
    "step": 4,
    "id": 3,
    "x": [0.5, -1.0],
    "vel": [0.0, 0.25],
    "pinned": False,
    "nb": [0, 2, 7],
    "nx": [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]],
    "nv": [[0.0, 0.0], [0.1, 0.2], [0.3, 0.4]],
    "bx": [],  # version 3: the beta-agents of the obstacles sensed (issue 16)
    "bv": [],
}


def _set(path: tuple[Any, ...], val: Any) -> dict[str, Any]:
    msg = copy.deepcopy(BASE)
    at: Any = msg
    for p in path[:-1]:
        at = at[p]
    at[path[-1]] = val
    return msg


CASES = {
    "plain": BASE,
    "no neighbours": {**BASE, "nb": [], "nx": [], "nv": []},
    "int coordinate": _set(("x", 0), 1),
    "int in a neighbour": _set(("nx", 1, 0), 3),
    "bool coordinate": _set(("x", 1), True),
    "inf": _set(("nx", 0, 1), math.inf),
    "-inf": _set(("vel", 0), -math.inf),
    "nan": _set(("nv", 2, 0), math.nan),
    "string": _set(("nv", 2, 0), "1.0"),
    "short vector": _set(("nx", 2), [1.0]),
    "vector not a list": _set(("x",), 1.0),
    "ids descending": _set(("nb",), [2, 0, 7]),
    "ids repeated": _set(("nb",), [0, 2, 2]),
    "negative id": _set(("nb",), [-1, 2, 7]),
    "id too large": _set(("nb",), [0, 2, m.MAX_AGENTS]),
    "bool id": _set(("nb",), [False, 2, 7]),
    "own id": _set(("nb",), [0, 3, 7]),
    "fewer positions": _set(("nx",), [[1.0, 2.0]]),
    "pinned not bool": _set(("pinned",), 1),
    "missing nv": {k: v for k, v in BASE.items() if k != "nv"},
    "obstacles": {**BASE, "bx": [[1.0, 1.5]], "bv": [[0.0, 0.5]]},
    "reference": {**BASE, "xr": [3.0, 4.0], "vr": [0.5, 0.0]},
    "int in a beta-agent": {**BASE, "bx": [[1, 1.5]], "bv": [[0.0, 0.5]]},
    "missing bx": {k: v for k, v in BASE.items() if k != "bx"},
    "fewer beta velocities": {**BASE, "bx": [[1.0, 1.5]], "bv": []},
    "nan in a beta-agent": {**BASE, "bx": [[math.nan, 1.5]], "bv": [[0.0, 0.5]]},
    "xr without vr": {**BASE, "xr": [3.0, 4.0]},
    "short xr": {**BASE, "xr": [3.0], "vr": [0.5, 0.0]},
    "float version": {**BASE, "v": float(m.VERSION)},  # integers are msgpack integers
    "other version": {**BASE, "v": m.VERSION - 1},
}


ACCEPTED = (
    "plain",
    "no neighbours",
    "int coordinate",
    "int in a neighbour",
    "obstacles",
    "reference",
    "int in a beta-agent",
)


def _decode(msg: dict[str, Any]) -> Any:
    try:
        return m.decode_beacon(msgpack.packb(msg, use_bin_type=True), 3, DIM)
    except m.ProtocolError as e:
        return ("refused", str(e))


@pytest.mark.parametrize("name", list(CASES))
def test_fast_check_agrees_with_the_field_by_field_checks(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    fast = _decode(CASES[name])
    monkeypatch.setattr(m, "_plain_beacon", lambda *a: False)
    slow = _decode(CASES[name])
    # same verdict, same reason, same decoded numbers (nan != nan, so compare their repr)
    assert repr(fast) == repr(slow)
    if name in ACCEPTED:
        assert isinstance(fast, dict)
        assert all(type(c) is float for c in fast["x"] + [c for r in fast["nx"] for c in r])
    else:
        assert fast[0] == "refused"


@pytest.mark.parametrize(
    "rows",
    [
        [[1.0, 2.0], [3.0, 4.0]],
        [[1, 2.0], [3.0, 4.0]],  # an int: converted by the checks row by row
        [[1.0, math.nan], [3.0, 4.0]],
        [[1.0, 2.0], [math.inf, 4.0]],
        [[1.0, 2.0], [3.0]],
        [[1.0, 2.0], (3.0, 4.0)],
        [[1.0, 2.0], [3.0, "4"]],
        [[True, 2.0], [3.0, 4.0]],
    ],
)
def test_plain_rows_agree_with_the_row_by_row_checks(
    rows: list, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The world's state (and every list of vectors) takes the one-pass check when it can:
    the same verdict, the same numbers, floats only, as with it turned off."""
    ids, v = [0, 4], [[0.0, 0.0], [0.0, 0.0]]

    def decode() -> Any:
        payload = m.state(9, 0.18, ids, rows, v, [4], {"edges": 1})
        try:
            return m.decode_state(payload, DIM)["x"]
        except m.ProtocolError as e:
            return ("refused", str(e))

    fast = decode()
    monkeypatch.setattr(m, "_plain_rows", lambda *a: False)
    slow = decode()
    assert repr(fast) == repr(slow)
    if isinstance(fast, list):
        assert all(type(c) is float for r in fast for c in r)


@pytest.mark.parametrize(
    ("d", "ok"),
    [
        ([10.0, 9.5], [10.0, 9.5]),
        ([10, 9.5], [10.0, 9.5]),  # an int is a number: decoded as a float
        ([10.0, math.nan], None),
        ([math.inf, 9.5], None),
        ([10.0, "9.5"], None),
        ([10.0], None),  # one per neighbour
    ],
)
def test_telemetry_numbers_are_finite_floats_one_per_neighbour(d: list, ok: list | None) -> None:
    payload = m.telemetry(3, 1, [0, 2], d, [10.0, 10.0], None)
    if ok is None:
        with pytest.raises(m.ProtocolError):
            m.decode_telemetry(payload, 1)
    else:
        got = m.decode_telemetry(payload, 1)["d"]
        assert got == ok and all(type(c) is float for c in got)


def test_encode_is_msgpack_in_every_thread_and_after_a_failure() -> None:
    """``encode`` reuses one Packer per thread: the bytes are ``msgpack.packb``'s, a message
    that cannot be packed leaves nothing behind for the next, and threads do not mix."""
    import threading

    msgs = [
        {"v": m.VERSION, "type": "command", "step": k, "id": k % 7, "u": [0.1 * k, -0.2]}
        for k in range(200)
    ]
    want = [msgpack.packb(msg, use_bin_type=True) for msg in msgs]
    with pytest.raises(TypeError):
        m.encode({"v": m.VERSION, "type": "command", "u": [1.0, object()]})
    assert m.encode(msgs[0]) == want[0]
    bad: list[int] = []

    def work() -> None:
        for _ in range(50):
            bad.extend(k for k, msg in enumerate(msgs) if m.encode(msg) != want[k])

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not bad


def test_a_steps_beacons_are_the_bytes_of_beacon() -> None:
    """``Beacons`` (the world's fast path) gives, byte for byte, what ``beacon`` gives: for
    flocks of 1 to 40 agents in 2 and 3 dimensions, any neighbour sets (fixarray and array 16
    headers), pinned or not, with and without obstacles and a moving reference."""
    import numpy as np

    rng = np.random.default_rng(5)
    for trial in range(300):
        n, dim = int(rng.integers(1, 41)), int(rng.choice([2, 3]))
        xl = (rng.normal(size=(n, dim)) * 10).tolist()
        vl = rng.normal(size=(n, dim)).tolist()
        ids = sorted(rng.choice(10_000, size=n, replace=False).tolist())
        step = int(rng.integers(0, 1 << 40))
        beacons = m.Beacons(step, xl, vl)
        for a in range(n):
            rows = [b for b in range(n) if b != a and rng.random() < rng.random()]
            nb = [ids[b] for b in rows]
            pinned = bool(rng.random() < 0.3)
            extra: tuple[Any, ...] = ()
            if trial % 3 == 1:  # obstacles (possibly none) and a moving reference
                nbx = int(rng.integers(0, 4))
                extra = (
                    rng.normal(size=(nbx, dim)).tolist(),
                    rng.normal(size=(nbx, dim)).tolist(),
                    (rng.normal(size=dim).tolist(), rng.normal(size=dim).tolist()),
                )
            elif trial % 3 == 2:
                extra = ([[1.0] * dim], [[0.0] * dim], None)
            want = m.beacon(
                step, ids[a], xl[a], vl[a], pinned, nb, [xl[b] for b in rows],
                [vl[b] for b in rows], *extra,
            )  # fmt: skip
            assert beacons.beacon(a, ids[a], pinned, nb, rows, *extra) == want, (trial, a)
    for k in (0, 1, 15, 16, 65535, 65536):
        assert m._array_header(k) == msgpack.packb([0] * k)[: len(m._array_header(k))]


def test_a_state_batch_is_its_states_in_order_checked_as_one() -> None:
    """``state_batch`` (what the world sends): its entries decode to the maps single
    ``state`` messages would give, in order; one bad entry refuses the whole message; and
    the batch's size is bounded as telemetry's is."""
    ids, x, v = [0, 4], [[1.0, 2.0], [3.5, -4.0]], [[0.0, 0.5], [1.0, 1.0]]
    fields = [(k, k * 0.02, ids, x, v, [4], {"edges": 1}) for k in (7, 8, 9)]
    got = m.decode_state_any(m.state_batch([m.state_entry(*f) for f in fields]), DIM)
    singles = [m.decode_state(m.state(*f), DIM) for f in fields]
    for g, one in zip(got, singles, strict=True):
        assert g == {k: val for k, val in one.items() if k not in ("v", "type")}
    assert m.decode_state_any(m.state(*fields[0]), DIM) == [singles[0]]  # a single one too
    bad = m.state_entry(8, 0.16, ids, x, v, [5], {})  # a pin that is not a live id
    with pytest.raises(m.ProtocolError, match="pins must be live ids"):
        m.decode_state_any(m.state_batch([m.state_entry(*fields[0]), bad]), DIM)
    with pytest.raises(ValueError, match="1 to 1000 entries"):
        m.state_batch([])
    over = msgpack.packb({"v": m.VERSION, "type": "state_batch", "entries": [{}] * 1001})
    with pytest.raises(m.ProtocolError, match="entries must be a list of 1 to 1000 states"):
        m.decode_state_any(over, DIM)


def test_a_run_id_is_its_characters_and_nothing_after_them() -> None:
    from protocol.keys import check_run_id

    assert check_run_id("run-1.a_b") == "run-1.a_b" and check_run_id(".x") == ".x"
    # "abc\n" passed "^...$"; "." and ".." named hidden files (runs/..rrd)
    for bad in ("a/b", "abc\n", "", "x" * 65, "a*", "a b", ".", "..", "..."):
        with pytest.raises(ValueError, match="invalid run id"):
            check_run_id(bad)


def test_commands_and_joins_over_a_few_kib_are_refused_before_decoding() -> None:
    """4 MiB of one-byte empty maps on a command key decoded into ~290 MiB of objects before
    the world could refuse them, holding up its command callback for 0.4 s each."""
    import tracemalloc

    bomb = b"\xdc" + (60_000).to_bytes(2, "big") + b"\x80" * 60_000  # an array of empty maps
    for decode in (lambda p: m.decode_command(p, 3, 2), m.decode_join):
        tracemalloc.start()
        try:
            with pytest.raises(m.ProtocolError, match=f"exceeds {m.SMALL_BYTES}"):
                decode(bomb)
            assert tracemalloc.get_traced_memory()[1] < 1 << 20  # nothing was built
        finally:
            tracemalloc.stop()
    assert m.nonce_of(bomb) == ""
    assert m.decode_command(m.command(5, 3, [1.0, -2.0]), 3, 2)["u"] == [1.0, -2.0]
    assert m.decode_join(m.join(3, 12.5, "n" * 64))["nonce"] == "n" * 64


def test_the_reject_log_tells_apart_a_bounded_number_of_senders() -> None:
    """Every junk key under a wildcard (command/<junk>) was kept, with a log line each."""
    import logging

    log = m.RejectLog(logging.getLogger("t"))
    for j in range(log.MAX_SENDERS + 5_000):
        log.reject(f"flock/r/command/junk{j}", "not a command")
    assert log.count == log.MAX_SENDERS + 5_000
    assert len(log.by_sender) == log.MAX_SENDERS + 1
    assert log.by_sender[log.OTHER] == 5_000
