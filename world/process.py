"""The world process: ``python -m world --run-id R [scenario flags] [--realtime]``.

A thin shell around :class:`world.physics.World`: it admits agents (join queryable plus their
liveliness tokens), publishes one beacon per agent per step on that agent's key only, collects
commands, integrates, and publishes its true state for the recorder.  See ``docs/protocol.md``.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np
import zenoh

from protocol import messages as m
from protocol.geometry import norm
from protocol.keys import Keys
from protocol.parser import Parser
from protocol.transport import (
    Stopper,
    add_transport_args,
    lean_runtime,
    process_main,
    publisher,
    qos,
    seconds,
    serve,
)
from runconfig import cli, draws
from runconfig.kinds import HONEST
from runconfig.outputs import OutputError, output_file
from world.membership import Membership
from world.metrics import RunSummary
from world.physics import World, components, graph, neighbours
from world.trace import TraceWriter

PROGRESS_EVERY = 0.1  # s between two progress messages (spawn's progress bar)
LINK_GRACE = 3.0  # s: after the router is back, how long tokens lost with it have to return
LINK_SETTLE = 0.2  # s: then a pause for every client's declarations to reach the router
# s: a token's DELETE is acted on this much later, once it is clear whether the agent or the
# router went (the first DELETEs of a dying router can come before the session knows)
CONFIRM = 0.1
ROUTE_WAIT = 2.0  # s: at most this long for new beacon publishers to see their agents
# s: lockstep, a step where some agent gets its first beacon waits at least this long: a
# freshly started process answers its first beacon slowly (page faults, first calls), and at
# n = 1,000 on 2 cores 400-730 agents missed step 0 by the 1 s deadline (0 with 3 s)
FIRST_DEADLINE = 10.0
# The states for the recorder go a few steps per message (docs/protocol.md, `state_batch`):
# one message a step woke the router and the recorder once more per step, in the middle of
# the agents' part of it.  At n = 7 recorded (2026-12-21) the recorded / unrecorded ratio
# went from a median of 0.83 to 0.96 (six alternated rounds, each run between two unrecorded
# ones of its own code; higher in all six), the recorder's CPU per step from 0.23 to 0.16-0.19
# of the agents' and the router's from 0.37-0.40 to 0.34-0.37 (/proc, three pairs).
DEADLINE = 1.0  # s: lockstep, how long the world waits for a step's commands (--deadline)
AGE_MAX = 1000  # steps: realtime command ages above are counted as this one (a bounded histogram)
# steps left out of the steady rate (steps_per_s_warm), as tools/floor.py's 20 warm-up rounds:
# the first steps include the agents' first beacons (page faults, first calls; FIRST_DEADLINE)
WARMUP_STEPS = 20
MAX_DEADLINE = 86400.0  # s: a far longer wait overflows the clock (inf: an OverflowError)
MAX_MISSES = 5  # missed steps in a row before an agent is dropped (--max-misses)
STATE_BATCH = 10  # states in one message at most
STATE_BATCH_BYTES = 16_384  # ... nor more bytes than this (a larger state goes alone)
STATE_AGE = 0.05  # s: ... sent when the next state finds its oldest this old (a live viewer's lag)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = Parser(prog="python -m world", description=__doc__)
    p.add_argument("--run-id", required=True, help="run id (keys flock/<run-id>/...)")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="step on the wall clock at ts with each agent's latest command",
    )
    p.add_argument(
        "--deadline",
        type=float,
        help=f"lockstep: seconds to wait for a step's commands (default {DEADLINE})",
    )
    p.add_argument(
        "--max-misses",
        type=int,
        help=f"lockstep: drop an agent after this many missed steps in a row (default "
        f"{MAX_MISSES})",
    )
    p.add_argument(
        "--expect", type=int, help="agents to wait for before step 0 (default: the scenario's n)"
    )
    p.add_argument(
        "--start-timeout",
        type=seconds,
        default=120.0,
        help="seconds to wait for the expected agents (default %(default)s)",
    )
    p.add_argument(
        "--wait-recorder", action="store_true", help="do not start before a recorder is present"
    )
    p.add_argument(
        "--router-timeout",
        type=seconds,
        default=30.0,
        help="seconds to wait, paused, for a lost router to come back (default %(default)s)",
    )
    p.add_argument(
        "--trace",
        metavar="NPZ",
        help="write t, x, v, pins of every step here at the end (streamed to NPZ.part "
        "beside it during the run, so a long run keeps none of it in memory)",
    )
    p.add_argument("--log-level", default="INFO")
    add_transport_args(p)
    cli.add_scenario_args(p)
    args = p.parse_args(argv)
    problem = lockstep_problem(args.deadline, args.max_misses, args.realtime)
    if problem:
        p.error(problem)
    args.deadline = DEADLINE if args.deadline is None else args.deadline
    args.max_misses = MAX_MISSES if args.max_misses is None else args.max_misses
    if args.trace:
        try:
            output_file(args.trace, "--trace")  # written at the end: refused now, not lost then
        except OutputError as e:
            p.error(str(e))
    return args


def lockstep_problem(
    deadline: float | None, max_misses: int | None, realtime: bool = False
) -> str | None:
    """What is wrong with ``--deadline`` and ``--max-misses`` (None: nothing; a value of None
    is the default, which is fine); spawn checks its own flags with this before it starts
    the world.  Both are lockstep's: a realtime world steps on the clock and would ignore
    them."""
    if realtime and (deadline is not None or max_misses is not None):
        flag = "--deadline" if deadline is not None else "--max-misses"
        return f"{flag} is lockstep's: a --realtime world steps on the clock, it waits for nobody"
    if deadline is not None and not 0 < deadline <= MAX_DEADLINE:  # NaN too
        return f"--deadline must be > 0 and at most {MAX_DEADLINE:g} s, got {deadline}"
    if max_misses is not None and max_misses < 1:
        return f"--max-misses must be >= 1, got {max_misses}"
    return None


class StateOut:
    """The world's states on their way to the recorder, sent in batches (see STATE_BATCH)."""

    def __init__(self, pub: zenoh.Publisher) -> None:
        self.pub = pub
        self.pending: list[bytes] = []  # m.state_entry bytes, in step order
        self.size = 0
        self.since = 0.0  # when the oldest pending one was added
        self.last_sent: bytes | None = None

    def add(self, entry: bytes, now: float, last: bool) -> None:
        """Step k's state; sent at once with those pending when the batch is full, old or
        the run's last."""
        if self.pending and self.size + len(entry) > STATE_BATCH_BYTES:
            self.flush()
        if not self.pending:
            self.since = now
        self.pending.append(entry)
        self.size += len(entry)
        if last or len(self.pending) >= STATE_BATCH or now - self.since >= STATE_AGE:
            self.flush()

    def flush(self) -> None:
        """Send what is pending, if anything."""
        if self.pending:
            self.last_sent = m.state_batch(self.pending)
            self.pending, self.size = [], 0
            self.pub.put(self.last_sent)

    def again(self) -> None:
        """After a router outage: the last message sent once more (it may have gone with
        the router; the recorder keeps the first copy of a step), then what is pending."""
        if self.last_sent is not None:
            self.pub.put(self.last_sent)
        self.flush()


class WorldProcess:
    """The world on the wire."""

    def __init__(self, args: argparse.Namespace, log: logging.Logger) -> None:
        self.args = args
        self.log = log
        self.sc, self.config = cli.resolve_for_wire(args)
        self.dim = self.config.dim
        self.keys = Keys(args.run_id)
        self.world = World(self.config.world, self.config.environment)
        self.stop = Stopper()
        self.rejects = m.RejectLog(log)
        self.lock = threading.Lock()
        self.members = Membership(max_misses=args.max_misses)  # joins, tokens, misses
        self.session: zenoh.Session | None = None
        self.recorder_present = threading.Event()
        self.gone = threading.Event()  # set when no agent token is left
        self.ended = False
        self.trace: TraceWriter | None = None  # --trace, opened at step 0
        # the step in flight
        self.k = -1
        self.expect: set[int] = set()
        self.cmds: dict[int, list[float]] = {}
        self.all_in = threading.Event()
        self.stop.also(self.all_in)  # a stop ends the wait for a step's commands at once
        self.latest: dict[int, tuple[int, list[float], float]] = {}  # realtime
        self.fresh: set[int] = set()  # admitted at the step in flight: their first beacon
        # live agents sensed with a range of their join, not the configuration's: for the
        # recorder, in every state ([id, r] pairs; None when there are none)
        self.own_r: dict[int, float] = {}
        self.own_r_list: list[list[Any]] | None = None
        self.warm_at: tuple[int, float] | None = None  # (step, perf_counter) of the warm rate
        self.stats: dict[str, Any] = {
            "missed": 0,
            "joined": [],
            "left": [],
            "dropped": [],
        }
        # realtime: command age (steps) -> how many times; bounded, unlike a list of ages
        self.ages: dict[int, int] = {}

    # -- callbacks (Zenoh threads) --------------------------------------------------------
    def on_join(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        tail = key.rsplit("/", 1)[-1]
        key_id = Keys.last_id(key)
        if key_id is None and tail != "auto":  # a wildcard or junk: no key to reply on
            self.rejects.reject("join", f"not a join key: {key}")
            return
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            msg = m.decode_join(payload)
            if msg.get("id") != key_id:  # the key says who asks (the router's ACL checks it)
                raise m.ProtocolError(f"id {msg.get('id')} does not match the key's {tail}")
        except m.ProtocolError as e:
            self.rejects.reject("join", str(e))
            nonce = m.nonce_of(payload)  # echoed when readable, so the asker learns why
            reply = m.join_reply(False, None, nonce, 0, f"bad join: {e}")
            query.reply(key, reply, **qos("join"))
            return
        nonce = msg["nonce"]
        with self.lock:
            ans = self.members.join(msg.get("id"), nonce, msg.get("r"), time.monotonic())
            k = max(self.k, 0)
            if ans.new:
                self.log.info("agent %d joined (step %d)", ans.id, k)
            r = self.members.r_of.get(ans.id)  # a retry gets the first join's r: sensed with it
        agent = self.agent_spec(ans.id, r) if ans.ok else None
        reply = m.join_reply(ans.ok, ans.id, nonce, k, ans.reason, agent)
        query.reply(key, reply, **qos("join"))
        if not ans.ok:
            self.log.warning("refused a join: %s", ans.reason)

    def agent_spec(self, i: int, r: float | None) -> dict[str, Any]:
        """What agent i is told when it joins: its parameters (with the range it gave, which
        the world senses with), the world's, its role, its kind's parameters, the seed."""
        params = draws.params_for(self.sc, self.config, i)
        if r is not None:
            params = replace(params, r=float(r))
        cfg = self.config
        inside = i < cfg.n
        return m.agent_spec(
            params.to_dict(),
            cfg.world.to_dict(),
            cfg.role(i) if inside else HONEST,
            cfg.adversary_params(i) if inside else {},
            cfg.seed,
        )

    def on_presence(self, sample: zenoh.Sample) -> None:
        i = Keys.last_id(sample.key_expr)
        if i is None or i >= m.MAX_AGENTS:  # no agent can have it: not kept (a token flood)
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.members.token_up(i)
                self.gone.clear()
            elif not self.connected():
                self._suspend(i)
            else:
                args = (i, self.members.token_gen.get(i, 0), self.members.link_epoch)
                timer = threading.Timer(CONFIRM, self._confirm_vanish, args)
                timer.daemon = True
                timer.start()

    def _suspend(self, i: int) -> None:
        """The router is gone, not (necessarily) agent i: every token vanishes with it; keep
        the agent until the router is back (see await_link).  Lock held."""
        if self.members.suspend(i):
            self.log.warning("lost the router (step %d)", max(self.k, 0))

    def _confirm_vanish(self, i: int, gen: int, epoch: int) -> None:
        with self.lock:
            if not self.members.still_gone(i, gen):
                return  # the token is back already, or was taken for the router's
            if self.members.link_epoch != epoch or not self.connected():
                self._suspend(i)
            else:
                self._vanish(i)

    def _vanish(self, i: int) -> None:
        """Agent i's token is gone for good: free its id, stop waiting for it (lock held).
        Its last realtime command stays until it leaves the flock (admit), as a lockstep
        command that came before the vanish does."""
        if self.members.vanish(i, i in self.world or i in self.expect):
            if self.ended:  # every agent leaves at the end of the run: nothing to warn about
                self.log.debug("agent %d left after the end", i)
            else:
                self.log.warning("agent %d vanished (step %d)", i, max(self.k, 0))
        if not self.members.present:
            self.gone.set()
        if i in self.expect:
            self.expect.discard(i)
            if self.expect <= self.cmds.keys():
                self.all_in.set()

    def connected(self) -> bool:
        """The session has its router (Zenoh clients reconnect by themselves)."""
        return self.session is None or bool(self.session.info.routers_zid())

    def await_link(self, k: int) -> bool:
        """Pause while the router is gone; True once it is back and the agents with it.

        Agents whose token does not come back within LINK_GRACE of the router are gone for
        real.  False when stopped, or when the router stays away for --router-timeout.
        """
        t_lost = time.monotonic()
        if not self.connected():
            self.log.warning("no router at step %d: paused", k)
        while not self.connected():
            if self.stop.wait(0.02):
                return False
            if time.monotonic() - t_lost > self.args.router_timeout:
                self.log.error("the router is gone for %.0f s: giving up", self.args.router_timeout)
                return False
        back = time.monotonic()
        while time.monotonic() - back < LINK_GRACE:
            with self.lock:
                if not self.members.suspended:
                    break
            if self.stop.wait(0.02):
                return False
        with self.lock:
            for i in self.members.resume():
                self._vanish(i)
        self.stop.wait(LINK_SETTLE)
        self.log.info("router back after %.1f s: resuming at step %d", time.monotonic() - t_lost, k)
        return not self.stop.is_set()

    def on_recorder(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.recorder_present.set()
        else:
            self.recorder_present.clear()

    def on_command(self, sample: zenoh.Sample) -> None:
        key_id = Keys.last_id(sample.key_expr)
        try:
            msg = m.decode_command(sample.payload.to_bytes(), key_id, self.dim)
        except m.ProtocolError as e:
            self.rejects.reject(str(sample.key_expr), str(e))
            return
        i, k = msg["id"], msg["step"]
        with self.lock:
            if self.args.realtime:
                if i in self.world and k <= self.k:  # a command for a future step is bogus
                    prev = self.latest.get(i)
                    if prev is None or k > prev[0]:
                        self.latest[i] = (k, msg["u"], time.monotonic())
                return
            if k != self.k or i not in self.expect or i in self.cmds:
                return  # late, unknown or duplicate
            self.cmds[i] = msg["u"]
            # an agent that answered and then vanished left expect but not cmds: compare the
            # sets once the counts say they may be equal (once a step, not once a command)
            if len(self.cmds) >= len(self.expect) and self.expect <= self.cmds.keys():
                self.all_in.set()

    # -- the run --------------------------------------------------------------------------
    def run(self) -> int:
        return serve(self.args, "world", self._run)

    def _run(self, session: zenoh.Session) -> int:
        keys, args = self.keys, self.args
        self.states_out = StateOut(publisher(session, keys.state, "state"))
        self.progress_pub = publisher(session, keys.progress, "progress")
        self.progress_at = 0.0
        self.life_pub = publisher(session, keys.start, "lifecycle")
        self.end_pub = publisher(session, keys.end, "lifecycle")
        self.beacon_kind = "beacon_realtime" if args.realtime else "beacon"
        self.beacon_pub: dict[int, zenoh.Publisher] = {}
        live = session.liveliness()
        self.session = session
        self._keep = [  # declarations live as long as these references
            session.declare_subscriber(keys.command_all, self.on_command),
            session.declare_queryable(keys.join_all, self.on_join),
            live.declare_subscriber(keys.agent_presence_all, self.on_presence, history=True),
            live.declare_subscriber(keys.recorder_presence, self.on_recorder, history=True),
            live.declare_token(keys.world_presence),
        ]
        expect = args.expect if args.expect is not None else self.config.n
        mode = "realtime" if args.realtime else "lockstep"
        self.log.info(
            "run %s: %s, %d agents expected, %d steps (%s)",
            keys.run_id,
            self.config.name,
            expect,
            self.config.steps,
            mode,
        )
        if not self.wait_start(expect):
            if self.stop.is_set():  # agents that joined already: told, not left to time out
                self.say_goodbye(0, "interrupted")
                return 0
            return 1
        self.life_pub.put(
            m.lifecycle("start", run=keys.run_id, mode=mode, config=self.config.to_dict())
        )
        t0 = time.perf_counter()
        try:
            reason = self.loop()
        except BaseException:
            if self.trace is not None:
                self.trace.discard()
            raise
        t_end = time.perf_counter()
        traced = self.finish(reason, t_end - t0, t_end)
        return {"done": 0, "router lost": 3}.get(reason, 130) if traced else 1

    def wait_start(self, expect: int) -> bool:
        deadline = time.monotonic() + self.args.start_timeout
        while not self.stop.is_set():
            with self.lock:
                n_ready = len(self.members.ready())
            rec_ok = self.recorder_present.is_set() or not self.args.wait_recorder
            if n_ready >= expect and rec_ok:
                return True
            if time.monotonic() > deadline:
                if n_ready == 0:
                    self.log.error("no agent joined within %.0f s", self.args.start_timeout)
                    return False
                self.log.warning(
                    "starting with %d of %d agents%s",
                    n_ready,
                    expect,
                    "" if rec_ok else " and no recorder",
                )
                return True
            self.stop.wait(0.01)
        return False

    def admit(self, k: int) -> None:
        """Apply joins and departures between steps (the new flock holds from step k)."""
        w, cfg = self.world, self.config
        with self.lock:
            for i in self.members.expire(time.monotonic()):
                self.log.warning("agent %d joined but never showed its token: freed", i)
            gone, new = self.members.changes(set(w.ids))
            r_of = dict(self.members.r_of)
        for i in gone:
            with self.lock:
                self.latest.pop(i, None)  # a later agent with its id flies its own commands
            self.own_r.pop(i, None)
            if i in w:
                w.remove(i)
                self.stats["left"].append([i, k])
            pub = self.beacon_pub.pop(i, None)
            if pub is not None:
                pub.undeclare()
        for i in new:
            par = draws.params_for(self.sc, cfg, i)
            r = r_of.get(i, par.r)
            if r != par.r:
                self.own_r[i] = r
            if k == 0 and i < cfg.n:
                x, v = cfg.x0[i], cfg.v0[i]
            else:
                _, xs, _, _ = w.arrays()
                x, v = draws.joiner_position(cfg, i, xs), (0.0,) * self.dim
                self.log.info("agent %d enters at step %d", i, k)
            w.add(i, x, v, r, par.u_max_i, par.v_max_i)
            self.beacon_pub[i] = publisher(self.session, self.keys.beacon(i), self.beacon_kind)
            self.stats["joined"].append([i, k])
        if new and not self.args.realtime:
            self.await_routes([self.beacon_pub[i] for i in new])
        self.fresh = set(new)
        if gone or new:
            self.own_r_list = [[i, self.own_r[i]] for i in sorted(self.own_r)] or None

    def await_routes(self, pubs: list[zenoh.Publisher]) -> None:
        """Lockstep: wait, up to ROUTE_WAIT s, until every new beacon publisher sees its
        agent's subscriber.  A session sends nothing on a key it knows no subscriber of, and a
        publisher declared an instant ago knows none until the router has told it (at
        n = 1,000 all 1,000 saw none at first, and all did 0.03-0.13 s later)."""
        deadline = time.monotonic() + ROUTE_WAIT
        todo = pubs
        while not self.stop.is_set():
            todo = [p for p in todo if not p.matching_status.matching]
            if not todo or time.monotonic() > deadline:
                break
            self.stop.wait(0.01)
        if todo:
            self.log.warning(
                "%d new beacon key(s) still had no subscriber after %.0f s", len(todo), ROUTE_WAIT
            )

    def loop(self) -> str:
        args, cfg, w = self.args, self.config, self.world
        ts = cfg.world.ts
        self.trace = TraceWriter(args.trace, cfg.n, self.dim, ts) if args.trace else None
        # the summary's settled time, in constant memory (a run of hours keeps no series)
        self.motion = RunSummary()
        self.last_stats = {"edges": 0, "components": 0}
        t_start = time.monotonic()
        warm = min(WARMUP_STEPS, cfg.steps // 4)  # the steady rate counts from this step
        self.warm_at = None
        for k in range(cfg.steps + 1):
            if self.stop.is_set():
                return "interrupted"
            if k == warm:
                self.warm_at = (k, time.perf_counter())
            self.admit(k)
            s, _ = w.sense_step()
            ids, x, v, _ = w.arrays()
            xl, vl = x.tolist(), v.tolist()
            if args.realtime and (self.members.suspended or not self.connected()):
                paused = time.monotonic()  # no router: simulated time stops until it is back
                if not self.await_link(k):
                    return "interrupted" if self.stop.is_set() else "router lost"
                t_start += time.monotonic() - paused
            epoch = self.members.link_epoch
            last = k == cfg.steps
            if not last:
                # beacons first: the agents compute while the world does its bookkeeping
                with self.lock:
                    self.k = k
                    # not an agent whose token went since admit() (while the world sensed):
                    # _vanish took it out of the step before's expect, not this one's
                    self.expect = set(ids) - self.members.to_remove
                    self.cmds = {}
                    self.all_in.clear()
                self.send_beacons(k, ids, xl, vl, s)
            adj = graph(s)
            n_comp = len(components(adj)) if ids else 0
            vmax = float(norm(v).max()) if ids else 0.0  # world.metrics' max_speed
            self.motion.add_motion(k * ts, vmax, n_comp)
            pins = sorted(w.pins)
            stats = {"edges": int(adj.sum()) // 2, "components": n_comp, "max_speed": vmax}
            self.last_stats = stats
            now = time.monotonic()
            entry = m.state_entry(k, k * ts, ids, xl, vl, pins, stats, r=self.own_r_list)
            self.states_out.add(entry, now, last)
            if last or now - self.progress_at >= PROGRESS_EVERY:
                self.progress_at = now
                self.progress_pub.put(m.progress(k, k * ts, stats))
            if self.trace is not None:
                self.trace.add(k, ids, x, v, pins)
            if last:
                break
            if args.realtime:
                cmds = self.collect_realtime(k, t_start + (k + 1) * ts, set(ids))
            else:
                got = self.collect_lockstep(k, set(ids), epoch, (ids, xl, vl, s))
                if got is None:
                    return "interrupted" if self.stop.is_set() else "router lost"
                cmds = got
            w.integrate(cmds)
        return "done"

    def send_beacons(
        self, k: int, ids: list[int], xl: list[list[float]], vl: list[list[float]], s: np.ndarray
    ) -> None:
        """Model step 4: each agent's own state, pin flag and sensed neighbours, by id."""
        pins = self.world.pins
        env = self.world.surroundings() if self.world.environment else {}
        beacons = m.Beacons(k, xl, vl)  # m.beacon's bytes, each vector packed once
        for a, rows in enumerate(neighbours(s)):
            i = ids[a]
            bx, bv, ref = env.get(i, (None, None, None))
            msg = beacons.beacon(a, i, i in pins, [ids[b] for b in rows], rows, bx, bv, ref)
            self.beacon_pub[i].put(msg)

    def collect_lockstep(
        self, k: int, asked: set[int], epoch: int, beacons: tuple
    ) -> dict[int, Any] | None:
        """Step k's commands; if the router went away meanwhile, pause and send step k again.

        A step cut by a router outage is not anybody's miss: once the router and the agents
        are back, the world publishes its last states again (:meth:`StateOut.again`) and step
        k's beacons (an agent answers a repeated beacon with the same command), so the run
        goes on as if nothing happened.
        None when the router did not come back (or on stop).
        """
        while True:
            if asked and not self.stop.is_set():
                wait = self.args.deadline
                if self.fresh & asked:  # an agent's first beacon (FIRST_DEADLINE)
                    wait = max(wait, FIRST_DEADLINE)
                self.all_in.wait(wait)
            if self.stop.is_set():
                return None  # interrupted: nobody missed this step
            with self.lock:
                cmds = dict(self.cmds)
                missing = self.expect - cmds.keys()
            if not missing or (epoch == self.members.link_epoch and self.connected()):
                break
            if not self.await_link(k):
                return None
            epoch = self.members.link_epoch
            with self.lock:
                if self.expect - self.cmds.keys():
                    self.all_in.clear()
                else:
                    continue
            self.states_out.again()
            self.send_beacons(k, *beacons)
        with self.lock:
            leaving = set(self.members.to_remove)
            for i in sorted(asked):
                if i in cmds:
                    self.members.answered(i)
                elif i in self.world and i not in leaving:
                    self.stats["missed"] += 1
                    drop = self.members.missed(i)
                    row = self.members.misses[i]
                    self.log.warning("agent %d missed step %d (%d in a row)", i, k, row)
                    if drop:
                        self.drop(i, k)
        return cmds

    def collect_realtime(self, k: int, tick: float, asked: set[int]) -> dict[int, Any]:
        delay = tick - time.monotonic()
        if delay > 0:
            self.stop.wait(delay)
        with self.lock:
            latest = dict(self.latest)
            leaving = set(self.members.to_remove)
        cmds = {}
        for i in asked:
            got = latest.get(i)
            if got is None:
                if i not in leaving:  # gone since the step began: nobody's miss (as lockstep)
                    self.stats["missed"] += 1
                continue
            step, u, _ = got
            age = min(k - step, AGE_MAX)  # bounded keys: an agent that never answers again
            self.ages[age] = self.ages.get(age, 0) + 1
            if step < k and i not in leaving:
                self.stats["missed"] += 1
            cmds[i] = u
        return cmds

    def drop(self, i: int, k: int) -> None:
        """Drop agent i for its misses (lock held): it gets an end on its beacon key."""
        self.log.error("dropping agent %d after %d missed steps", i, self.members.misses[i])
        self.members.drop(i)
        self.stats["dropped"].append([i, k])
        pub = self.beacon_pub.get(i)
        if pub is not None:
            pub.put(m.end_beacon(k, i, "dropped: missed too many steps"))

    def finish(self, reason: str, wall: float, t_end: float | None = None) -> bool:
        """The end: states flushed, the end sent, agents told, the trace written (False when
        it could not be)."""
        self.states_out.flush()  # every state before the end, which names the last one
        ages = np.repeat(
            np.array(list(self.ages), dtype=float), np.array(list(self.ages.values()), dtype=int)
        )
        k_last = max(self.motion.steps - 1, 0)  # 0 for a run stopped before its first step
        summary = {
            "steps": k_last,
            "settled": self.motion.settled,
            "edges": self.last_stats["edges"],
            "components": self.last_stats["components"],
            "wall": wall,
            "steps_per_s": (k_last / wall) if wall > 0 else 0.0,
            "steps_per_s_warm": self._warm_rate(k_last, t_end),
            "missed": self.stats["missed"],
            "joined": self.stats["joined"],
            "left": self.stats["left"],
            "dropped": self.stats["dropped"],
            "rejected": self.rejects.count,
            "mode": "realtime" if self.args.realtime else "lockstep",
        }
        if ages.size:
            summary["age_median_steps"] = float(np.median(ages))
            summary["age_p99_steps"] = float(np.percentile(ages, 99))
        with self.lock:
            self.ended = self.members.ended = True
        self.end_pub.put(m.lifecycle("end", step=k_last, reason=reason, stats=summary))
        self.say_goodbye(k_last, reason)
        traced = self.write_trace() if self.trace is not None else True
        self.log.info(
            "run %s ended (%s): %d steps in %.2f s (%.0f steps/s), %d missed",
            self.keys.run_id,
            reason,
            k_last,
            wall,
            summary["steps_per_s"],
            self.stats["missed"],
        )
        return traced

    def _warm_rate(self, k_last: int, t_end: float | None) -> float | None:
        """Steps/s from step WARMUP_STEPS (a quarter of a shorter run) to the end: the rate
        without the first steps, as ``tools/floor.py`` times its rounds after a warm-up."""
        at = self.warm_at
        if at is None or t_end is None or k_last <= at[0] or t_end <= at[1]:
            return None
        return (k_last - at[0]) / (t_end - at[1])

    def say_goodbye(self, k: int, reason: str) -> None:
        """Tell every agent the run is over, until their presence tokens are gone (<= 2 s;
        0.5 s when stopped by a signal: spawn stops everything within 2 s of a Ctrl-C)."""
        deadline = time.monotonic() + (0.5 if self.stop.is_set() else 2.0)
        while time.monotonic() < deadline:
            with self.lock:
                left = sorted(self.members.present)
            if not left:
                return
            for i in left:
                pub = self.beacon_pub.get(i)
                if pub is None:
                    pub = publisher(self.session, self.keys.beacon(i), self.beacon_kind)
                    self.beacon_pub[i] = pub
                pub.put(m.end_beacon(max(k, 0), i, reason))
            self.gone.wait(0.25)

    def write_trace(self) -> bool:
        """The ``--trace`` npz, from the steps streamed to disk during the run."""
        trace, self.trace = self.trace, None
        try:
            path = trace.close()
        except OSError as e:
            self.log.error(
                "the trace of %d steps could not be written: %s; its steps are kept in %s "
                "(python -m world.trace %s writes it)", trace.steps, e, trace.part, trace.part
            )  # fmt: skip
            return False
        self.log.info("trace of %d steps written to %s", trace.steps, path)
        return True


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    lean_runtime()  # one Zenoh thread (protocol.transport.LEAN_RUNTIME)
    return process_main("world", "world", args, WorldProcess)
