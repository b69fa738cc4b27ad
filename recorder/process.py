"""The recorder process: ``python -m recorder --run-id R [scenario flags] [--out F.rrd]``.

Subscribes to everything of its run, assembles each step from the world's true state and the
agents' telemetry, computes the metrics with :mod:`world.metrics` (the module the in-process
runner uses) and writes them with :class:`recorder.rrd.RunRecorder`.  At the end of the run it
publishes a summary (for ``tools/spawn.py``) and closes the file cleanly; SIGTERM does too.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import gc
import logging
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import zenoh

from protocol import messages as m
from protocol.config import ConfigError
from protocol.keys import Keys
from protocol.parser import Parser
from protocol.transport import (
    Stopper,
    add_transport_args,
    lean_runtime,
    process_main,
    qos,
    seconds,
    serve,
)
from recorder.rrd import FOOTER_MAX_STEPS, RunRecorder
from runconfig import cli, draws
from runconfig.outputs import free_path, output_dir, output_file
from runconfig.run import RunConfig, config_differences
from runconfig.stream import add_stream_args, check_stream_args
from world.metrics import Bounds, RunSummary, step_metrics, steps_metrics
from world.physics import sense

LAG = 5  # a step is written once the state LAG steps later has arrived, complete or not,
GRACE = 1.0  # ... and this many seconds have passed since its own state came (agents lag)
COALESCE = 0.01  # s the main thread waits between two passes over the inbox
# A backlog (the recorder fell behind, a load burst on the machine) is written as it is read,
# this many messages at a time.  Read whole, its decoded messages were all alive at once, and
# Python keeps the arenas they took while a few live objects remain in each: after a 30 s
# burst at n = 30, 49 arenas of 1 MiB where 30 held the same live bytes (2026-12-19).
DRAIN_MAX = 256
INBOX = 20_000  # messages queued for the main thread at most; beyond, the newest are dropped
# ... and bytes: 20,000 telemetry batches of 100 agents would be 1.9 GB (95 KB each)
INBOX_BYTES = 256 * 2**20
FOOTERS = {"auto": None, "on": True, "off": False}  # --footer: RunRecorder's footer=
# the steps written in one pass over the inbox are measured together: numpy's cost per call is
# shared by the batch (at n = 7, 10 steps cost about 0.4 of 10 steps one at a time, 50 about
# 0.16). At most BATCH steps and BATCH_CELLS cells of each (n, n) array; up to ALONE steps are
# measured one at a time (step_metrics: cheaper for one or two, the same bits)
BATCH = 50
BATCH_CELLS = 1 << 15
ALONE = 2
# Python's cyclic garbage collector: a young generation collected every this many net new
# containers, not 700.  The recorder's decoded messages live for a fraction of a second, and
# with 700 it spent 117 ms in 256 collections in a 4,000-step run at n = 7 (about 30 us a
# step, a tenth of its CPU); 165 ms in 300 steps at n = 100.  With everything alive at start
# frozen (numpy, Rerun, Zenoh: never scanned again) and this threshold: 0 ms, and 15-28 ms
# at n = 100 (three runs).  The agents and the world make almost no garbage (1 collection
# in 4,000 steps).
GC_YOUNG = 50_000
# s from a stop signal to a forced exit with a traceback (protocol.transport.STOP_WATCHDOG):
# its stop writes what is left and closes the file, and docker/compose.yaml gives it 60 s
RECORDER_WATCHDOG = 50.0


def quiet_gc() -> None:
    """Freeze what is alive now out of the garbage collector's sight, and collect the young
    generation only every :data:`GC_YOUNG` net new containers (cycles are still collected)."""
    gc.freeze()
    gc.set_threshold(GC_YOUNG)


class _Pending(NamedTuple):
    """A step written but not yet measured (:meth:`RecorderProcess.measure`)."""

    k: int
    ids: tuple[int, ...]
    state: dict[str, Any]
    trust: bool  # some agent has sent its w_ij by this step
    memories: list[Any]  # each agent's (nb, d, dhat, w) lists from its telemetry, or None


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = Parser(prog="python -m recorder", description=__doc__)
    p.add_argument("--run-id", required=True, help="run to record (keys flock/<run-id>/...)")
    p.add_argument("--record-dir", default="runs", help="directory of recordings (default runs)")
    p.add_argument(
        "--out",
        help="recording path (default <record-dir>/<run-id>.rrd); never overwritten: when it "
        "exists, <stem>-2.rrd, -3, ... is used (a restarted recorder writes a second file)",
    )
    p.add_argument(
        "--inbox",
        type=int,
        default=INBOX,
        help="messages queued at most while the recorder is busy; more are dropped, newest "
        "first, and counted (default %(default)s)",
    )
    add_stream_args(p)
    p.add_argument(
        "--footer",
        choices=list(FOOTERS),
        default="auto",
        help="write Rerun's footer (a manifest of every chunk: random access, `rerun rrd "
        "verify`), which Rerun keeps in memory until the end: auto (default) for runs of at "
        f"most {FOOTER_MAX_STEPS:,} steps, so a long run's memory stays flat; "
        "`rerun rrd optimize` adds one afterwards",
    )
    p.add_argument(
        "--world-timeout",
        type=seconds,
        default=10.0,
        help="seconds to wait for a vanished world before closing (default %(default)s)",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=10,
        help="lower this process's CPU priority by this much (default %(default)s; 0: off)",
    )
    p.add_argument("--log-level", default="INFO")
    add_transport_args(p)
    cli.add_scenario_args(p)
    args = p.parse_args(argv)
    if args.inbox < 1:
        p.error(f"--inbox must be >= 1, got {args.inbox}")
    if not 0 <= args.nice <= 19:
        p.error(f"--nice must be in 0..19 (Linux's nice values above 0), got {args.nice}")
    return args


class RecorderProcess:
    """The recorder on the wire."""

    def __init__(self, args: argparse.Namespace, log: logging.Logger) -> None:
        self.args = args
        self.log = log
        self.sc, self.config = cli.resolve_args(args)
        try:
            self.live = check_stream_args(args)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        self.dim = self.config.dim
        self.keys = Keys(args.run_id)
        self.x_r = np.asarray(self.config.agents[0].x_r, dtype=float)
        self.params = functools.partial(draws.params_for, self.sc, self.config)
        self.bounds = Bounds(self.params)
        want = Path(args.out) if args.out else Path(args.record_dir) / f"{args.run_id}.rrd"
        if args.out:  # refused now, before the run, rather than at the first write
            output_file(args.out, "--out")
        else:
            output_dir(args.record_dir, "--record-dir")
        self.path = free_path(want)
        if self.path != want:
            log.warning("%s exists: recording to %s instead", want, self.path)
        self.stop = Stopper()
        self.rejects = m.RejectLog(log)
        # bounded: a recorder slower than the run drops the newest messages (counted in the
        # summary's `dropped`) rather than growing without limit; lost states are skipped
        self.inbox: queue.Queue[tuple[str, tuple[str, bytes]]] = queue.Queue(maxsize=args.inbox)
        self.dropped = 0
        self._drop_lock = threading.Lock()  # for dropped and inbox_bytes
        self.inbox_bytes = 0  # payload bytes in the inbox
        self.first_k: int | None = None  # the first step this recorder saw (it may join late)
        self.top: tuple[int, float] | None = None  # newest state step seen and when
        self.states: dict[int, dict[str, Any]] = {}
        self.came: dict[int, float] = {}  # when each state came
        # every message that came before this time has been read (the inbox was empty then):
        # steps are judged overdue against it, not against the clock while they are being
        # written, so the time the recorder spends writing never makes a step overdue whose
        # telemetry is waiting in the inbox (None: now, for a recorder driven by hand)
        self.clock: float | None = None
        self.tel: dict[int, dict[int, dict[str, Any]]] = {}
        # each agent's last telemetry: nb, d, dhat, and w (the trust extension's, version 3)
        self.memory: dict[int, tuple[list[int], list[float], list[float], list[float] | None]] = {}
        self.trust_seen = False  # some agent sent its w_ij: the recording has trust
        self.next_k = 0
        # the summary's figures, in constant memory (the steps themselves go to the file)
        self.totals = RunSummary()
        self.counts = {"telemetry_missing": 0, "steps_missing": 0}
        self.end: dict[str, Any] | None = None
        self.mismatch: list[str] = []  # how the world's configuration differs from ours
        self.started = False  # the world's start came (and was checked)
        self.world_gone_at: float | None = None
        self.telemetry_params: dict[int, dict[str, Any]] = {}
        self.rec: RunRecorder | None = None  # opened by run()
        # steps not yet measured, all of the same agents
        self.pending: list[_Pending] = []

    # -- callbacks: queue the bytes; the main thread checks, decodes and does the work ----
    def _queue(self, kind: str, item: tuple[str, bytes]) -> None:
        size = len(item[1])
        with self._drop_lock:
            room = self.inbox_bytes + size <= INBOX_BYTES
            if room:
                self.inbox_bytes += size
        if room:
            try:
                self.inbox.put_nowait((kind, item))
                return
            except queue.Full:
                pass
        with self._drop_lock:
            if room:
                self.inbox_bytes -= size
            self.dropped += 1
            first = self.dropped == 1
        if first:
            self.log.warning(
                "inbox full (%d messages or %d MiB): dropping the newest messages",
                self.inbox.maxsize,
                INBOX_BYTES >> 20,
            )

    def _check_step(self, k: int) -> None:
        """Refuse a step further ahead of the newest state than any world can run."""
        if self.top is None:
            # nothing to compare with yet: the run's length bounds it instead, or telemetry of
            # a far step would stay to the end (the first state purges only the steps below it)
            if k > self.config.steps:
                raise m.ProtocolError(f"step {k} is beyond the run's {self.config.steps}")
            return
        top_k, top_t = self.top
        if k > top_k + (time.monotonic() - top_t + 1.0) * m.MAX_STEP_RATE:
            raise m.ProtocolError(f"step {k} is too far ahead of step {top_k}")

    def on_state(self, sample: zenoh.Sample) -> None:
        self._queue("state", (str(sample.key_expr), sample.payload.to_bytes()))

    def on_telemetry(self, sample: zenoh.Sample) -> None:
        self._queue("telemetry", (str(sample.key_expr), sample.payload.to_bytes()))

    def on_lifecycle(self, sample: zenoh.Sample) -> None:
        self._queue("lifecycle", (str(sample.key_expr), sample.payload.to_bytes()))

    def on_world(self, sample: zenoh.Sample) -> None:
        self.world_gone_at = None if sample.kind == zenoh.SampleKind.PUT else time.monotonic()

    # -- assembling steps -----------------------------------------------------------------
    def receive(self, kind: str, item: tuple[str, bytes]) -> None:
        """One message from the inbox, checked and decoded here, in the main thread's pass
        over many of them (the callbacks only queue the bytes), then passed to :meth:`handle`."""
        key, payload = item
        try:
            if kind == "state":
                msgs = m.decode_state_any(payload, self.dim)  # one or a batch
                for msg in msgs:
                    self._check_step(msg["step"])
                for msg in msgs:
                    if self.top is None or msg["step"] >= self.top[0]:
                        self.top = (msg["step"], time.monotonic())
                    self.handle(kind, msg)
            elif kind == "telemetry":
                msgs = m.decode_telemetry_any(payload, Keys.last_id(key))
                for msg in msgs:
                    self._check_step(msg["step"])
                for msg in msgs:
                    self.handle(kind, msg)
            else:
                msg = m.decode_lifecycle(payload)
                if msg["type"] == "end":
                    self._check_step(msg["step"])
                self.handle(kind, msg)
        except m.ProtocolError as e:
            self.rejects.reject(key, str(e))

    def drain(self, most: int | None = None) -> bool:
        """:meth:`receive` the messages in the inbox until it is empty (True), or ``most`` of
        them (False: more are waiting)."""
        got = 0
        while most is None or got < most:
            try:
                kind, item = self.inbox.get_nowait()
            except queue.Empty:
                return True
            with self._drop_lock:
                self.inbox_bytes -= len(item[1])
            self.receive(kind, item)
            got += 1
        return False

    def read_inbox(self) -> None:
        """One pass of the main loop: every message in the inbox read, and every step they
        complete written.  A backlog is written as it is read, DRAIN_MAX messages at a time,
        so that its decoded messages are never all alive at once (the memory they took is
        kept by the process after them).  Until the inbox is found empty, :attr:`clock`
        keeps the last time it was: no step is judged overdue on a partly read inbox."""
        while not self.drain(DRAIN_MAX):
            self.write_ready()
            if self.stop.is_set():  # a signal, or a run not ours: not after a backlog that
                return  # may never end while the world runs
        self.clock = time.monotonic()  # the inbox was empty: all that came is read
        self.write_ready()

    def handle(self, kind: str, msg: dict[str, Any]) -> None:
        """A checked message, kept for its step (telemetry: one step's)."""
        if kind == "state":
            self._state(msg)
        elif kind == "telemetry":
            self._telemetry(msg)
        else:
            self._lifecycle(msg)

    def _state(self, msg: dict[str, Any]) -> None:
        k = msg["step"]
        if self.first_k is None:  # from the first state seen: step 0, or where we joined
            self.first_k = self.next_k = k
            for old in [j for j in self.tel if j < k]:
                del self.tel[old]
            if k > 0:
                self.log.info("joined run %s at step %d", self.keys.run_id, k)
        if k >= self.next_k:  # an older one was written already (or skipped)
            self.states[k] = msg
            self.came[k] = time.monotonic()

    def _telemetry(self, msg: dict[str, Any]) -> None:
        if self.first_k is not None and msg["step"] < self.next_k:
            return  # for a step already written (kept before the first state: Zenoh's
            # threads may queue an early telemetry before the state that precedes it)
        self.tel.setdefault(msg["step"], {})[msg["id"]] = msg
        if "params" in msg:
            self.telemetry_params[msg["id"]] = msg["params"]

    def _lifecycle(self, msg: dict[str, Any]) -> None:
        if msg["type"] == "start":
            if self.started:
                return  # the world sends one: a second (a hostile process) changes nothing
            try:  # a configuration at all (junk on the key is refused, not compared)
                RunConfig.from_dict(msg["config"]).validate()
            except (ConfigError, KeyError, TypeError, ValueError, AttributeError) as e:
                raise m.ProtocolError(f"start: not a run's configuration ({e})") from None
            self.started = True
            self.log.info("run %s started (%s)", self.keys.run_id, msg.get("mode"))
            diff = config_differences(self.config, msg["config"])
            if diff:  # the file would hold another run's configuration, bounds and metrics
                self.mismatch = diff
                self.stop.set()
        else:
            self.end = msg

    def ready(self, k: int, final: bool) -> bool:
        """Step k can be written: its telemetry is complete, or it is overdue, or final.

        Overdue: LAG later states are here and GRACE s have passed since state k came, up to
        when the inbox was last empty (:attr:`clock`): under load an agent's telemetry lags
        the world's states by many lockstep steps.
        """
        st = self.states.get(k)
        if st is None:
            return False
        if final:
            return True
        prev = self.states.get(k - 1)
        want = set(st["ids"]) & set(prev["ids"]) if prev is not None else set()
        if want <= set(self.tel.get(k, {})):
            return True
        return self._later(k) >= LAG and self._now() - self.came[k] >= GRACE

    def _now(self) -> float:
        """Up to when every message is in: :attr:`clock`, or now."""
        return self.clock if self.clock is not None else time.monotonic()

    def write_ready(self, final: bool = False) -> None:
        if self.mismatch:  # another run's configuration: nothing of it is written
            return
        while True:
            k = self.next_k
            if self.ready(k, final):
                self.write(k)
            elif k not in self.states and self._lost(k, final):
                # its state will not come (lost on the way, or dropped by a full inbox): skip
                self.counts["steps_missing"] += 1
                self.tel.pop(k, None)
            else:
                self.measure()
                return
            self.states.pop(k - LAG - 1, None)
            self.came.pop(k - LAG - 1, None)
            self.next_k = k + 1

    def _lost(self, k: int, final: bool) -> bool:
        """State k will not come: any later state is here (final), or more than LAG later
        states are, the first of them GRACE s ago."""
        later = [j for j in self.states if j > k]
        if final or len(later) <= LAG:
            return final and bool(later)
        return self._now() - self.came[min(later)] >= GRACE

    def _later(self, k: int) -> int:
        """How many states after step k are here."""
        return sum(1 for j in self.states if j > k)

    def write(self, k: int) -> None:
        """Step k from its state and the agents' telemetry: the memory each agent reported
        for it is kept by reference, and the step is measured and sent to the file with the
        steps after it (:meth:`measure`)."""
        st = self.states[k]
        ids = st["ids"]
        tel = self.tel.pop(k, {})
        prev = self.states.get(k - 1)
        for i, msg in tel.items():
            self.memory[i] = (msg["nb"], msg["d"], msg["dhat"], msg.get("w"))
            self.trust_seen = self.trust_seen or "w" in msg
        if prev is not None:
            before, now = set(prev["ids"]), set(ids)
            missing = (now & before) - set(tel)
            self.counts["telemetry_missing"] += len(missing)
            for gone in before - now:  # left: an agent that takes its id later starts afresh
                self.memory.pop(gone, None)
        ids_t = tuple(ids)
        first = self.pending[0] if self.pending else None
        if first is not None and (
            ids_t != first.ids
            or self.trust_seen != first.trust
            or st.get("r") != first.state.get("r")
        ):
            self.measure()  # a batch holds one set of agents (and ranges), with or without trust
        mem = [self.memory.get(i) for i in ids]  # each agent's lists, as the messages have them
        self.pending.append(_Pending(k, ids_t, st, self.trust_seen, mem))
        if len(self.pending) >= self.batch_max(len(ids)):
            self.measure()

    def batch_max(self, n: int) -> int:
        """Steps of n agents measured together at most (their (n, n) arrays stay small)."""
        return max(1, min(BATCH, BATCH_CELLS // max(1, n * n)))

    def measure(self) -> None:
        """The pending steps as arrays, their sensing and their metrics, a batch at once
        (``world.physics.sense``, ``world.metrics.steps_metrics``: each step's bits as if
        alone), into the summary and the file."""
        if not self.pending:
            return
        batch, self.pending = self.pending, []
        ids, trust = batch[0].ids, batch[0].trust
        B, n, dim = len(batch), len(ids), self.dim
        x = np.array([p.state["x"] for p in batch], dtype=float).reshape(B, n, dim)
        v = np.array([p.state["vel"] for p in batch], dtype=float).reshape(B, n, dim)
        pins = np.zeros((B, n), dtype=bool)
        slot = {j: a for a, j in enumerate(ids)}
        for b, p in enumerate(batch):
            pins[b, [slot[i] for i in p.state["pins"]]] = True  # pins are live ids (decode_state)
        d, dh, w = self._memory_arrays(batch, ids, trust)
        r, d_min, d_max = self.bounds(ids)
        own = batch[0].state.get("r")  # agents the world senses with their join's range
        if own:
            r = r.copy()
            r[[slot[i] for i in own]] = list(own.values())
        s, dist = sense(x, r)
        if B <= ALONE:  # the same bits either way (tests/test_metrics.py); cheaper alone
            xr = self.x_r
            mets = [
                step_metrics(x[b], v[b], s[b], dist[b], pins[b], d[b], dh[b], d_min, d_max, xr)
                .as_tuple() for b in range(B)
            ]  # fmt: skip
        else:
            mets = steps_metrics(x, v, s, dist, pins, d, dh, d_min, d_max, self.x_r).tolist()
        for b, p in enumerate(batch):
            met = tuple(mets[b])
            self.totals.add(float(p.state["t"]), met)
            if self.rec is not None:
                self.rec.log_step(
                    p.k, p.state["t"], ids, x[b], v[b], pins[b], d[b], dh[b],
                    s=s[b], dist=dist[b], metrics=met, w=None if w is None else w[b],
                )  # fmt: skip

    def _memory_arrays(
        self, batch: list[_Pending], ids: tuple[int, ...], trust: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(B, n, n) d_ij and dhat_ji of every pending step, NaN where agent ids[a] holds
        nothing for ids[b] (never seen, or not live now); and the trust extension's w_ij
        (NaN where an agent sent none), when some agent sent it."""
        B, n = len(batch), len(ids)
        rows: list[int] = []  # per (step, agent) that reported: its row, and its count
        lens: list[int] = []
        nbs: list[int] = []
        dl: list[float] = []
        hl: list[float] = []
        wl: list[float] = []
        wlens: list[int] = []
        for b, p in enumerate(batch):
            for a, got in enumerate(p.memories):
                if got is None:
                    continue
                rows.append(b * n + a)
                lens.append(len(got[0]))
                nbs += got[0]
                dl += got[1]
                hl += got[2]
                if trust:
                    wlens.append(len(got[0]) if got[3] is not None else 0)
                    if got[3] is not None:
                        wl += got[3]
        d = np.full(B * n * n, np.nan)
        dh = np.full(B * n * n, np.nan)
        w = np.full(B * n * n, np.nan) if trust else None
        if nbs:
            # column of each neighbour id among the live ids, -1 where it is not live
            top = max(max(nbs), max(ids)) + 1
            col = np.full(top, -1, dtype=np.int64)
            col[list(ids)] = np.arange(n)
            cj = col[np.array(nbs, dtype=np.int64)]
            at = np.repeat(np.array(rows, dtype=np.int64) * n, lens) + cj
            keep = cj >= 0
            d[at[keep]] = np.array(dl)[keep]
            dh[at[keep]] = np.array(hl)[keep]
            if w is not None and wl:
                has = np.repeat(np.array(wlens) > 0, lens)  # neighbours of agents that sent w
                w[at[keep & has]] = np.array(wl)[keep[has]]
        shape = (B, n, n)
        return d.reshape(shape), dh.reshape(shape), None if w is None else w.reshape(shape)

    # -- main -----------------------------------------------------------------------------
    def run(self) -> int:
        if self.args.nice:
            # not on the lockstep's critical path: let the world and the agents go first
            with contextlib.suppress(OSError):
                os.nice(self.args.nice)
        return serve(self.args, "recorder", self._run)

    def _open_recording(self) -> None:
        self.rec = RunRecorder(
            self.config,
            self.path,
            run_id=self.keys.run_id,
            live=self.live,
            params=self.params,
            footer=FOOTERS[self.args.footer],
        )
        for line in self.live.lines():
            self.log.info("%s", line)

    def _run(self, session: zenoh.Session) -> int:
        keys = self.keys
        self._open_recording()
        quiet_gc()  # after Rerun's start: its objects are frozen too
        live = session.liveliness()
        self.clock = time.monotonic()  # nothing can be in the inbox before the subscribers
        data = [  # undeclared at the end, before the last drain
            session.declare_subscriber(keys.state, self.on_state),
            session.declare_subscriber(keys.telemetry_all, self.on_telemetry),
            session.declare_subscriber(keys.lifecycle_all, self.on_lifecycle),
        ]
        self._keep = [
            *data,
            # not beacons nor commands: the lockstep's messages never wait for the recorder
            # (they are never dropped, docs/protocol.md 1): a stalled recorder would stall them
            live.declare_subscriber(keys.world_presence, self.on_world, history=True),
        ]
        self._keep.append(live.declare_token(keys.recorder_presence))
        self.log.info("recording run %s to %s", keys.run_id, self.path)
        reason = "interrupted"
        end_deadline: float | None = None
        while not self.stop.is_set():
            try:
                kind, item = self.inbox.get(timeout=0.2)
                self.receive(kind, item)
            except queue.Empty:
                pass
            self.read_inbox()
            # let messages gather: one wake for many of them, not one per message (the file
            # is written seconds behind anyway, see LAG and GRACE); a stop ends the wait
            self.stop.wait(COALESCE)
            if self.end is not None:
                if end_deadline is None:
                    end_deadline = time.monotonic() + 2.0
                last = self.end["step"]
                if self.next_k > last or time.monotonic() > end_deadline:
                    reason = "done"
                    break
            gone = self.world_gone_at
            if gone is not None and time.monotonic() - gone > self.args.world_timeout:
                self.log.error("the world is gone for %.0f s: closing", self.args.world_timeout)
                reason = "world vanished"
                break
        for sub in data:  # no more states, telemetry nor lifecycle: a world still sending
            sub.undeclare()  # faster than we read would keep the drain below going
        if self.mismatch:
            return self._refuse_run()
        self.drain()  # what came before the end is checked too (its rejects are counted)
        self.write_ready(final=True)
        summary = self.summary(reason)
        if self.rec is not None:
            self.rec.close()
        session.put(keys.summary, m.summary(summary), **qos("summary"))
        self.log.info(
            "wrote %d steps to %s (%s); %d refused, %d dropped (inbox full), %d states and "
            "%d telemetry missing",
            self.totals.steps,
            self.path,
            reason,
            self.rejects.count,
            self.dropped,
            self.counts["steps_missing"],
            self.counts["telemetry_missing"],
        )
        return 0

    def _refuse_run(self) -> int:
        """The world's run is not the one our flags resolve: say how, and record nothing
        (exit 2).  The file holds only our header, and is removed unless a step is in it."""
        diff = self.mismatch
        self.log.error(
            "this recorder's scenario flags disagree with the world's run: %s%s (give the "
            "recorder the world's scenario flags)",
            "; ".join(diff[:4]),
            " ..." if len(diff) > 4 else "",
        )
        if self.rec is not None:
            self.rec.close()
            if self.totals.steps == 0:
                self.path.unlink(missing_ok=True)
        return 2

    def summary(self, reason: str) -> dict[str, Any]:
        run = self.totals
        out: dict[str, Any] = {
            "reason": reason,
            "steps": run.steps - 1,
            "path": str(self.path) if self.rec is not None else None,
            "rejected": self.rejects.count,
            "dropped": self.dropped,
            "first_step": self.first_k,
            **self.counts,
        }
        if run.steps:
            out["settled"] = run.settled
            for name in ("edges", "components", "violations", "edge_mean", "sep_error"):
                val = run.metric(name)
                out[name] = None if np.isnan(val) else val
            out["violations_max"] = run.violations_max
        return out


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    lean_runtime()  # a few messages per step, like an agent: one Zenoh thread per runtime
    return process_main("recorder", "recorder", args, RecorderProcess, watchdog=RECORDER_WATCHDOG)
