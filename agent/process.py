"""The agent process: ``python -m agent --run-id R --id I|auto [scenario flags]``.

A thin shell around :class:`agent.law.Agent`: it subscribes to its own beacon key only,
answers every beacon with a command, and publishes its memory on its telemetry key.  It never
subscribes to another agent's keys nor to telemetry.  See ``docs/protocol.md``.
"""

from __future__ import annotations

import argparse
import logging
import os
import random
import sys
import threading
import time
import uuid
from dataclasses import dataclass, replace
from typing import Any

import zenoh

from agent.adversary import law_for
from agent.law import Agent
from protocol import messages as m
from protocol.config import AgentParams, ConfigError, WorldParams
from protocol.keys import Keys
from protocol.observation import Observation
from protocol.parser import Parser
from protocol.transport import (
    Stopper,
    add_transport_args,
    has_credentials,
    lean_runtime,
    process_main,
    publisher,
    relabel_logging,
    seconds,
    serve,
)
from runconfig import cli, draws
from runconfig.kinds import HONEST, KINDS, kind_params
from runconfig.run import RunConfig
from runconfig.scenario import Scenario

PARAMS_EVERY = 100  # telemetry carries the agent's parameters every this many steps
# steps of telemetry sent together (one message, not one per step) ...: 50 rather than 10
# cut the recorder's CPU a step by a fifth and the router's by a tenth at n = 7 (lockstep,
# recorded, 2026-12-18, tools/cpu_share.py, three interleaved pairs); slower runs send on age
TELEMETRY_BATCH = 50
TELEMETRY_AGE = 0.2  # ... or after this many seconds, whichever comes first
# ... or once the entries hold this many remembered pairs (about 30 bytes each, with w): a
# message stays far below the 4 MiB receivers refuse (protocol.messages.MAX_BYTES) even for an
# agent that remembers thousands of neighbours; 50 steps of 1,000 neighbours are 50,000
TELEMETRY_CELLS = 60_000
# the main thread wakes this often when nothing happens (the world's presence and a stop wake
# it at once): each wake costs CPU in every agent process, so not every 0.1 s
IDLE_WAKE = 1.0
WORLD_WAIT = 2.0  # s between join attempts while the world's presence token is not seen
# s after an unanswered join while the world is there: doubling up to JOIN_BACKOFF_MAX, each
# wait drawn in [0.5, 1.5) of it, so that a crowd of agents whose world is too busy to answer
# in time does not ask again all at once, five times a second (two runs of 1,000 agents started
# together on 2 cores, 2026-12-15, lost hundreds of their clients; see the README)
JOIN_RETRY = 0.2
JOIN_BACKOFF_MAX = 3.2


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = Parser(prog="python -m agent", description=__doc__)
    p.add_argument("--run-id", required=True, help="run to join (keys flock/<run-id>/...)")
    p.add_argument("--id", default="auto", help="agent id, or 'auto' for the lowest free id")
    p.add_argument(
        "--join-timeout",
        type=seconds,
        default=30.0,
        help="seconds to keep asking the world to join (default %(default)s)",
    )
    p.add_argument(
        "--world-timeout",
        type=seconds,
        default=5.0,
        help="seconds to wait for a vanished world to come back (default %(default)s)",
    )
    p.add_argument("--log-level", default="INFO")
    p.add_argument(
        "--adversary",
        choices=list(KINDS),
        help="run as this adversary kind whatever the run's roles say (parameters: --adv-*)",
    )
    add_transport_args(p)
    # no scenario by default: the world's join reply gives this agent its parameters; given
    # scenario flags are resolved here too, and must agree with the world's
    cli.add_scenario_args(p, default_scenario=None)
    args = p.parse_args(argv)
    if args.id != "auto":
        try:
            args.id = int(args.id)
            if args.id < 0:
                raise ValueError
        except ValueError:
            p.error(f"--id must be a non-negative integer or 'auto', got {args.id!r}")
    return args


@dataclass(frozen=True)
class Spec:
    """What agent i runs with: from the world's join reply, or resolved from the flags."""

    params: AgentParams
    world: WorldParams
    role: str
    adversary: dict[str, Any]
    seed: int

    @classmethod
    def of_reply(cls, msg: dict[str, Any]) -> Spec:
        """From a join reply (``protocol.messages.agent_spec``); ProtocolError if invalid."""
        try:
            world = WorldParams.from_dict(msg["world"])
            world.validate()
            params = AgentParams.from_dict(msg["params"])
            params.validate(world.ts, world.dim)
            if msg["role"] != HONEST:
                kind_params(msg["role"], msg["adversary"])
        except ConfigError as e:
            raise m.ProtocolError(f"join reply: {e}") from None
        return cls(params, world, msg["role"], dict(msg["adversary"]), msg["seed"])

    @classmethod
    def of_run(cls, sc: Scenario, config: RunConfig, i: int) -> Spec:
        """Resolved from the run's configuration, as the world resolves it."""
        inside = i < config.n
        return cls(
            draws.params_for(sc, config, i),
            config.world,
            config.role(i) if inside else HONEST,
            config.adversary_params(i) if inside else {},
            config.seed,
        )

    def differences(self, other: Spec) -> list[str]:
        """What differs from ``other``, field by field (empty when they agree)."""
        out = []
        mine, theirs = self.params.to_dict(), other.params.to_dict()
        out += [
            f"{k} {mine[k]!r} here, {theirs[k]!r} at the world"
            for k in mine
            if mine[k] != theirs[k]
        ]
        wa, wb = self.world.to_dict(), other.world.to_dict()
        out += [f"world {k} {wa[k]!r} here, {wb[k]!r} at the world" for k in wa if wa[k] != wb[k]]
        for name in ("role", "adversary", "seed"):
            a, b = getattr(self, name), getattr(other, name)
            if a != b:
                out.append(f"{name} {a!r} here, {b!r} at the world")
        return out


def build_law(args: argparse.Namespace, spec: Spec, i: int) -> Agent:
    """The law of agent i: by its role, or the adversary that --adversary names."""
    if args.adversary:
        params = cli.kind_args(args.adversary, args)
        return law_for(i, spec.params, spec.world.ts, args.adversary, params, spec.seed)
    return law_for(i, spec.params, spec.world.ts, spec.role, spec.adversary, spec.seed)


class AgentProcess:
    """One agent on the wire."""

    def __init__(self, args: argparse.Namespace, log: logging.Logger) -> None:
        self.args = args
        self.log = log
        self.sc: Scenario | None = None
        self.config: RunConfig | None = None
        if cli.given(args):  # flags name the run: resolve it here too (checked at the join)
            self.sc, self.config = cli.resolve_args(args)
        if args.adversary and args.adversaries:
            raise ConfigError("give either --adversary (this process) or --adversaries (the run)")
        if args.adversary:
            kind_params(args.adversary, cli.kind_args(args.adversary, args))
        self.dim = 0  # the run's dim, known once the world's join reply is in
        self.keys = Keys(args.run_id)
        self.stop = Stopper()
        self.wake = threading.Event()  # the main loop's: a stop, or the world came or went
        self.stop.also(self.wake)
        self.rejects = m.RejectLog(log)
        self.law: Any = None
        self.joined = False  # no beacon is read before the world accepts our join
        self.id: int | None = None
        self.last_step = -1
        self.steps_done = 0
        self.end_reason = ""
        self.world_gone_at: float | None = None
        self.world_seen = threading.Event()  # the world's presence token has been seen
        self.stop.also(self.world_seen)
        self.lock = threading.Lock()
        self.base = (0, time.monotonic())  # (a step known real, when): bounds a beacon's step
        self.last_cmd: bytes | None = None  # the last command sent
        self.last_tel: bytes | None = None  # the last telemetry message sent
        # telemetry not sent yet, oldest first: (step, d_ij copy, dhat_ji copy)
        self.tel_buf: list[tuple[int, dict[int, float], dict[int, float]]] = []
        self.tel_params: dict[str, Any] | None = None
        self.tel_since = 0.0  # when the oldest buffered entry was made
        self.tel_cells = 0  # remembered pairs in the buffered entries
        self.session: zenoh.Session | None = None

    # -- callbacks (Zenoh threads) --------------------------------------------------------
    def on_beacon(self, sample: zenoh.Sample) -> None:
        try:
            self._on_beacon(sample)
        except zenoh.ZError:
            if not self.stop.is_set():
                raise
            # stopping: the session closed while this beacon was answered (a Ctrl-C reaches
            # every process at once); nobody waits for the command any more

    def _on_beacon(self, sample: zenoh.Sample) -> None:
        if not self.joined:
            return  # the world sends beacons only once we have joined: nothing to read yet
        try:
            msg = m.decode_beacon(sample.payload.to_bytes(), self.id, self.dim)
        except m.ProtocolError as e:
            self.rejects.reject(str(sample.key_expr), str(e))
            return
        with self.lock:
            if msg["type"] == "end":
                self.end_reason = msg["reason"]
                self.flush_telemetry()
                self.stop.set()
                return
            k = msg["step"]
            if k < self.last_step:
                return  # an old one
            if k == self.last_step:
                # the same step again: the world repeats a step after losing its router, as
                # our answer may have been lost with it; answer the same (it keeps the first)
                if self.last_cmd is not None:
                    self.cmd_pub.put(self.last_cmd)
                if not self.tel_buf and self.last_tel is not None:
                    self.tel_pub.put(self.last_tel)
                return
            base_k, base_t = self.base
            if k > base_k + (time.monotonic() - base_t + 1.0) * m.MAX_STEP_RATE:
                self.rejects.reject(str(sample.key_expr), f"step {k} is too far ahead")
                return
            nb = msg["nb"]
            obs = Observation(  # plain lists: the law works on Python floats
                step=k,
                x=msg["x"],
                v=msg["vel"],
                pinned=msg["pinned"],
                ids=nb,
                xs=msg["nx"],
                vs=msg["nv"],
                bx=msg["bx"],
                bv=msg["bv"],
                x_r=msg.get("xr"),
                v_r=msg.get("vr"),
            )
            try:
                u = self.law.step(obs)
            except (ArithmeticError, ValueError) as e:  # nonsense input (e.g. a neighbour at 0 m)
                self.rejects.reject(str(sample.key_expr), f"the law failed on it: {e!r}")
                return
            self.last_step = k
            now = time.monotonic()
            self.base = (k, now)
            cmd = m.command(k, self.id, u)
            self.cmd_pub.put(cmd)
            self.last_cmd = cmd
            self.buffer_telemetry(k + 1, now)
            self.steps_done += 1

    def buffer_telemetry(self, step: int, now: float) -> None:
        """Off the world's critical path, the memory at the start of ``step``: copies now, the
        message's maps at the flush (less code run per step); sent every TELEMETRY_BATCH
        steps, TELEMETRY_AGE seconds or TELEMETRY_CELLS remembered pairs (lock held)."""
        if self.steps_done % PARAMS_EVERY == 0:
            self.tel_params = self.law.params.to_dict()
        if not self.tel_buf:
            self.tel_since = now
        w = getattr(self.law, "w", None)  # the trust extension's w_ij (agent/trust.py)
        d = self.law.d
        self.tel_buf.append((step, d.copy(), self.law.dhat.copy(), w and w.copy()))
        self.tel_cells += len(d)
        if (
            len(self.tel_buf) >= TELEMETRY_BATCH
            or now - self.tel_since >= TELEMETRY_AGE
            or self.tel_cells >= TELEMETRY_CELLS
        ):
            self.flush_telemetry()

    def flush_telemetry(self) -> None:
        """Send the buffered telemetry as one message (lock held)."""
        if not self.tel_buf:
            return
        entries = []
        for step, d, dhat, w in self.tel_buf:
            ids = sorted(d)
            entries.append(
                {"step": step, "nb": ids, "d": [d[j] for j in ids], "dhat": [dhat[j] for j in ids]}
            )
            if w is not None:
                entries[-1]["w"] = [w.get(j, 1.0) for j in ids]
        tel = m.telemetry_batch(self.id, entries, self.tel_params)
        self.tel_buf, self.tel_params, self.tel_cells = [], None, 0
        self.tel_pub.put(tel)
        self.last_tel = tel

    def on_world_presence(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.world_gone_at = None
            self.world_seen.set()
        else:
            self.world_gone_at = time.monotonic()  # the main loop says why, and gives up
        self.wake.set()

    # -- main -----------------------------------------------------------------------------
    def join(self, session: zenoh.Session) -> tuple[int, Spec]:
        """Ask the world to join until it answers; returns our id and what we run with (exits
        when refused, or when the world's parameters for us differ from our own flags')."""
        nonce = uuid.uuid4().hex
        want = None if self.args.id == "auto" else self.args.id
        r = None
        if want is not None and self.config is not None:
            r = draws.params_for(self.sc, self.config, want).r
        payload = m.join(want, r, nonce)
        key = self.keys.join(want)  # join/<id>, or join/auto: the ACL allows us only ours
        deadline = time.monotonic() + self.args.join_timeout
        backoff, jitter = JOIN_RETRY, random.Random(nonce)  # the nonce: not the parent's seed
        while not self.stop.is_set():
            if time.monotonic() > deadline:
                hint = (
                    " Under an ACL, a query the router refuses gets no answer either: are "
                    "these credentials this id's? The router logs each denial."
                    if has_credentials(self.args)
                    else ""
                )
                raise SystemExit(
                    f"agent: no world answered on {key} within {self.args.join_timeout} s (is "
                    f"the world running with --run-id {self.args.run_id}?{hint})"
                )
            for reply in session.get(key, payload=payload, timeout=1.0):
                if reply.ok is None:
                    continue
                try:
                    msg = m.decode_join_reply(reply.ok.payload.to_bytes())
                except m.ProtocolError as e:
                    self.rejects.reject("world", str(e))
                    continue
                if msg.get("nonce") != nonce:
                    continue
                if not msg["ok"]:
                    why = msg.get("reason")
                    why = why[:300] if type(why) is str and why else "(no reason given)"
                    raise SystemExit(f"agent: the world refused to let us join: {why}")
                try:  # the world's answer to our nonce: asking again gets the same one
                    spec = Spec.of_reply(msg)
                except m.ProtocolError as e:
                    raise SystemExit(
                        f"agent: the world admitted us with what this agent cannot run: {e} "
                        "(does the world speak this version of docs/protocol.md?)"
                    ) from None
                step = msg.get("step")
                if type(step) is int and 0 <= step < m.MAX_STEP:
                    self.base = (step, time.monotonic())  # "too far ahead" counts from here
                i = int(msg["id"])
                self.check_agrees(i, spec)
                return i, spec
            # back off between unanswered attempts; while the world's token has not shown,
            # longer (its PUT wakes us): a thousand agents asking 5 times a second before the
            # world is up slow its start on 2 cores
            if self.world_seen.is_set():
                left = deadline - time.monotonic()  # give up on time all the same
                self.stop.wait(max(0.0, min(left, backoff * (0.5 + jitter.random()))))
                backoff = min(JOIN_BACKOFF_MAX, 2.0 * backoff)
            else:
                self.world_seen.wait(WORLD_WAIT)
        raise SystemExit(0)

    def check_agrees(self, i: int, spec: Spec) -> None:
        """With scenario flags of our own, they must give what the world gave (else the two
        hosts run different scenarios, and the flock would not be the run's)."""
        if self.config is None:
            return
        own = Spec.of_run(self.sc, self.config, i)
        if self.args.adversary:  # the flag replaces the role; the rest must still agree
            own = replace(own, role=spec.role, adversary=spec.adversary)
        diff = own.differences(spec)
        if diff:  # a refused configuration: exit code 2, as the recorder's in this case
            print(
                f"agent: this process's scenario flags disagree with the world's run for agent "
                f"{i}: {'; '.join(diff[:4])}{' ...' if len(diff) > 4 else ''} (give the world's "
                "scenario flags, or none: the world's join reply has every parameter)",
                file=sys.stderr,
            )
            raise SystemExit(2)

    def run(self) -> int:
        return serve(self.args, "agent", self._run)

    def _run(self, session: zenoh.Session) -> int:
        args, keys = self.args, self.keys
        self.session = session
        self._keep = [
            session.liveliness().declare_subscriber(
                keys.world_presence, self.on_world_presence, history=True
            )
        ]
        want = None if args.id == "auto" else args.id
        if want is not None:
            self._declare(session, want)
        i, spec = self.join(session)
        if want is None:
            self._declare(session, i)
        with self.lock:
            self.law = build_law(args, spec, i)
            self.dim = spec.world.dim
            self.joined = True
        self._keep.append(session.liveliness().declare_token(keys.agent_presence(i)))
        self.log.info("joined run %s as agent %d (pid %d)", keys.run_id, i, os.getpid())
        if want is None:
            relabel_logging(f"agent[{i}]")
        code = 0
        said = None  # the world_gone_at we have logged about
        while True:
            # steps flush their own telemetry; this loop only catches what a stall leaves
            self.wake.wait(IDLE_WAKE if self.world_gone_at is None and said is None else 0.1)
            self.wake.clear()
            if self.stop.is_set():
                break
            with self.lock:
                if self.tel_buf and time.monotonic() - self.tel_since >= TELEMETRY_AGE:
                    self.flush_telemetry()
            gone = self.world_gone_at
            if gone is not None and said != gone and time.monotonic() - gone >= 0.1:
                said = gone  # by now the session knows whether it lost its router too
                lost = not session.info.routers_zid()
                self.log.warning(
                    "%s; waiting %.1f s for it",
                    "lost the router (and so the world)" if lost else "the world vanished",
                    args.world_timeout,
                )
            elif gone is None and said is not None:
                said = None
                self.log.info("the world is back")
            if gone is not None and time.monotonic() - gone > args.world_timeout:
                self.log.error("the world is gone for %.1f s: exiting", args.world_timeout)
                code = 4
                break
        with self.lock:
            self.flush_telemetry()
        if self.end_reason:
            self.log.info("run ended (%s) after %d steps", self.end_reason, self.steps_done)
        if self.rejects.count:
            self.log.warning("rejected %d message(s)", self.rejects.count)
        return code

    def _declare(self, session: zenoh.Session, i: int) -> None:
        """Publishers and our one subscription, before joining so no beacon is missed."""
        with self.lock:
            self.id = i
        self.cmd_pub = publisher(session, self.keys.command(i), "command")
        self.tel_pub = publisher(session, self.keys.telemetry(i), "telemetry")
        self.beacon_sub = session.declare_subscriber(self.keys.beacon(i), self.on_beacon)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    lean_runtime()
    return process_main("agent", f"agent[{args.id}]", args, AgentProcess)
