#!/usr/bin/env python
"""The transport's floor for lockstep: a driver and n echo processes over Zenoh, no law.

Each round the driver publishes one beacon (a real one, six neighbours) on each echo process's
own key and waits for every answer, as the world does in lockstep; an echo process answers
from its callback with a command-sized message and runs nothing else.  The rounds per second
are what Zenoh and n + 2 processes cost on this machine before any of the project's Python:
``tools/bench.py`` prints them beside the lockstep figures ("where the time goes").

Same transport settings as the run (``protocol.transport.make_config``, a router on loopback,
echo processes and the driver with ``lean_runtime`` as agents and the world, the lockstep's QoS
``protocol.transport.QOS`` for beacons and commands: nothing is dropped); echo processes are
forked, and every child dies with the driver.

    python tools/floor.py --n 30 --rounds 1000
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import zenoh  # noqa: E402  (imported once, then forked, as spawn does)

from protocol import messages as m  # noqa: E402
from protocol.interrupt import die_with_parent, exit_with  # noqa: E402
from protocol.parser import Parser  # noqa: E402
from protocol.transport import lean_runtime, make_config, publisher  # noqa: E402
from tools.spawn import free_port, wait_port  # noqa: E402

KEY = "floor/{pid}/{kind}/{i}"


def _child(body: object) -> int:
    """Fork a child that runs ``body()`` until killed; returns its pid."""
    pid = os.fork()
    if pid == 0:
        try:
            die_with_parent()
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            body()  # type: ignore[operator]
        finally:
            os._exit(0)
    return pid


def _router(endpoint: str) -> None:
    with zenoh.open(make_config("router", listen=[endpoint])):
        signal.pause()


def _echo(endpoint: str, root: int, i: int) -> None:
    lean_runtime()
    answer = m.command(0, i, [0.1, -0.2])
    with zenoh.open(make_config("client", connect=[endpoint])) as s:
        pub = publisher(s, KEY.format(pid=root, kind="c", i=i), "command")
        s.declare_subscriber(KEY.format(pid=root, kind="b", i=i), lambda sample: pub.put(answer))
        signal.pause()


def measure(n: int, rounds: int, timeout: float = 60.0) -> float:
    """Rounds per second of n echo processes; every child is killed before it returns.

    Once per process: Zenoh's runtime starts with this process's first session, and children
    forked after that get a runtime without threads (``tools/bench.py`` runs this script).
    """
    root = os.getpid()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    kids = [_child(lambda: _router(endpoint))]
    try:

        def router_alive() -> bool:  # not someone else's listener on a port taken meanwhile
            return os.waitpid(kids[0], os.WNOHANG) == (0, 0)

        if not wait_port(endpoint, 10.0, router_alive) or not router_alive():
            raise RuntimeError("the router did not start")
        kids += [_child(lambda i=i: _echo(endpoint, root, i)) for i in range(n)]
        nb = [1, 2, 3, 4, 5, 6]
        beacon = m.beacon(
            0, 0, [0.1, 0.2], [0.0, 0.1], False, nb, [[5.0, 6.0]] * 6, [[0.1, 0.2]] * 6
        )
        got, lock, done = [0], threading.Lock(), threading.Event()

        def on_answer(_sample: zenoh.Sample) -> None:
            with lock:
                got[0] += 1
                if got[0] >= n:
                    done.set()

        lean_runtime()  # the driver as the world (after the router's fork: it keeps Zenoh's)
        with zenoh.open(make_config("client", connect=[endpoint])) as s:
            s.declare_subscriber(KEY.format(pid=root, kind="c", i="*"), on_answer)
            pubs = [publisher(s, KEY.format(pid=root, kind="b", i=i), "beacon") for i in range(n)]

            def one_round(wait: float) -> bool:
                with lock:
                    got[0] = 0
                    done.clear()
                for p in pubs:
                    p.put(beacon)
                return done.wait(wait)

            # warm up: until every echo process answers (they start and connect meanwhile)
            deadline = time.monotonic() + timeout
            while not one_round(1.0):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"not all {n} echo processes answered in {timeout} s")
            for _ in range(20):
                one_round(1.0)
            t0 = time.perf_counter()
            for k in range(rounds):
                if not one_round(5.0):
                    raise RuntimeError(f"round {k}: an echo process did not answer in 5 s")
            return rounds / (time.perf_counter() - t0)
    finally:
        for pid in kids:
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="tools/floor.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=7, help="echo processes (default %(default)s)")
    p.add_argument("--rounds", type=int, default=1000, help="timed rounds (default %(default)s)")
    args = p.parse_args(argv)
    if args.n < 1 or args.rounds < 1:
        p.error("--n and --rounds must be at least 1")
    print(f"rounds/s {measure(args.n, args.rounds):.1f}")
    return 0


if __name__ == "__main__":
    exit_with(main)
