"""How every process joins the wire: Zenoh configuration, sessions, and clean shutdown.

Every process is a Zenoh *client* of a router (``python -m protocol.router``), with multicast
and gossip scouting off and shared memory off (first messages over shared memory were seen
to vanish), and with room for 16 batches of state and telemetry on a link
(:data:`DATA_LOW_BATCHES`).  ``--connect``, ``--listen`` and ``--zenoh-config FILE`` are the
same on every process, and so are ``--user NAME --password-file FILE`` (authenticate to a
secure router, see :mod:`protocol.security`).
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import logging
import math
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# batches of 64 KB a link may queue for data_low (the state and the telemetry: Drop, see
# docs/protocol.md 1) before a put waits 1 ms and drops.  Zenoh's default is 2: a router
# whose recorder fell behind for some tens of ms dropped telemetry (n = 100, 300 steps:
# 967 and 1,639 telemetry missing; n = 300, 60 steps: 790) where 16 dropped none (0, 0; 0),
# at the same rate.  16 is Zenoh's maximum (with 32 no client could connect to the router);
# the batches are allocated only when a link's queue holds them.
DATA_LOW_BATCHES = 16
CONNECT_TIMEOUT_MS = 15_000  # a client waits this long for its router at start
# s from a stop signal to a forced exit with every thread's traceback on stderr
# (``faulthandler``): a process that does not stop on SIGTERM within this long is stuck, and
# says where, rather than being killed silently (docker/compose.yaml gives the world and the
# agents 15 s before SIGKILL, which leaves no trace; spawn stops everything within 2 s)
STOP_WATCHDOG = 10.0


def add_transport_args(parser: argparse.ArgumentParser, router: bool = False) -> None:
    """--connect / --listen / --zenoh-config / --run-id, shared by every process."""
    g = parser.add_argument_group("transport")
    if not router:
        g.add_argument(
            "--connect",
            action="append",
            metavar="ENDPOINT",
            help=f"router endpoint to connect to, repeatable (default {DEFAULT_ENDPOINT})",
        )
    g.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable"
        + (f" (default: the --zenoh-config file's, else {DEFAULT_ENDPOINT})" if router else ""),
    )
    g.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh JSON5 config file, applied first (TLS, ACL, ...); flags override it",
    )
    if not router:
        g.add_argument("--user", help="authenticate to the router as this user (secure mode)")
        g.add_argument(
            "--password-file",
            metavar="FILE",
            help="the --user's password: the first line of this file",
        )


def seconds(text: str) -> float:
    """An argparse type: a duration in seconds, finite and > 0 (a timeout of 0 or less
    would end a wait before it began)."""
    try:
        val = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (math.isfinite(val) and val > 0):
        raise argparse.ArgumentTypeError(f"must be a number of seconds > 0, got {text}")
    return val


class ZenohConfigError(ValueError):
    """A Zenoh config file or endpoint that Zenoh refuses (the message names the flag)."""


def zenoh_reason(e: Exception) -> str:
    """Zenoh's error message without the Rust source locations in it (at its end, or inside
    the brackets of a nested error: a router's port in use)."""
    return re.sub(r" at \S+?\.rs:\d+\.?", "", str(e).strip())


IP_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws")  # the protocols whose address is host:port


def endpoint_address(endpoint: str) -> tuple[str, str, int | None] | None:
    """(protocol, host, port) of an IP protocol's Zenoh endpoint (``tls/[::1]:7447#...``: the
    host without its brackets; port None when the address has none); None for the other
    protocols (``unixsock-stream/...``)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in IP_PROTOCOLS:
        return None
    address = rest.split("?", 1)[0].split("#", 1)[0]
    host, colon, port = address.rpartition(":")
    if not colon or not port.isdigit():
        return proto, address.strip("[]"), None
    return proto, host.strip("[]"), int(port)


def make_config(
    mode: str = "client",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    config_file: str | None = None,
    extra: dict[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config for this project's processes (see the module docstring).  A config
    file Zenoh cannot read or an endpoint it cannot parse raises :class:`ZenohConfigError`
    naming the flag."""
    try:
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    except zenoh.ZError as e:
        raise ZenohConfigError(f"--zenoh-config {config_file}: {zenoh_reason(e)}") from None
    for flag, endpoints in (("--connect", connect), ("--listen", listen)):
        for endpoint in endpoints or ():
            try:
                zenoh.Config().insert_json5("connect/endpoints", json.dumps([endpoint]))
            except zenoh.ZError:
                raise ZenohConfigError(
                    f"{flag} {endpoint}: not a Zenoh endpoint (<protocol>/<address>, such as "
                    f"{DEFAULT_ENDPOINT})"
                ) from None
            address = endpoint_address(endpoint)
            if address is not None and address[2] is None:  # Zenoh takes it, then waits
                raise ZenohConfigError(
                    f"{flag} {endpoint}: no port (<protocol>/<host>:<port>, such as "
                    f"{DEFAULT_ENDPOINT})"
                )
    conf.insert_json5("mode", json.dumps(mode))
    if mode == "client":
        conf.insert_json5("connect/endpoints", json.dumps(connect or [DEFAULT_ENDPOINT]))
        # keep trying for a while when the router is not up yet, instead of failing at once
        conf.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
        conf.insert_json5(
            "connect/retry", "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}"
        )
    elif connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif mode == "client":
        conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    conf.insert_json5("transport/link/tx/queue/size/data_low", str(DATA_LOW_BATCHES))
    if mode == "router":
        conf.insert_json5("transport/unicast/max_sessions", "10000")
        conf.insert_json5("transport/unicast/max_links", "4")
    for key, val in (extra or {}).items():
        conf.insert_json5(key, json.dumps(val))
    return conf


@dataclass(frozen=True)
class Qos:
    """How one kind of message travels: Zenoh congestion control, priority, express."""

    congestion: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool = False

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``declare_publisher``, ``put`` and ``reply``."""
        return {
            "congestion_control": self.congestion,
            "priority": self.priority,
            "express": self.express,
        }


_CC, _P = zenoh.CongestionControl, zenoh.Priority

# Every publisher, put and reply of the project takes its QoS from this one table
# (docs/protocol.md, section 1, says why for each row).  BLOCK: a full queue waits for room
# (never dropped; Zenoh closes a link blocked for 5 s); DROP: a full queue drops the message
# (Zenoh's default).  Priorities are separate queues: the lockstep's messages never wait
# behind a burst of state or telemetry.
QOS: dict[str, Qos] = {
    # lockstep: a lost beacon or command is a missed step (the run is no longer the
    # in-process run); one of each per agent per step, so a blocked queue drains at once
    "beacon": Qos(_CC.BLOCK, _P.INTERACTIVE_HIGH),
    "command": Qos(_CC.BLOCK, _P.INTERACTIVE_HIGH),
    "join": Qos(_CC.BLOCK, _P.INTERACTIVE_HIGH),  # join replies
    # realtime: the world never waits; an agent that does not read gets the newest
    "beacon_realtime": Qos(_CC.DROP, _P.INTERACTIVE_HIGH),
    # once per run, and read by every peer: never dropped
    "lifecycle": Qos(_CC.BLOCK, _P.DATA_HIGH),
    "summary": Qos(_CC.BLOCK, _P.DATA_HIGH),
    # for the recorder: it must never slow the world nor the agents; what is dropped is
    # counted (steps_missing, telemetry_missing in its summary)
    "state": Qos(_CC.DROP, _P.DATA_LOW),
    "telemetry": Qos(_CC.DROP, _P.DATA_LOW),
    # spawn's progress bar, ~10 Hz: the next one replaces a lost one
    "progress": Qos(_CC.DROP, _P.BACKGROUND),
}


def qos(kind: str) -> dict[str, Any]:
    """The QoS keyword arguments of one message kind (a key of :data:`QOS`)."""
    return QOS[kind].kwargs()


def publisher(session: zenoh.Session, key: str, kind: str) -> zenoh.Publisher:
    """A publisher on ``key`` for messages of ``kind``, with that kind's QoS."""
    return session.declare_publisher(key, **qos(kind))


def config_from_args(args: argparse.Namespace, mode: str = "client") -> zenoh.Config:
    extra = {}
    user, pw_file = getattr(args, "user", None), getattr(args, "password_file", None)
    if user or pw_file:
        if not (user and pw_file):  # refused as a bad configuration is: one line, exit 2
            raise ZenohConfigError("--user and --password-file go together")
        try:
            with open(pw_file) as f:
                password = f.readline().rstrip("\r\n")
        except (OSError, UnicodeDecodeError) as e:
            why = e.strerror if isinstance(e, OSError) else "not text"
            raise ZenohConfigError(f"--password-file {pw_file}: cannot read it ({why})") from None
        from protocol.security.names import pinned, session_zid

        extra = {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password}
        if pinned(user):  # the one session the ACL allows this user (protocol.security)
            extra["id"] = session_zid(user, password)
    return make_config(
        mode=mode,
        connect=getattr(args, "connect", None),
        listen=getattr(args, "listen", None),
        config_file=getattr(args, "zenoh_config", None),
        extra=extra,
    )


def open_session(conf: zenoh.Config, what: str, hint: str = "") -> zenoh.Session:
    """Open a session, turning Zenoh's failure into a one-line error (``hint``: its likely
    causes, after it)."""
    try:
        return zenoh.open(conf)
    except Exception as e:
        raise SystemExit(f"{what}: cannot open a Zenoh session: {zenoh_reason(e)}{hint}") from None


def has_credentials(args: argparse.Namespace) -> bool:
    """Whether the process authenticates (``--zenoh-config`` or ``--user``): a secure
    router's refusals are then a likely cause of what fails."""
    return bool(getattr(args, "zenoh_config", None) or getattr(args, "user", None))


def _session_hint(args: argparse.Namespace) -> str:
    """What a client's failed session most likely means, from its flags."""
    where = ", ".join(getattr(args, "connect", None) or [DEFAULT_ENDPOINT])
    if has_credentials(args):
        return (
            f" (is the router at {where} up? A secure router also refuses a session without "
            "valid credentials or certificate, and a second session of a user already "
            "connected; its log names the refusal)"
        )
    return f" (is a router listening at {where}?)"


# Zenoh's runtimes for the project's own processes (agents, the world, the recorder, the
# floor's echo processes and driver): every runtime handed over to one application thread,
# where Zenoh's defaults run five runtimes (two receiving threads) that wake each other for
# every message.  Safe because zenoh-python runs our callbacks on Python threads of their own
# (``handlers.Callback``'s default ``indirect=True``), so a put that blocks on a full queue
# never holds the one thread that drains it.  Not for the router: it forwards blocking
# messages from Zenoh's own threads, and keeps Zenoh's defaults.  Measured on 2 cores
# (2026-12-15, lockstep steps/s against one thread per runtime in agents and the recorder
# only, runs alternated): n = 30 +20 % (141, 146, 165 -> 171, 174, 209), n = 7 +0 to 10 %,
# n = 100 about the same, n = 300 +6 % (one run each); the echo floor at n = 30 about the
# same.  (The router on one thread too gave more, n = 30 203 against 188, but it is not safe
# as said.)  Before it: one thread per runtime, +6 % at n = 100 over Zenoh's defaults.
# A ZENOH_RUNTIME set by the user wins.
LEAN_RUNTIME = (
    "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), "
    "net: (handover: app), acc: (handover: app))"
)


def lean_runtime() -> None:
    """Use :data:`LEAN_RUNTIME` unless ZENOH_RUNTIME is set; call before the first session."""
    os.environ.setdefault("ZENOH_RUNTIME", LEAN_RUNTIME)


def serve(args: argparse.Namespace, what: str, body: Callable[[zenoh.Session], int]) -> int:
    """Open this process's session, run ``body`` in it, and always close it (a zenoh-python
    process with callback subscribers hangs at exit otherwise)."""
    try:
        conf = config_from_args(args)
    except ZenohConfigError as e:  # a refused configuration: one line, exit code 2
        print(f"{what}: {e}", file=sys.stderr)
        return 2
    session = open_session(conf, what, _session_hint(args))
    try:
        return body(session)
    finally:
        session.close()


def process_main(
    what: str,
    label: str,
    args: argparse.Namespace,
    make: Callable[..., Any],
    watchdog: float = STOP_WATCHDOG,
) -> int:
    """The shared main of the world, agent and recorder processes: log as ``label``, build
    the process object (a refused configuration is one line and exit code 2), stop cleanly on
    SIGINT and SIGTERM (or exit, saying where it was stuck, ``watchdog`` s after), run it."""
    from protocol.config import ConfigError

    log = setup_logging(label, args.log_level)
    try:
        proc = make(args, log)
    except (ConfigError, ValueError) as e:
        print(f"{what}: {e}", file=sys.stderr)
        return 2
    proc.stop.install(watchdog)
    return proc.run()


class Stopper:
    """A stop flag set by SIGINT or SIGTERM (or by code), to wait on with a timeout.

    The signal handler sets no Event itself: Python runs it in the main thread between two
    bytecodes, and when those were inside one of the same Events' methods (``wait``,
    ``clear``: the world clears and waits on ``all_in`` every step), setting it there would
    take the lock that thread already holds, and the process would never stop (most likely
    why a world ignored compose's SIGTERM for 15 s in CI; a loop doing only ``clear`` and
    ``wait`` hung on 18 of 40 SIGTERMs).  The handler writes a byte to a pipe instead, and a
    thread of ours sets the Events.
    """

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None
        self.signalled_at: float | None = None  # time.monotonic() of the first signal
        self._also: list[threading.Event] = []
        self._watchdog: float | None = None
        self._wake_w: int | None = None

    def also(self, event: threading.Event) -> None:
        """Set ``event`` too whenever this stops (for a loop that waits on other things)."""
        self._also.append(event)

    def install(self, watchdog: float | None = None) -> Stopper:
        """Handle SIGINT and SIGTERM; with ``watchdog``, the first of them also arms a forced
        exit (code 1, every thread's traceback on stderr) that many seconds later."""
        self._watchdog = watchdog
        r, w = os.pipe()
        os.set_blocking(w, False)
        self._wake_w = w
        threading.Thread(target=self._relay, args=(r,), name="stop signal", daemon=True).start()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, _frame: Any) -> None:
        # no lock here (see the class docstring): attributes, a C call and a write
        if self.signal is None:
            self.signalled_at = time.monotonic()
            if self._watchdog is not None:
                faulthandler.dump_traceback_later(self._watchdog, exit=True)
        self.signal = signum
        try:
            os.write(self._wake_w, b"\0")
        except BlockingIOError:  # the pipe is full of earlier signals: one is enough
            pass

    def _relay(self, r: int) -> None:
        while os.read(r, 64):
            self.set()

    def set(self) -> None:
        self.event.set()
        for e in self._also:
            e.set()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float | None) -> bool:
        return self.event.wait(timeout)


def _log_format(name: str) -> str:
    return f"%(asctime)s {name} %(levelname)s %(message)s"


def setup_logging(name: str, level: str = "INFO") -> logging.Logger:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=_log_format(name),
        datefmt="%H:%M:%S",
    )
    return logging.getLogger(name)


def relabel_logging(name: str) -> None:
    """Log as ``name`` from now on (an ``--id auto`` agent, once it has its id: its lines
    said ``agent[auto]`` to the end, whichever of several agents wrote them)."""
    for handler in logging.getLogger().handlers:
        handler.setFormatter(logging.Formatter(_log_format(name), datefmt="%H:%M:%S"))
