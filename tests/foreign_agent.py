"""A foreign agent, written only from docs/protocol.md and docs/model.md.

It deliberately imports nothing from this project (only the standard library, ``zenoh`` and
``msgpack``), so it stands for a program written in another language: everything it knows
about the wire comes from ``docs/protocol.md`` and everything it knows about the law from
``docs/model.md`` (steps 5-7), reimplemented here in plain Python floats.

    python tests/foreign_agent.py --connect tcp/127.0.0.1:7447 --run-id R --id 1|auto \
        [--log out.jsonl]

Everything it runs with comes in the world's join reply (docs/protocol.md, section 5): its law's
parameters (docs/model.md, "Parameters"), the run's ts and dim, its role.  ``--log`` writes one
JSON line per event (join reply, every beacon with the command and telemetry sent back, the end
message) for tests to check.  Exit status: 0 when the world ended the run, 3 when refused, 4
when the world vanished, 5 when no world answered the join, 6 when the world gave it a role
other than honest (this agent implements only the honest law).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
import uuid

import msgpack
import zenoh

VERSION = 3
MAX_AGENTS = 10_000
MAX_STEP = 1 << 40
MAX_BYTES = 4 << 20

# -- the law (docs/model.md, steps 5-7), plain floats ---------------------------------------


def sigma(z: float, eps: float) -> float:
    return (math.sqrt(1.0 + eps * (z * z)) - 1.0) / eps


def rho(a: float, h: float) -> float:
    if a < h:
        return 1.0
    if a <= 1.0:
        return 0.5 * (1.0 + math.cos(math.pi * (a - h) / (1.0 - h)))
    return 0.0


def bump(s: float, d_min: float, d_max: float, p: float) -> float:
    if not d_min < s < d_max:
        return 0.0
    lam = 2.0 * (s - 0.5 * (d_min + d_max)) / (d_max - d_min)
    lam2 = lam * lam
    if 1.0 - lam2 <= 0.0:  # rounding, a float step inside a bound: the limit
        return 0.0
    try:
        return math.exp(-((lam2 / (1.0 - lam2)) ** p))
    except OverflowError:  # the power overflows: exp(-inf) is 0
        return 0.0


class Law:
    def __init__(self, params: dict, ts: float, dim: int) -> None:
        self.p = dict(params)  # every parameter, as the join reply gave them
        self.ts = ts
        self.dim = dim
        self.d: dict[int, float] = {}  # d_ij
        self.dhat: dict[int, float] = {}  # dhat_ji
        self.sigma_r = sigma(self.p["r"], self.p["eps"])

    def step(self, x, v, pinned, nb, nx, nv) -> list[float]:
        p, dim = self.p, self.dim
        u = [0.0] * dim
        dists = []
        for j, xj, vj in zip(nb, nx, nv, strict=True):
            if j not in self.d:  # step 5: first sight
                self.d[j] = p["d0"]
                self.dhat[j] = p["d0"]
            d = self.d[j]
            rel = [x[c] - xj[c] for c in range(dim)]
            ss = 0.0
            for c in range(dim):
                ss += rel[c] * rel[c]
            dist = math.sqrt(ss)
            dists.append(dist)
            if dist == 0.0:  # D = 0: no direction, so no term and no negotiation
                continue
            mag = 6.0 * p["k_c"] * (d**6 / dist**13 - 1.0 / dist**7)
            w = p["k_a"] * rho(sigma(dist, p["eps"]) / self.sigma_r, p["h"])
            for c in range(dim):  # step 6: cohesion + alignment
                u[c] += (mag / dist) * rel[c] + w * (vj[c] - v[c])
        if p["negotiate"]:  # step 7, after the command
            for j, dist in zip(nb, dists, strict=True):
                if dist == 0.0:
                    continue
                dh = self.dhat[j] + (self.ts / p["tau"]) * (dist - self.dhat[j])
                vb = bump(dh, p["d_min"], p["d_max"], p["p"]) if p["bump"] else 1.0
                self.d[j] = self.d[j] - self.ts * p["k_d"] * vb * (self.d[j] - dh)
                self.dhat[j] = dh
        if pinned:  # step 6: navigation of a pinned agent
            for c in range(dim):
                u[c] = u[c] - (p["k_nx"] * (x[c] - p["x_r"][c]) + p["k_nv"] * (v[c] - p["v_r"][c]))
        return u


# -- the wire (docs/protocol.md) ------------------------------------------------------------


class Refused(ValueError):
    pass


def decode(payload: bytes, types: tuple[str, ...]) -> dict:
    if len(payload) > MAX_BYTES:
        raise Refused("too large")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:
        raise Refused(f"not msgpack: {type(e).__name__}") from None
    if not isinstance(msg, dict):
        raise Refused("not a map")
    if msg.get("v") != VERSION:
        raise Refused(f"schema version {msg.get('v')!r}")
    if msg.get("type") not in types:
        raise Refused(f"type {msg.get('type')!r}")
    return msg


def is_int(val, lo: int, hi: int) -> bool:
    return type(val) is int and lo <= val < hi


def is_vec(val, dim: int) -> bool:
    return (
        type(val) is list
        and len(val) == dim
        and all(type(c) in (int, float) and math.isfinite(c) for c in val)
    )


def check_beacon(msg: dict, my_id: int, dim: int) -> None:
    if not is_int(msg.get("id"), 0, MAX_AGENTS) or msg["id"] != my_id:
        raise Refused("id")
    if not is_int(msg.get("step"), 0, MAX_STEP):
        raise Refused("step")
    if msg["type"] == "end":
        if type(msg.get("reason")) is not str:
            raise Refused("reason")
        return
    if not is_vec(msg.get("x"), dim) or not is_vec(msg.get("vel"), dim):
        raise Refused("x or vel")
    if type(msg.get("pinned")) is not bool:
        raise Refused("pinned")
    nb = msg.get("nb")
    if type(nb) is not list or not all(is_int(j, 0, MAX_AGENTS) for j in nb):
        raise Refused("nb")
    if any(a >= b for a, b in zip(nb, nb[1:], strict=False)) or my_id in nb:
        raise Refused("nb order")
    for name in ("nx", "nv"):
        rows = msg.get(name)
        if type(rows) is not list or len(rows) != len(nb) or not all(is_vec(r, dim) for r in rows):
            raise Refused(name)
    # version 3: obstacles (bx, bv) and a moving reference (xr, vr); this agent implements
    # the open-space law only, so it refuses a beacon that asks for more
    if msg.get("bx") != [] or msg.get("bv") != [] or "xr" in msg:
        raise Refused("obstacles or a moving target: not implemented by this agent")


def zenoh_config(endpoints: list[str]) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


class ForeignAgent:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.root = f"flock/{args.run_id}"
        self.law: Law | None = None  # built from the join reply
        self.dim = 0
        self.joined = False
        self.id: int | None = None
        self.last_step = -1
        self.done = threading.Event()
        self.end_reason: str | None = None
        self.world_gone_at: float | None = None
        self.rejected = 0
        self.steps_done = 0
        self.lock = threading.Lock()
        self.log = open(args.log, "w") if args.log else None  # noqa: SIM115

    def write(self, **event) -> None:
        if self.log is not None:
            self.log.write(json.dumps(event) + "\n")
            self.log.flush()

    def on_world(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        self.world_gone_at = None if alive else time.monotonic()

    def on_beacon(self, sample: zenoh.Sample) -> None:
        if not self.joined:
            return  # beacons come only after the join: nothing to read yet
        try:
            msg = decode(sample.payload.to_bytes(), ("beacon", "end"))
            check_beacon(msg, self.id, self.dim)
        except Refused as e:
            with self.lock:
                self.rejected += 1
                if self.rejected == 1:
                    print(f"foreign agent: refused a beacon: {e}", file=sys.stderr, flush=True)
            return
        with self.lock:
            if msg["type"] == "end":
                self.end_reason = msg["reason"]
                self.write(end=msg)
                self.done.set()
                return
            k = msg["step"]
            if k <= self.last_step:
                return  # a duplicate or an old beacon
            self.last_step = k
            u = self.law.step(msg["x"], msg["vel"], msg["pinned"], msg["nb"], msg["nx"], msg["nv"])
            self.cmd_pub.put(
                msgpack.packb(
                    {"v": VERSION, "type": "command", "step": k, "id": self.id, "u": u},
                    use_bin_type=True,
                )
            )
            ids = sorted(self.law.d)
            tel = {
                "v": VERSION,
                "type": "telemetry",
                "step": k + 1,  # the memory at the start of step k + 1
                "id": self.id,
                "nb": ids,
                "d": [self.law.d[j] for j in ids],
                "dhat": [self.law.dhat[j] for j in ids],
            }
            if self.steps_done % 100 == 0:  # the parameters now and then
                tel["params"] = self.law.p
            self.steps_done += 1
            self.tel_pub.put(msgpack.packb(tel, use_bin_type=True))
            self.write(beacon=msg, u=u, telemetry=tel)

    def declare(self, session: zenoh.Session, i: int) -> None:
        """Publishers and the beacon subscription, before the presence token."""
        self.id = i
        self.cmd_pub = session.declare_publisher(f"{self.root}/command/{i}")
        self.tel_pub = session.declare_publisher(f"{self.root}/telemetry/{i}")
        self.beacon_sub = session.declare_subscriber(f"{self.root}/beacon/{i}", self.on_beacon)

    def join(self, session: zenoh.Session, want: int | None) -> int:
        nonce = uuid.uuid4().hex
        payload = msgpack.packb(
            {"v": VERSION, "type": "join", "id": want, "r": None, "nonce": nonce},
            use_bin_type=True,
        )
        deadline = time.monotonic() + self.args.join_timeout
        while time.monotonic() < deadline:
            key = f"{self.root}/join/{'auto' if want is None else want}"  # protocol.md 5
            for reply in session.get(key, payload=payload, timeout=1.0):
                if reply.ok is None:
                    continue
                try:
                    msg = decode(reply.ok.payload.to_bytes(), ("join_reply",))
                except Refused:
                    continue
                if msg.get("nonce") != nonce or type(msg.get("ok")) is not bool:
                    continue
                self.write(join_reply=msg)
                if not msg["ok"]:
                    print(f"foreign agent: refused: {msg.get('reason')}", flush=True)
                    raise SystemExit(3)
                if msg.get("role") != "honest":
                    print(f"foreign agent: role {msg.get('role')!r} not implemented", flush=True)
                    raise SystemExit(6)
                if msg["params"].get("trust"):  # protocol.md 5: refuse what it does not run
                    print("foreign agent: the trust extension is not implemented", flush=True)
                    raise SystemExit(6)
                world = msg["world"]
                self.dim = world["dim"]
                self.law = Law(msg["params"], world["ts"], self.dim)
                return msg["id"]
            time.sleep(0.2)  # back off, then ask again with the same nonce
        print("foreign agent: no world answered", flush=True)
        raise SystemExit(5)

    def run(self) -> int:
        args = self.args
        session = zenoh.open(zenoh_config(args.connect))
        try:
            live = session.liveliness()
            keep = [
                live.declare_subscriber(f"{self.root}/presence/world", self.on_world, history=True)
            ]
            want = None if args.id == "auto" else int(args.id)
            if want is not None:
                self.declare(session, want)
            i = self.join(session, want)
            if want is None:
                self.declare(session, i)
            with self.lock:
                self.joined = True
            keep.append(live.declare_token(f"{self.root}/presence/agent/{i}"))
            print(f"foreign agent joined run {args.run_id} as agent {i}", flush=True)
            while not self.done.wait(0.2):
                gone = self.world_gone_at
                if gone is not None and time.monotonic() - gone > 5.0:
                    print("foreign agent: the world vanished", flush=True)
                    return 4
            print(
                f"foreign agent: run ended ({self.end_reason}) after step {self.last_step}, "
                f"{self.rejected} rejected",
                flush=True,
            )
            del keep
            return 0
        finally:
            session.close()
            if self.log is not None:
                self.log.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--connect", action="append", required=True, help="router endpoint")
    p.add_argument("--run-id", required=True)
    p.add_argument("--id", default="auto")
    p.add_argument("--join-timeout", type=float, default=30.0)
    p.add_argument("--log")
    return ForeignAgent(p.parse_args()).run()


if __name__ == "__main__":
    sys.exit(main())
