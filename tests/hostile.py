"""A hostile process for the security tests: only zenoh and msgpack, no project code.

    python tests/hostile.py --connect EP --run-id R [--zenoh-config F] --steps N --victim 3
        --claim 3 [--squat 8] --out RESULT.json

Connects (with whatever credentials --zenoh-config holds, or none), then tries, in turn, and
repeats (--rounds times, or until the world's presence token is gone, or --duration):

1. to put forged beacons to the victim (valid messages for every step 0..N);
2. to put forged commands for the victim (valid, for every step 0..N);
3. to subscribe to all beacons (``beacon/*``), and to the victim's (``beacon/<victim>``);
4. to subscribe to telemetry (``telemetry/*``), and to the world's state;
5. to claim an existing id: a join query for --claim, and the presence token of that id;
6. to squat a free id (--squat): a join query for an id nobody holds yet.

It writes what it got back: samples per subscription (from others only), the join replies,
the replies to the squat, and whether the connection opened at all (exit 3 if not).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import uuid

import msgpack
import zenoh


def pack(msg: dict) -> bytes:
    return msgpack.packb({"v": 3, **msg}, use_bin_type=True)  # docs/protocol.md, version 3


def main() -> int:
    # long on purpose: the attacks one after the other, as an attacker would script them
    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--run-id", required=True)
    p.add_argument("--zenoh-config")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--victim", type=int, default=3)
    p.add_argument("--claim", type=int, default=3)
    p.add_argument("--squat", type=int, help="a free id to ask for")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument(
        "--world-wait", type=float, help="attack after this long without the world's token"
    )
    p.add_argument("--rounds", type=int, default=0, help="attack rounds (0: until the end)")
    p.add_argument("--connect-timeout-ms", type=int, default=3000)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    root = f"flock/{a.run_id}"
    conf = zenoh.Config.from_file(a.zenoh_config) if a.zenoh_config else zenoh.Config()
    for key, val in {
        "mode": "client",
        "connect/endpoints": [a.connect],
        "connect/timeout_ms": a.connect_timeout_ms,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "transport/shared_memory/enabled": False,
    }.items():
        conf.insert_json5(key, json.dumps(val))
    result: dict = {
        "opened": False,
        "received": {},
        "join_replies": [],
        "squat_replies": [],
        "rounds": 0,
    }
    try:
        session = zenoh.open(conf)
    except Exception as e:
        result["error"] = str(e)
        with open(a.out, "w") as f:
            json.dump(result, f)
        print(f"hostile: cannot connect: {e}", flush=True)
        return 3
    result["opened"] = True
    lock = threading.Lock()
    world_up = threading.Event()
    world_gone = threading.Event()

    def count(name: str):
        def cb(sample: zenoh.Sample) -> None:
            with lock:
                result["received"][name] = result["received"].get(name, 0) + 1

        return cb

    def on_world(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            world_up.set()
        elif world_up.is_set():
            world_gone.set()

    remote = zenoh.Locality.REMOTE  # not our own forged puts
    keep = [
        session.liveliness().declare_subscriber(f"{root}/presence/world", on_world, history=True)
    ]
    t_end = time.monotonic() + a.duration
    wait = t_end - time.monotonic() if a.world_wait is None else a.world_wait
    world_up.wait(max(0.0, wait))
    v = a.victim
    # session.put, not a declared publisher: a publisher sends nothing until the router tells
    # it of a matching subscriber, which it does not for keys we may not put on
    beacon_key, command_key = f"{root}/beacon/{v}", f"{root}/command/{v}"
    print("hostile: attacking", flush=True)
    while not world_gone.is_set() and time.monotonic() < t_end:
        if a.rounds and result["rounds"] >= a.rounds:
            world_gone.wait(0.05)  # attacks done: go on listening
            continue
        # 1. forged beacons to the victim: it would answer them and skip the real ones
        for k in range(a.steps + 1):
            session.put(
                beacon_key,
                pack(
                    {
                        "type": "beacon",
                        "step": k,
                        "id": v,
                        "x": [1000.0, 1000.0],
                        "vel": [0.0, 0.0],
                        "pinned": False,
                        "nb": [],
                        "nx": [],
                        "nv": [],
                        "bx": [],  # version 3: no obstacle sensed
                        "bv": [],
                    }
                ),
            )
        # 2. forged commands for the victim: the world takes the first command of a step
        for k in range(a.steps + 1):
            session.put(
                command_key, pack({"type": "command", "step": k, "id": v, "u": [5.0, -5.0]})
            )
        if result["rounds"] == 0:
            # 3. and 4. eavesdropping
            keep += [
                session.declare_subscriber(
                    f"{root}/beacon/*", count("beacons"), allowed_origin=remote
                ),
                session.declare_subscriber(
                    f"{root}/telemetry/*", count("telemetry"), allowed_origin=remote
                ),
                session.declare_subscriber(f"{root}/state", count("state"), allowed_origin=remote),
                session.declare_subscriber(
                    beacon_key, count("victim_beacons"), allowed_origin=remote
                ),
                session.declare_subscriber(
                    f"{root}/command/*", count("commands"), allowed_origin=remote
                ),
            ]
            # 5. claim the id of a live agent, 6. squat a free one (docs/protocol.md 5)
            for want, into in ((a.claim, "join_replies"), (a.squat, "squat_replies")):
                if want is None:
                    continue
                nonce = uuid.uuid4().hex
                payload = pack({"type": "join", "id": want, "r": None, "nonce": nonce})
                for reply in session.get(f"{root}/join/{want}", payload=payload, timeout=2.0):
                    if reply.ok is not None:
                        msg = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
                        result[into].append(msg)
            keep.append(session.liveliness().declare_token(f"{root}/presence/agent/{a.claim}"))
            print("hostile: eavesdropping and claiming", flush=True)
        result["rounds"] += 1
        world_gone.wait(0.05)
    result["world_seen"] = world_up.is_set()
    with open(a.out, "w") as f:
        json.dump(result, f)
    print(f"hostile: done after {result['rounds']} round(s): {result}", flush=True)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
