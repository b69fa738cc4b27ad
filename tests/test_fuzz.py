"""Issue 7, hostile input: random and mutated messages, in-process and at a real run.

In-process, hypothesis drives every ``decode_*`` with arbitrary bytes, arbitrary msgpack and
mutated valid messages: the only exception ever raised is :class:`ProtocolError`.

Over Zenoh, a client sends more than 10,000 messages (wrong types, truncated msgpack, huge
arrays, NaN and infinities, negative and far-future steps, unknown ids, wrong keys) to the
world (commands, and joins as queries), to an agent (its beacon key) and to the recorder
(state, telemetry, lifecycle) of a realtime run.  Nothing crashes, the run keeps its step
rate, every reject is counted exactly (each message is classified beforehand with the same
decoder the receiver uses), and a lockstep run on the same router meanwhile is the
in-process run bit for bit.

Messages that would validate *and* act are not sent (a forged beacon, state or run end for
a plausible step): keeping those out is access control's job (``--secure``), not
validation's.  Validated messages that a receiver merely ignores (old steps, unknown ids,
forged commands) are sent.
"""

from __future__ import annotations

import math
import re
import threading
import time
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from procs import Procs, wait_for

from engine.runner import run
from protocol import messages as m
from protocol.keys import Keys
from runconfig import scenario

DIM = 2
FAR = 1 << 32  # a step no run reaches (yet below MAX_STEP, so it validates)

# -- in-process: the decoders -------------------------------------------------------------

scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(1 << 63), max_value=(1 << 64) - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.floats(width=32)
    | st.text(max_size=20)
    | st.binary(max_size=20)
)
objects = st.recursive(
    scalars,
    lambda kids: (
        st.lists(kids, max_size=6) | st.dictionaries(st.text(max_size=8), kids, max_size=6)
    ),
    max_leaves=30,
)


def valid(kind: str, step: int = 7, i: int = 1) -> dict[str, Any]:
    """A valid message of each kind, as a dict."""
    v = [1.5, -2.0]
    msgs = {
        "beacon": m.beacon(step, i, v, v, True, [0, 2], [v, v], [v, v]),
        "end_beacon": m.end_beacon(step, i, "done"),
        "command": m.command(step, i, v),
        "telemetry": m.telemetry(step, i, [0, 2], [10.0, 11.0], [9.0, 9.5], {"r": 20.0}),
        "state": m.state(step, step * 0.02, [0, i], [v, v], [v, v], [i], {"edges": 1}),
        "state_batch": m.state_batch(
            [m.state_entry(k, k * 0.02, [0, i], [v, v], [v, v], [i], {}) for k in (step, step + 1)]
        ),
        "start": m.lifecycle("start", run="r", mode="lockstep", config={"n": 2}),
        "end": m.lifecycle("end", step=step, reason="done", stats={}),
        "summary": m.summary({"reason": "done", "steps": step}),
        "join": m.join(i, 20.0, "nonce"),
        "join_reply": m.join_reply(True, i, "nonce", step),
    }
    return msgpack.unpackb(msgs[kind])


KINDS = ["beacon", "end_beacon", "command", "telemetry", "state", "state_batch", "start", "end"]
KINDS += ["summary"]
KINDS += ["join", "join_reply"]


def decode_all(payload: bytes) -> None:
    """Every decoder on the payload: each returns a map or raises ProtocolError."""
    calls = [
        lambda: m.decode_beacon(payload, 1, DIM),
        lambda: m.decode_command(payload, 1, DIM),
        lambda: m.decode_command(payload, None, DIM),
        lambda: m.decode_telemetry(payload, 1),
        lambda: m.decode_state(payload, DIM),
        lambda: m.decode_state(payload, 3),
        lambda: m.decode_state_any(payload, DIM)[0],  # a list of maps: its first
        lambda: m.decode_state_any(payload, 3)[-1],
        lambda: m.decode_lifecycle(payload),
        lambda: m.decode_summary(payload),
        lambda: m.decode_join(payload),
        lambda: m.decode_join_reply(payload),
    ]
    for call in calls:
        try:
            assert isinstance(call(), dict)
        except m.ProtocolError:
            pass
    assert isinstance(m.nonce_of(payload), str)


def mutate(msg: dict[str, Any], data: st.DataObject) -> dict[str, Any]:
    out = dict(msg)
    for _ in range(data.draw(st.integers(1, 3))):
        key = data.draw(st.sampled_from(sorted(out) + ["extra"]))
        if data.draw(st.booleans()) and key in out:
            del out[key]
        else:
            out[key] = data.draw(objects)
    return out


HYP = settings(max_examples=250, deadline=None, suppress_health_check=list(HealthCheck))


@HYP
@given(st.binary(max_size=400))
def test_decoders_on_random_bytes(payload: bytes) -> None:
    decode_all(payload)


@HYP
@given(objects)
def test_decoders_on_random_msgpack(obj: Any) -> None:
    decode_all(msgpack.packb(obj, use_bin_type=True))


@HYP
@given(st.sampled_from(KINDS), st.data())
def test_decoders_on_mutated_messages(kind: str, data: st.DataObject) -> None:
    payload = msgpack.packb(mutate(valid(kind), data), use_bin_type=True)
    decode_all(payload)
    cut = data.draw(st.integers(0, max(0, len(payload) - 1)))
    decode_all(payload[:cut])  # truncated msgpack
    flip = bytearray(payload)
    if flip:
        at = data.draw(st.integers(0, len(flip) - 1))
        flip[at] ^= data.draw(st.integers(1, 255))
    decode_all(bytes(flip))


def test_decoders_on_nasty_specials() -> None:
    nasty = [
        b"",
        b"\xc1",
        b"\xdd\xff\xff\xff\xff",  # an array claiming 2^32 - 1 items
        b"\xdf\xff\xff\xff\xff",  # a map claiming as many
        b"\x91" * 100_000 + b"\x00",  # nested 100,000 deep
        msgpack.packb({"v": 1, "type": "beacon", "nb": list(range(200_000))}),
        msgpack.packb({**valid("command"), "u": [math.nan, 0.0]}),
        msgpack.packb({**valid("command"), "u": [math.inf, 0.0]}),
        msgpack.packb({**valid("command"), "step": -1}),
        msgpack.packb({**valid("command"), "step": 1 << 63}),
        msgpack.packb({**valid("command"), "step": 3.0}),
        msgpack.packb({**valid("state"), "pins": [5]}),
        b"\x00" * (m.MAX_BYTES + 1),
        msgpack.packb({1: 2}),
        msgpack.packb({b"v": 1}),
        msgpack.packb({"v": 1, "type": msgpack.ExtType(5, b"xx")}),
        b"\x82\xa1v\x01\xa4type\xd6\xff\x00\x00\x00\x00",  # a timestamp (ext -1) as type
        b"\x81\xa1v\xd6\xff\xff\xff\xff\xff",
    ]
    for payload in nasty:
        decode_all(payload)


# -- over Zenoh: a real run under fire ----------------------------------------------------

POOL = [None, True, False, "x", "", -1, 0, 3.0, 1 << 63, [], {}, [1, 2, 3], math.nan]
POOL += [math.inf, -math.inf, b"bin", [[1.0, 2.0]], {"a": 1}, "beacon", 10_000]


class Fuzzer:
    """Mutated and random messages for one run, each classified with the receiver's decoder.

    ``expect[target]`` counts the messages the target must refuse.
    """

    def __init__(self, run_id: str, n: int, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.keys = Keys(run_id)
        self.n = n
        self.expect = {"world": 0, "agent": 0, "recorder": 0}
        self.sent = {"world": 0, "agent": 0, "recorder": 0}

    def pick(self, seq: list) -> Any:
        return seq[int(self.rng.integers(len(seq)))]

    def huge(self) -> list:
        size = int(self.rng.integers(20_000, 60_000))
        return [0.5] * size if self.rng.random() < 0.5 else list(range(size))

    def step(self) -> int:
        r = self.rng.random()
        if r < 0.3:
            return int(self.rng.integers(0, 5))  # old
        if r < 0.5:
            return self.pick([-1, -(1 << 40), m.MAX_STEP, 1 << 62, 2.5, "7"])
        return FAR + int(self.rng.integers(1000))

    def payload(self, base: dict[str, Any]) -> bytes:
        """One of many mutations of ``base`` (bytes; may be junk)."""
        r = self.rng.random()
        msg = dict(base)
        if r < 0.08:
            return self.rng.bytes(int(self.rng.integers(0, 300)))
        if r < 0.16:
            data = m.encode(msg)
            return data[: int(self.rng.integers(0, len(data)))]
        if r < 0.20:
            return msgpack.packb(self.pick([[1, 2], 5, "map", None, [msg]]))
        if r < 0.2005:
            return b"\x01" * (m.MAX_BYTES + 10)  # too large to decode
        if r < 0.205:
            msg[self.pick(sorted(msg))] = self.huge()
        elif r < 0.35:
            msg[self.pick(sorted(msg))] = self.pick(POOL)
        elif r < 0.45:
            del msg[self.pick(sorted(msg))]
        elif r < 0.52:
            msg["v"] = self.pick([0, 2, "1", None, 1.0])
        elif r < 0.58:
            msg["type"] = self.pick(["beacon", "command", "nope", 3, None])
        elif r < 0.70:
            for name in ("u", "x", "vel"):
                if name in msg:
                    msg[name] = [self.pick([math.nan, math.inf, -math.inf]), 0.0]
            for name in ("d", "dhat"):
                if name in msg and msg[name]:
                    msg[name] = [math.nan] * len(msg[name])
        elif r < 0.85:
            msg["step"] = self.step()
        elif r < 0.95:
            msg["id"] = self.pick([5000, 9999, 10_000, -3, self.n + 3, "1", None])
        data = msgpack.packb(msg, use_bin_type=True)
        if self.rng.random() < 0.1:
            flip = bytearray(data)
            flip[int(self.rng.integers(len(flip)))] ^= int(self.rng.integers(1, 256))
            data = bytes(flip)
        return data

    def command(self) -> tuple[str, bytes]:
        i = int(self.rng.integers(self.n + 3))
        key = self.keys.command(i)
        if self.rng.random() < 0.1:
            key = self.keys.root + "/command/" + self.pick(["abc", "007", "-1", "99999999999"])
        base = msgpack.unpackb(m.command(int(self.rng.integers(0, 50)), i, [0.1, -0.1]))
        data = self.payload(base)
        try:
            m.decode_command(data, Keys.last_id(key), DIM)
        except m.ProtocolError:
            self.expect["world"] += 1
        self.sent["world"] += 1
        return key, data

    def join(self) -> tuple[str, bytes]:
        """A join query on ``join/<i>`` (or ``join/auto``), its payload mangled: refused when
        it does not decode or its id is not the key's."""
        i = self.pick([None, 0, 1, self.n + 1, 9999, 10_000])
        base = msgpack.unpackb(m.join(i, self.pick([None, 20.0, -1.0]), "fz" + str(i)))
        data = self.payload(base)
        try:
            if m.decode_join(data).get("id") != i:
                raise m.ProtocolError("id is not the key's")
        except m.ProtocolError:
            self.expect["world"] += 1
        self.sent["world"] += 1
        return self.keys.join(i), data

    def beacon(self, victim: int) -> bytes | None:
        base = msgpack.unpackb(m.beacon(0, victim, [0.0, 0.0], [0.0, 0.0], False, [], [], []))
        if self.rng.random() < 0.1:
            base = msgpack.unpackb(m.end_beacon(0, victim, "done"))
        data = self.payload(base)
        try:
            msg = m.decode_beacon(data, victim, DIM)
        except m.ProtocolError:
            self.expect["agent"] += 1
        else:
            if msg["type"] == "end" or 5 <= msg["step"] < FAR:
                return None  # a forged beacon or end that would act: not validation's job
            if msg["step"] >= FAR:
                self.expect["agent"] += 1  # refused: too far ahead
        self.sent["agent"] += 1
        return data

    def for_recorder(self) -> tuple[str, bytes] | None:
        r = self.rng.random()
        keys = self.keys
        if r < 0.4:
            key = keys.state
            one = (0.0, [0, 1], [[0.0, 0.0]] * 2, [[0.0, 0.0]] * 2, [], {})
            if self.rng.random() < 0.5:
                base = msgpack.unpackb(m.state(0, *one))
            else:  # as the world sends them
                base = msgpack.unpackb(m.state_batch([m.state_entry(k, *one) for k in (0, 1)]))
        elif r < 0.8:
            i = int(self.rng.integers(self.n + 3))
            key = keys.telemetry(i)
            if self.rng.random() < 0.1:
                key = keys.root + "/telemetry/" + self.pick(["x", "01", "-2"])
            base = msgpack.unpackb(m.telemetry(0, i, [0], [10.0], [10.0], None))
        else:
            key = self.pick([keys.start, keys.end, keys.root + "/lifecycle/other"])
            base = msgpack.unpackb(
                m.lifecycle("end", step=0, reason="done", stats={})
                if self.rng.random() < 0.7
                else m.lifecycle("start", run="x", mode="lockstep", config={})
            )
        data = self.payload(base)
        try:
            if key == keys.state:
                states = m.decode_state_any(data, DIM)
                msg = max(states, key=lambda st: st["step"])  # the one that decides
                msg["type"] = "state"
            elif "/telemetry/" in key:
                msg = m.decode_telemetry(data, Keys.last_id(key))
            else:
                msg = m.decode_lifecycle(data)
        except m.ProtocolError:
            self.expect["recorder"] += 1
        else:
            kind = msg["type"]  # the step of a start is not looked at
            step = msg["step"] if kind in ("state", "telemetry", "end") else 0
            if step >= FAR:
                self.expect["recorder"] += 1  # refused: too far ahead
            elif kind == "end" or (kind == "state" and step >= 5):
                return None  # a forged end or state that would act: not validation's job
        self.sent["recorder"] += 1
        return key, data


class StateWatch:
    """Arrival times of a run's states, and its lifecycle end; junk on those keys is skipped."""

    def __init__(self, session: Any, run_id: str) -> None:
        self.keys = Keys(run_id)
        self.arrivals: list[tuple[int, float]] = []
        self.end: dict[str, Any] | None = None
        self.summary: dict[str, Any] | None = None
        self.step = -1
        self._subs = [
            session.declare_subscriber(self.keys.state, self._state),
            session.declare_subscriber(self.keys.end, self._end),
            session.declare_subscriber(self.keys.summary, self._summary),
        ]

    def _state(self, sample: Any) -> None:
        try:
            states = m.decode_state_any(sample.payload.to_bytes(), DIM)
        except m.ProtocolError:
            return
        for msg in states:
            if msg["step"] < 5 or msg["step"] >= FAR:
                continue  # the fuzzer's own (the real ones come in order, a few at a time)
            self.arrivals.append((msg["step"], time.monotonic()))
            self.step = max(self.step, msg["step"])

    def _end(self, sample: Any) -> None:
        try:
            msg = m.decode_lifecycle(sample.payload.to_bytes())
        except m.ProtocolError:
            return
        if msg["type"] == "end" and msg["step"] < FAR and "stats" in msg:
            self.end = msg

    def _summary(self, sample: Any) -> None:
        try:
            self.summary = m.decode_summary(sample.payload.to_bytes())
        except m.ProtocolError:
            pass


def test_ten_thousand_hostile_messages_during_a_run(procs: Procs, router: str) -> None:
    # long on purpose: one run under attack, then what each receiver counted
    import zenoh

    from protocol.transport import make_config

    # the fuzzed run: realtime, 30 s; the fuzz (8 s on a quiet machine) starts at step 100 and
    # must end before step 1,450 (27 s), with room for a loaded CI machine
    n, steps, clean_steps = 3, 1500, 300
    scen = ("--n", str(n), "--steps", str(steps))
    fz, clean = "fuzzed", "clean"
    common = ["--connect", router]
    session = zenoh.open(make_config("client", connect=[router]))
    watch = StateWatch(session, fz)
    try:
        rec = procs.start(
            "recorder",
            ["-m", "recorder", "--run-id", fz, *common, "--out", str(procs.tmp / "fz.rrd")]
            + ["--nice", "0", *scen],
        )
        w = procs.start(
            "world",
            ["-m", "world", "--run-id", fz, *common, "--realtime", "--wait-recorder", *scen],
        )
        agents = [
            procs.start(
                f"agent {i}", ["-m", "agent", "--run-id", fz, *common, "--id", str(i)] + [*scen]
            )
            for i in range(n)
        ]
        # the clean run alongside, lockstep, on the same router
        trace = procs.tmp / "clean.npz"
        cscen = ("--n", str(n), "--steps", str(clean_steps))
        cw = procs.start(
            "clean world",
            ["-m", "world", "--run-id", clean, *common, "--trace", str(trace), *cscen],
        )
        cagents = [
            procs.start(
                f"clean agent {i}",
                ["-m", "agent", "--run-id", clean, *common, "--id", str(i), *cscen],
            )
            for i in range(n)
        ]
        wait_for(lambda: watch.step >= 100 or not w.running(), 60, "the fuzzed run's step 100")

        fuzz = Fuzzer(fz, n, seed=77)
        block = zenoh.CongestionControl.BLOCK  # the fuzzer's messages must all arrive
        replies = [0]
        lock = threading.Lock()

        def on_reply(_reply: Any) -> None:
            with lock:
                replies[0] += 1

        t0 = time.monotonic()
        total = 0
        while total < 10_500:
            for _ in range(100):
                r = fuzz.rng.random()
                if r < 0.4:
                    key, data = fuzz.command()
                    session.put(key, data, congestion_control=block)
                elif r < 0.5:
                    key, data = fuzz.join()
                    session.get(
                        key, on_reply, payload=data, timeout=2.0, congestion_control=block
                    )  # fmt: skip
                elif r < 0.75:
                    data = fuzz.beacon(1)
                    if data is None:
                        continue
                    session.put(fuzz.keys.beacon(1), data, congestion_control=block)
                else:
                    got = fuzz.for_recorder()
                    if got is None:
                        continue
                    session.put(*got, congestion_control=block)
                total += 1
            threading.Event().wait(0.05)  # pacing, ~1500 messages/s: not a synchronisation
        fuzz_wall = time.monotonic() - t0
        assert watch.step < steps - 50, "the fuzz must end well before the run does"

        assert w.wait(60) == 0, w.text()[-3000:]
        assert rec.wait(30) == 0, rec.text()[-3000:]
        codes = [a.wait(10) for a in agents]
        assert cw.wait(60) == 0, cw.text()[-3000:]
        for a in cagents:
            assert a.wait(10) == 0, a.text()[-2000:]
        wait_for(lambda: watch.end is not None and watch.summary is not None, 10, "end, summary")
    finally:
        session.close()
    assert sum(fuzz.sent.values()) == total >= 10_000
    # none crashed
    assert codes == [0] * n, [a.text()[-2000:] for a in agents]
    for p in [w, rec, *agents]:
        assert "Traceback" not in p.text(), p.text()[-3000:]
    # every reject was counted, exactly
    stats = watch.end["stats"]
    assert stats["rejected"] == fuzz.expect["world"], (stats["rejected"], fuzz.expect, fuzz.sent)
    assert watch.summary["rejected"] == fuzz.expect["recorder"], (watch.summary, fuzz.expect)
    said = re.findall(r"rejected (\d+) message\(s\)", agents[1].text())
    assert said and int(said[-1]) == fuzz.expect["agent"], (said, fuzz.expect)
    # none stalled: the world kept its rate, agents their answers, the recorder every step
    assert stats["steps_per_s"] >= 0.9 * 50, stats
    assert stats["age_median_steps"] <= 1 and stats["age_p99_steps"] <= 25, stats
    during = [t for k, t in watch.arrivals if 100 <= k <= 100 + fuzz_wall * 50]
    gaps = np.diff(during)
    print(f"fuzz: {total} messages in {fuzz_wall:.1f} s, sent {fuzz.sent}, refused {fuzz.expect}")
    print(f"largest gap between states meanwhile: {gaps.max():.3f} s; world stats {stats}")
    assert gaps.max() < 1.0, f"a {gaps.max():.2f} s gap between states under fuzz"
    assert watch.summary["steps"] == steps and watch.summary["dropped"] == 0
    # and the clean run is the in-process run, bit for bit
    sc = scenario.override(scenario.load("heterogeneous"), {"n": n, "steps": clean_steps})
    ref = run(scenario.resolve(sc))
    got = np.load(trace)
    assert np.array_equal(got["x"], ref.x) and np.array_equal(got["v"], ref.v)
