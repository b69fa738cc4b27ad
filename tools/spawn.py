#!/usr/bin/env python
"""Run a flocking scenario with every agent its own process, talking only through Zenoh.

Starts a Zenoh router (unless --connect names one), the world, the recorder and n agent
processes; shows progress; prints a summary table and the recording's path.  With
--in-process, the same law runs in this one process without any transport.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("RERUN_ANALYTICS", "false")  # no analytics from tools

import zenoh  # noqa: E402

from agent import process as agent_process  # noqa: E402  (imported once, then forked)
from engine import ENGINES  # noqa: E402
from engine.compiled import KERNELS  # noqa: E402  (numba only once a kernel is built)
from protocol import messages as m  # noqa: E402
from protocol.config import ConfigError  # noqa: E402
from protocol.interrupt import die_with_parent, exit_with, sigterm_as_ctrl_c  # noqa: E402
from protocol.keys import Keys, check_run_id  # noqa: E402
from protocol.parser import Parser  # noqa: E402
from protocol.transport import (  # noqa: E402
    Stopper,
    endpoint_address,
    make_config,
    zenoh_reason,
)
from runconfig import cli  # noqa: E402
from runconfig.kinds import HONEST  # noqa: E402
from runconfig.outputs import (  # noqa: E402
    available_bytes,
    file_key,
    free_path,
    output_dir,
    output_file,
)
from runconfig.roles import role_array  # noqa: E402
from runconfig.run import RunConfig  # noqa: E402
from runconfig.stream import LiveStream, add_stream_args  # noqa: E402
from world.process import DEADLINE, MAX_MISSES, lockstep_problem  # noqa: E402
from world.trace import npz_path, part_path  # noqa: E402

STOP_GRACE = 1.5  # s: at the end of a run, children get SIGTERM, then SIGKILL after this
# Ctrl-C or SIGTERM: every process is gone within STOP_BUDGET s of the signal (README).  The
# world and the recorder stop cleanly first (the world's end, the recorder's summary and a
# complete file), then whatever is left is killed; the router goes last (it carries the end
# and the summary)
STOP_BUDGET = 2.0
STOP_END = 0.8  # s after the signal: the world's lifecycle end has come by then ...
STOP_SUMMARY = 1.3  # ... and the recorder's summary (its file closed)
STOP_CHILDREN = 1.6  # ... and the children are gone, else SIGKILL; then the router
# s: the world died: the recorder, stopped, closes its file (a backlog to write, a viewer to
# wait past) within this, as at a run's end, else it is killed and its file is cut
LOST_SUMMARY = 30.0
# s: at a run's end, a world with --trace writes the .npz from its part file (about 1 s for
# 30,000 steps of 100 agents): it is waited for this long before being stopped
TRACE_WAIT = 120.0
AGENT_JOIN_TIMEOUT = 120.0  # s: the world's default --start-timeout
ROUTER_PROBE = 2.0  # s: --connect's router must accept a TCP connection within this


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = Parser(description=__doc__)
    p.add_argument("--in-process", action="store_true", help="run without any transport")
    p.add_argument("--realtime", action="store_true", help="world steps on the wall clock")
    p.add_argument("--run-id", help="run id (default: <scenario>-<seed>-<time>)")
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="join this Zenoh router instead of starting one (tcp/HOST:PORT)",
    )
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh config file for every process")
    # -- secure mode (protocol/security.py) --
    p.add_argument(
        "--secure",
        action="store_true",
        help="router authenticates every process (its own user) and enforces the run's ACL;"
        " credentials in <record-dir>/<run-id>-secure/",
    )
    p.add_argument("--tls", action="store_true", help="--secure over mutual TLS (throwaway CA)")
    # -- end of secure mode --
    p.add_argument("--record-dir", default="runs", help="where recordings go (default runs)")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder")
    add_stream_args(p)  # --serve, --connect-viewer, ... (runconfig/stream.py)
    p.add_argument("--export", metavar="NPZ", help="--in-process: write the run's arrays here")
    p.add_argument(
        "--record-every",
        type=int,
        metavar="K",
        help="--in-process: record and export every K-th step and the last (default: 1 up to "
        "1,000 agents, ceil(n / 1,000) above; above 256 agents per-pair data are sparse)",
    )
    p.add_argument(
        "--trace",
        metavar="NPZ",
        help="the world writes t, x, v, pins of every step here at the end (streamed to "
        "NPZ.part beside it meanwhile: a long run keeps none of it in memory)",
    )
    p.add_argument(
        "--engine",
        choices=ENGINES,
        default="reference",
        help="--in-process: the per-agent reference runner (default) or the batched array "
        "engine (engine/batch.py: the same numbers to 1e-9, much faster for large n)",
    )
    p.add_argument(
        "--kernel",
        choices=KERNELS,
        help="--engine batch: its step compiled (engine/compiled.py) or in numpy (default "
        "auto: compiled where it applies)",
    )
    p.add_argument(
        "--no-agents",
        action="store_true",
        help="start no agent processes (they join from elsewhere)",
    )
    p.add_argument(
        "--deadline",
        type=float,
        help=f"lockstep: seconds the world waits for a step's commands (default {DEADLINE})",
    )
    p.add_argument(
        "--max-misses",
        type=int,
        help=f"lockstep: drop an agent after this many missed steps in a row (default "
        f"{MAX_MISSES})",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_scenario_args(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        _, config = (cli.resolve_args if args.in_process else cli.resolve_for_wire)(args)
        default = f"{config.name}-{config.seed}-{int(time.time())}"
        run_id = check_run_id(default if args.run_id is None else args.run_id)  # "": refused
        live = LiveStream.from_args(args)
        if args.no_record and live.on:
            flag = "--serve" if live.serve else "--connect-viewer"
            raise ValueError(f"{flag} streams the recording: not with --no-record")
        live.check()
    except (ConfigError, ValueError) as e:
        print(f"spawn: {e}", file=sys.stderr)
        return 2
    if args.kernel is not None and not (args.in_process and args.engine == "batch"):
        print("spawn: --kernel goes with --in-process --engine batch", file=sys.stderr)
        return 2
    problem = (
        None if args.in_process else lockstep_problem(args.deadline, args.max_misses, args.realtime)
    )
    if problem:
        print(f"spawn: {problem}", file=sys.stderr)
        return 2
    if not args.in_process and args.engine != "reference":
        print("spawn: --engine batch runs in one process: add --in-process", file=sys.stderr)
        return 2
    if (args.secure or args.tls) and (args.connect or args.zenoh_config):
        which = "--connect" if args.connect else "--zenoh-config"
        mode = "--tls" if args.tls else "--secure"
        print(f"spawn: {mode} starts its own router with its own configuration: not with {which}",
              file=sys.stderr)  # fmt: skip
        return 2
    try:  # last: the folders they make are made only for a run that starts
        if not args.in_process:  # Zenoh reads the config file and the endpoint, then a probe
            connect = [args.connect] if args.connect else None
            make_config("client", connect=connect, config_file=args.zenoh_config)
            if args.connect:
                probe_router(args.connect)
        check_outputs(args)
    except ValueError as e:
        print(f"spawn: {e}", file=sys.stderr)
        return 2
    if args.in_process:
        return run_in_process(args, config, run_id, live)
    args.secure = args.secure or args.tls  # --tls is --secure over TLS
    return Spawner(args, config, run_id, live).run()


# flags of a run of processes that an --in-process run would ignore (flag: its attribute)
PROCESS_FLAGS = {
    "--realtime": "realtime",
    "--connect": "connect",
    "--zenoh-config": "zenoh_config",
    "--secure": "secure",
    "--tls": "tls",
    "--no-agents": "no_agents",
    "--deadline": "deadline",
    "--max-misses": "max_misses",
}


def check_outputs(args: argparse.Namespace) -> None:
    """Refuse, before anything starts, a flag of the other runtime (it would be ignored:
    :data:`PROCESS_FLAGS`, the output flags) or a path the run could not write at its end
    (``runconfig.outputs``)."""
    if args.in_process:
        if args.trace:
            raise ValueError("--trace is the world process's: --in-process writes --export")
        values = {flag: getattr(args, on) for flag, on in PROCESS_FLAGS.items()}
        # `is`, not `in (None, False)`: --deadline 0 or --max-misses 0 equals False
        given = [flag for flag, v in values.items() if v is not None and v is not False]
        if given:
            raise ValueError(f"{', '.join(given)}: for a run of processes, not --in-process")
        if args.record_every is not None and args.record_every < 1:
            raise ValueError(f"--record-every must be >= 1, got {args.record_every}")
        if args.record_every is not None and args.no_record and not args.export:
            raise ValueError("--record-every: with --no-record and no --export, nothing is kept")
        if args.export:
            output_file(args.export, "--export")
        if not args.no_record:
            output_dir(args.record_dir, "--record-dir")
        return
    if args.export:
        raise ValueError("--export goes with --in-process (a run of processes: --trace NPZ)")
    if args.record_every is not None:
        raise ValueError("--record-every goes with --in-process")
    if args.trace:
        output_file(args.trace, "--trace")
    output_dir(args.record_dir, "--record-dir")  # the run's log, and its recording


# -- in-process --------------------------------------------------------------------------


def run_in_process(
    args: argparse.Namespace, config: RunConfig, run_id: str, live: LiveStream
) -> int:
    # imported here, not at the top: the multi-process path forks every agent from this
    # process, and they should not carry Rerun and the engine with them
    from engine import run_function
    from recorder.inprocess import Interrupted, record_run
    from world.export import export_arrays, write_npz
    from world.metrics import settled_time
    from world.pairs import DENSE_PAIRS_MAX_N, default_record_every
    from world.pairs import sparse as is_sparse

    t0 = time.perf_counter()
    path = rrd = None
    for line in live.lines():
        print(line, file=sys.stderr)
    keep = args.export is not None  # the arrays of every step, only for the export
    every = args.record_every if args.record_every is not None else default_record_every(config.n)
    try:
        with sigterm_as_ctrl_c():  # the recording closed, as for Ctrl-C
            if args.engine == "reference" and is_sparse(config.n) and not args.no_record:
                raise ConfigError(
                    f"recording n = {config.n} (> {DENSE_PAIRS_MAX_N}) in-process needs the batch "
                    "engine (--engine batch: per-pair data sparse) or --no-record"
                )
            opts = (
                batch_options(args, config, every)
                if args.engine == "batch"
                else {"progress": progress_line(args)}
            )
            if args.engine != "batch":
                reference_fits(config, keep)
            if args.no_record:
                res = run_function(args.engine)(config, record=keep, **opts)
            else:
                want = Path(args.record_dir) / f"{run_id}.rrd"
                # never overwritten, as the recorder process does, and never beside another
                # run's log: the id's first stem free of both, as a run of processes takes
                rrd = free_path(want, ".log")
                if rrd != want:
                    print(
                        f"spawn: run id {run_id} was used in {args.record_dir}: recording to "
                        f"{rrd} instead", file=sys.stderr,
                    )  # fmt: skip
                res, path = record_run(
                    config,
                    rrd,
                    run_id,
                    record=keep,
                    engine=args.engine,
                    run_options=opts,
                    record_every=every,
                    live=live,
                )
    except ConfigError as e:
        print(f"spawn: {e}", file=sys.stderr)
        return 2
    except Interrupted as e:
        wall = time.perf_counter() - t0
        print(
            f"{tty_newline()}spawn: {e} in {wall:.1f} s; the recording is closed", file=sys.stderr
        )
        if args.export:  # the runner's arrays end with the run; the recording has the steps
            print(
                f"spawn: --export {args.export} was not written (the run did not end); "
                f"python tools/review.py {e.path} --export {args.export} writes the recorded "
                "steps",
                file=sys.stderr,
            )
        print(f"recording: {e.path}")
        return 130
    except MemoryError as e:  # past the check of what is available: a ulimit, another process
        numba = " or --kernel numpy (numba compiles in memory)" if args.engine == "batch" else ""
        print(
            f"{tty_newline()}spawn: out of memory ({str(e) or 'MemoryError'}): the machine or a "
            "limit on this process (ulimit -v) gave less than the run needs; fewer --steps, "
            f"no --export, --no-record{numba}",
            file=sys.stderr,
        )
        steps = getattr(e, "steps_logged", 0)
        if rrd is not None and steps:  # closed by record_run: the states logged (--record-every)
            last = getattr(e, "last_step", None)
            print(
                f"spawn: the recording holds the run up to step {last} ({steps} states)",
                file=sys.stderr,
            )
            print(f"recording: {rrd}")
        return 1
    except KeyboardInterrupt:
        print(f"{tty_newline()}spawn: interrupted", file=sys.stderr)
        if args.export:
            print(f"spawn: --export {args.export} was not written (the run did not end)",
                  file=sys.stderr)  # fmt: skip
        return 130
    if opts.get("progress") and sys.stderr.isatty():
        print(file=sys.stderr)
    wall = time.perf_counter() - t0
    settled = settled_time(res.t, res.metric("max_speed"), res.metric("components"))
    print(
        table(
            {
                "run": run_id,
                "scenario": config.name,
                "agents": config.n,
                "adversaries": adversaries(config),
                "steps": len(res.t) - 1,
                "settled": settled,
                "edges": res.metric("edges")[-1],
                "components": res.metric("components")[-1],
                "violations": res.metric("violations")[-1],
                "wall": wall,
            }
        )
    )
    if args.export:
        arrays = export_arrays(*exported(res, config, every))
        arrays["role"] = role_array(config)
        print(f"export: {write_npz(args.export, arrays)}")
    if path is not None:
        print(f"recording: {path}")
    return 0


def tty_newline() -> str:  # noqa: N802
    """A new line after a terminal's ^C (or progress line), nothing in a file."""
    return "\n" if sys.stderr.isatty() else ""


def exported(res: Any, config: RunConfig, every: int) -> tuple[Any, ...]:
    """(config, t, x, v, pins, d, dhat, extra) of the exported steps (every ``every``-th and
    the last, ``world.pairs.recorded``): the batch engine keeps only those, the reference
    all; ``extra`` has ``k`` when every > 1 and a large flock's sparse pairs."""
    import numpy as np

    from world.envmetrics import ENV_METRIC_NAMES
    from world.pairs import recorded

    k = res.extra.get("k")
    x, v, pins, d, dhat = res.x, res.v, res.pins, res.d, res.dhat
    if k is None:
        k = np.array([a for a in range(len(res.t)) if recorded(a, len(res.t) - 1, every)])
        if len(k) < len(x):  # the reference kept every step: take the exported ones
            x, v, pins = x[k], v[k], pins[k]
            if d is not None:
                d, dhat = d[k], dhat[k]
    extra = dict(res.extra)
    if every > 1:
        extra["k"] = k
    if len(k) < len(res.t):  # per-step extras kept for every step, like t: the exported ones
        for name in (*ENV_METRIC_NAMES, "trust"):  # issue 16's metrics; trust (issue 13)
            if name in extra and len(extra[name]) == len(res.t):
                extra[name] = extra[name][k]
    return config, res.t[k], x, v, pins, d, dhat, extra


RECORD_MAX_BYTES_SHARE = 0.5  # a recording's (n, n) buffers may take this much of the memory


def progress_line(args: argparse.Namespace) -> Callable[[Any], None] | None:
    """An in-process run's progress line on stderr (either engine's ``progress``; None with
    --quiet)."""

    def progress(p: Any) -> None:
        flocks = f"  flocks {p.flocks}" if p.flocks > 1 else ""
        line = f"step {p.k}/{p.steps}{flocks}  {p.rate:,.0f} steps/s"
        end = "\r" if sys.stderr.isatty() else "\n"
        print(line.ljust(60), end=end, file=sys.stderr, flush=True)

    return None if args.quiet else progress


def batch_options(args: argparse.Namespace, config: RunConfig, every: int = 1) -> dict[str, Any]:
    """The batch engine's progress line, memory limit and ``record_every``; refuses a
    recording whose (n, n) buffers (the recorder's heatmap and every step's d, dhat) would not
    fit in memory (a flock above DENSE_PAIRS_MAX_N agents has none: world.pairs)."""
    from recorder.rrd import HEATMAP_COLUMNS
    from recorder.trust_rrd import has_trust
    from world.pairs import sparse

    avail = available_bytes()
    n = config.n
    if not args.no_record and avail is not None and not sparse(n):
        heatmaps = 2 if has_trust(config) else 1  # the trust w_ij heatmap is a second one
        need = (min(HEATMAP_COLUMNS, config.steps + 1) * 12 * heatmaps + 64) * n * n
        if need > RECORD_MAX_BYTES_SHARE * avail:
            raise ConfigError(
                f"recording n = {n} keeps (n, n) arrays per step (the separation heatmap, d, "
                f"dhat{', the trust heatmap' if heatmaps > 1 else ''}): about "
                f"{need / 2**30:.1f} GiB, {avail / 2**30:.1f} GiB available; run with "
                "--no-record (the summary is still printed)"
            )

    return {
        "progress": progress_line(args),
        "memory_limit": avail,
        "record_every": every,
        "kernel": args.kernel or "auto",
    }


def reference_fits(config: RunConfig, keep: bool) -> None:
    """Refuse an in-process run of the reference engine that cannot fit in memory: it keeps
    every step's metrics, and with ``keep`` (an export) every step's arrays, whatever
    ``--record-every`` (``engine.batch.needed_bytes`` for one flock; the batch engine refuses
    its own from the same estimate)."""
    from engine.batch import needed_bytes
    from recorder.trust_rrd import has_trust

    avail = available_bytes()
    need = needed_bytes(1, config.n, config.dim, config.steps, keep, 1, has_trust(config))
    if avail is not None and need > avail:
        how = (
            "no --export, or --engine batch with --record-every K"
            if keep
            else "or a run of processes (it keeps nothing per step in memory)"
        )
        raise ConfigError(
            f"{config.steps:,} steps of n = {config.n} in-process need about "
            f"{need / 2**30:.1f} GiB, {avail / 2**30:.1f} GiB available: fewer --steps, {how}"
        )


def adversaries(config: RunConfig) -> str | None:
    """The table's adversaries row: how many of each kind, and their ids (None: none)."""
    kinds: dict[str, list[int]] = {}
    for i in range(config.n):
        if (role := config.role(i)) != HONEST:
            kinds.setdefault(role, []).append(i)
    return "; ".join(f"{len(ids)} {kind} ({id_ranges(ids)})" for kind, ids in kinds.items()) or None


def id_ranges(ids: list[int]) -> str:
    """``id 5``, ``ids 5, 6``, ``ids 3500-4999``: ascending ids, runs of three or more as
    ranges (a row of 1,500 adversaries stays one line)."""
    parts: list[str] = []
    a = 0
    while a < len(ids):
        b = a
        while b + 1 < len(ids) and ids[b + 1] == ids[b] + 1:
            b += 1
        run = ids[a : b + 1]
        parts += [f"{run[0]}-{run[-1]}"] if len(run) > 2 else [str(i) for i in run]
        a = b + 1
    return f"id{'s' if len(ids) > 1 else ''} {', '.join(parts)}"


def table(s: dict[str, Any]) -> str:
    """The final summary table."""

    def fmt(v: Any, unit: str = "") -> str:
        if v is None:
            return "n/a"
        if isinstance(v, float):
            return f"{v:.0f}{unit}" if v == int(v) and not unit else f"{v:.2f}{unit}"
        return f"{v}{unit}"

    rows = [
        ("run", fmt(s.get("run"))),
        ("scenario", fmt(s.get("scenario"))),
        ("agents", fmt(s.get("agents"))),
        *([("adversaries", s["adversaries"])] if s.get("adversaries") else []),
        ("steps", fmt(s.get("steps"))),
        ("settled time", "never" if s.get("settled") is None else fmt(s["settled"], " s")),
        ("edges", fmt(s.get("edges"))),
        ("components", fmt(s.get("components"))),
        ("violations", fmt(s.get("violations"))),
        ("wall time", fmt(s.get("wall"), " s")),
    ]
    for key, label, unit in (
        ("steps_per_s", "steps/s", ""),
        ("steps_per_s_warm", "steps/s after warm-up", ""),
        ("missed", "missed steps", ""),
        ("dropped", "dropped agents", ""),
        ("left", "agents lost", ""),
        ("age_median_steps", "command age median", " steps"),
        ("age_p99_steps", "command age p99", " steps"),
        ("steps_missing", "recorder: states missing", ""),
        ("telemetry_missing", "recorder: telemetry missing", ""),
        ("recorder_dropped", "recorder: messages dropped", ""),
    ):
        if s.get(key) not in (None, []):
            val = s[key]
            rows.append((label, fmt(len(val) if isinstance(val, list) else val, unit)))
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


# -- multi-process -----------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a tcp/ or tls/ Zenoh endpoint (``tls/[::1]:7447#...``); None for other
    protocols or a malformed address."""
    address = endpoint_address(endpoint)
    if address is None or address[0] not in ("tcp", "tls") or address[2] is None:
        return None
    _, host, port = address
    return (host, port) if host else None


def probe_router(endpoint: str) -> None:
    """--connect, a tcp/ or tls/ endpoint: something must listen there (its processes would
    each wait 15 s for it, then fail)."""
    address = tcp_address(endpoint)
    if address is None:
        return
    try:
        socket.create_connection(address, timeout=ROUTER_PROBE).close()
    except OSError as e:
        raise ValueError(
            f"--connect {endpoint}: no router there ({e.strerror or e}); start one "
            "(python -m protocol.router --listen ENDPOINT) or leave --connect out to have "
            "spawn start its own"
        ) from None


def wait_port(endpoint: str, timeout: float, alive: Any) -> bool:
    """Wait until tcp/HOST:PORT accepts connections (False on timeout or if not alive())."""
    address = tcp_address(endpoint)
    assert address is not None, endpoint
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and alive():
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(address) == 0:
                return True
        time.sleep(0.02)
    return False


class Spawner:
    """Starts and supervises every process of one run."""

    def __init__(
        self, args: argparse.Namespace, config: RunConfig, run_id: str, live: LiveStream
    ) -> None:
        self.args = args
        self.live = live  # checked by main; none without a recording
        self.config = config
        self.run_id = run_id
        self.keys = Keys(run_id)
        self.children: dict[str, subprocess.Popen | int] = {}
        self.stop = Stopper()  # SIGINT, SIGTERM (without locks in the handler: see there)
        self.end: dict[str, Any] | None = None
        self.summary: dict[str, Any] | None = None
        self.state: dict[str, Any] | None = None
        self.got_end = threading.Event()
        self.got_summary = threading.Event()
        self.record_dir = Path(args.record_dir)  # made and checked by main (check_outputs)
        # a run id used before: this run's log and recording both get the next free name
        # (<id>-2.log and <id>-2.rrd), as the recorder never overwrites
        self.log_path = free_path(self.record_dir / f"{run_id}.rrd", ".log").with_suffix(".log")
        self.rec_path: Path | None = None  # the recorder's file, once it is started
        self.lost: str | None = None  # the needed process that exited before the run's end
        # the trace's files as the world writes them, and what was at the part's path before
        # this run: a part left by an earlier run is not this one's to name
        self.trace = npz_path(args.trace).resolve() if args.trace else None
        self.part = part_path(self.trace) if self.trace else None
        self.stale_part = file_key(self.part) if self.part else None
        if args.config:
            self.scen_flags = [f"--config={Path(args.config).resolve()}"]
        else:
            self.scen_flags = cli.scenario_flags(args)

    def _until(self, after_signal: float) -> float:
        """Seconds left until ``after_signal`` s after the stop signal (0 when past)."""
        start = self.stop.signalled_at
        start = start if start is not None else time.monotonic()
        return max(0.0, start + after_signal - time.monotonic())

    def run(self) -> int:
        self.stop.install()
        self.log = open(self.log_path, "ab", buffering=0)  # noqa: SIM115
        try:
            code = self._run()
        finally:
            self.shutdown()
            self.log.close()
        # a world or recorder that failed after the run's end (the world's trace, the
        # recording's last write) failed the run, though the summary came
        failed = [  # (a negative code: killed by that signal, for not exiting in time)
            f"the {name} exited with code {c}"
            for name in ("world", "recorder")
            if (c := self.exit_code(name)) is not None and c != 0
        ]
        if code == 0 and failed:
            print(f"spawn: {', '.join(failed)}; see {self.log_path}", file=sys.stderr)
            tail(self.log_path)
            return 1
        if code == 0 and self.trace is not None:  # written after the world's end: it exited 0
            print(f"trace: {self.trace}")
        return code

    def exit_code(self, name: str) -> int | None:
        """The exit code of a reaped ``python -m`` child (None: none, or not reaped)."""
        child = self.children.get(name)
        return child.returncode if isinstance(child, subprocess.Popen) else None

    def _python(self, name: str, module: str, extra: list[str], own_group: bool = False) -> None:
        """Start ``python -m module``; ``own_group``: out of the terminal's process group, so
        a Ctrl-C does not reach it (the router: it must outlive the others' goodbyes)."""
        cmd = [sys.executable, "-m", module, *extra]
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.children[name] = subprocess.Popen(
            cmd,
            stdout=self.log,
            stderr=self.log,
            stdin=subprocess.DEVNULL,
            env=env,
            preexec_fn=die_with_parent,
            cwd=os.getcwd(),
            process_group=0 if own_group else None,
        )

    def _fork_agent(self, i: int, common: list[str]) -> None:
        pid = os.fork()
        if pid == 0:  # child: become agent i
            code = 1
            try:
                die_with_parent()
                for sig in (signal.SIGINT, signal.SIGTERM):
                    signal.signal(sig, signal.SIG_DFL)
                os.dup2(self.log.fileno(), 1)
                os.dup2(self.log.fileno(), 2)
                code = agent_process.main(["--id", str(i), *common, *self.creds(f"agent-{i}")])
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else 1
                if not isinstance(e.code, int) and e.code is not None:
                    print(e.code, file=sys.stderr)
            except BaseException:
                import traceback

                traceback.print_exc()
            finally:
                os._exit(code)
        self.children[f"agent {i}"] = pid

    # -- secure mode: each process its own credentials (protocol/security.py) --
    secure: Any = None

    def creds(self, user: str) -> list[str]:
        """The flags that make a child authenticate as ``user`` (none unless --secure)."""
        return [f"--zenoh-config={self.secure.config(user)}"] if self.secure else []

    def _init_secure(self) -> list[str]:
        from protocol import security

        # named as the log (<id>-2.log: <id>-2-secure), and never an earlier run's folder, whose
        # agents may still join with its credentials
        out = free_path(self.record_dir / f"{self.log_path.stem}-secure")
        self.secure = security.init(out, self.run_id, self.config.n, tls=self.args.tls)
        return [f"--secure={self.secure.dir}"]

    # -- end of secure mode --

    def _run(self) -> int:
        args = self.args
        transport: list[str] = []
        if args.zenoh_config:
            transport.append(f"--zenoh-config={args.zenoh_config}")
        endpoint = args.connect or self._start_router(transport)
        if endpoint is None:
            return 1
        self._start_processes([*transport, f"--connect={endpoint}"])
        n = self.config.n
        if args.no_agents:  # they come from elsewhere: say how
            creds = f" --zenoh-config {self.secure.config('agent-I')}" if self.secure else ""
            print(
                f"run {self.run_id}: waiting for {n} agents (ids 0-{n - 1}) at router "
                f"{endpoint}; log {self.log_path}\n  each: python -m agent --run-id "
                f"{self.run_id} --connect {endpoint} --id I{creds}",
                file=sys.stderr,
            )
        else:
            print(
                f"run {self.run_id}: {n} agent processes, router {endpoint}, log {self.log_path}",
                file=sys.stderr,
            )
        for line in self.live.lines():
            print(line, file=sys.stderr)
        own = str(self.secure.config("spawn")) if self.secure else args.zenoh_config
        conf = make_config("client", connect=[endpoint], config_file=own)
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as e:
            hint = ""
            if endpoint.startswith("tls/") and not own:  # it listens, but the handshake failed
                hint = (
                    " (a router on tls/ takes clients that trust its certificate: give "
                    "--zenoh-config with the CA, root_ca_certificate: README, Across hosts)"
                )
            print(
                f"spawn: no Zenoh session at {endpoint}: {zenoh_reason(e)}{hint}", file=sys.stderr
            )
            return 1
        with session:
            subs = [  # noqa: F841  (declarations live while referenced)
                session.declare_subscriber(self.keys.progress, self.on_progress),
                session.declare_subscriber(self.keys.end, self.on_end),
                session.declare_subscriber(self.keys.summary, self.on_summary),
            ]
            code = self.supervise()
        if self.end is None:
            if self.stop.is_set() or self.lost is not None:
                self._report_interrupted()
            part = self.part
            # this run's (the world opens it at step 0): not one an earlier run left
            if self.lost == "world" and part is not None and file_key(part) != self.stale_part:
                if part.exists():
                    print(
                        f"spawn: the world's trace was not written; what it had streamed is in "
                        f"{part}: python -m world.trace {part} writes it",
                        file=sys.stderr,
                    )
            return code or 1
        self._report()
        return code

    def _start_router(self, transport: list[str]) -> str | None:
        """A router of this run's own on a free loopback port; its endpoint (None: it failed)."""
        router_flags = self._init_secure() if self.args.secure else transport
        scheme = self.secure.scheme if self.secure else "tcp"
        endpoint = f"{scheme}/127.0.0.1:{free_port()}"
        flags = [f"--listen={endpoint}", *router_flags]
        self._python("router", "protocol.router", flags, own_group=True)
        if not wait_port(endpoint, 15.0, lambda: self.alive("router")):
            print(f"spawn: the router did not start; see {self.log_path}", file=sys.stderr)
            tail(self.log_path)
            return None
        return endpoint

    def _start_processes(self, transport: list[str]) -> None:
        """The world and the recorder, then the agents (forked from this process, before it
        opens any Zenoh session): the world imports while the agents are forked."""
        args = self.args
        common = [f"--run-id={self.run_id}", *transport, *self.scen_flags]
        self._start_world_recorder(common)
        if not args.no_agents:
            # at n = 1,000 on 2 cores the world took over the agents' default 30 s to come up:
            # they wait as long as the world waits for them
            joining = [*common, "--join-timeout", str(AGENT_JOIN_TIMEOUT)]
            for i in range(self.config.n):
                self._fork_agent(i, joining)

    def _start_world_recorder(self, common: list[str]) -> None:
        args = self.args
        if not args.no_record:
            # the free name, as the recorder would choose: spawn then knows the file's path
            self.rec_path = free_path(self.log_path.with_suffix(".rrd"))
            extra = [f"--out={self.rec_path}"]
            extra += self.live.argv()
            self._python("recorder", "recorder", [*common, *extra, *self.creds("recorder")])
        wflags = [] if args.deadline is None else ["--deadline", str(args.deadline)]
        wflags += [] if args.max_misses is None else ["--max-misses", str(args.max_misses)]
        if args.realtime:
            wflags.append("--realtime")
        if args.trace:
            wflags += [f"--trace={Path(args.trace).resolve()}"]
        if not args.no_record:
            wflags.append("--wait-recorder")
        self._python("world", "world", [*common, *wflags, *self.creds("world")])

    def _report(self) -> None:
        """The summary table, from the world's lifecycle end and the recorder's summary."""
        s = dict(self.end.get("stats", {}))
        s.update(run=self.run_id, scenario=self.config.name, agents=self.config.n)
        s.update(adversaries=adversaries(self.config))
        if self.summary is not None:
            keys = ("violations", "settled", "edges", "components")
            for key in (*keys, "steps_missing", "telemetry_missing"):
                if key in self.summary:
                    s[key] = self.summary[key]
            s["recorder_dropped"] = self.summary.get("dropped")
        else:
            s["violations"] = None
        print(table(s))
        self._print_path()

    def _print_path(self) -> None:
        if self.summary is not None and self.summary.get("path"):
            steps = self.summary.get("steps")  # the last step recorded: -1 for none
            none = isinstance(steps, int) and steps < 0
            print(f"recording: {self.summary['path']}{' (no step in it)' if none else ''}")
        elif self.rec_path is not None and self.rec_path.exists():  # no summary (yet)
            rec = self.rec_path
            print(f"recording: {rec} (no summary from the recorder; see {self.log_path})")
        elif self.rec_path is not None:
            print(
                f"spawn: no recording was made (the recorder stopped before it opened "
                f"{self.rec_path}; see {self.log_path})",
                file=sys.stderr,
            )

    def _report_interrupted(self) -> None:
        """Interrupted, or the world or the recorder lost, before the world's end came: the
        steps seen, and the recording."""
        seen = {"run": self.run_id, "scenario": self.config.name, "agents": self.config.n,
                "adversaries": adversaries(self.config)}  # fmt: skip
        print(table({**seen, "steps": (self.state or {}).get("step"), "violations": None}))
        self._print_path()

    # -- supervision ---------------------------------------------------------------------
    def on_progress(self, sample: Any) -> None:
        with contextlib.suppress(m.ProtocolError):
            self.state = m.decode_progress(sample.payload.to_bytes())

    def on_end(self, sample: Any) -> None:
        with contextlib.suppress(m.ProtocolError):
            self.end = m.decode_lifecycle(sample.payload.to_bytes())
            self.got_end.set()

    def on_summary(self, sample: Any) -> None:
        with contextlib.suppress(m.ProtocolError):
            self.summary = m.decode_summary(sample.payload.to_bytes())
            self.got_summary.set()

    def alive(self, name: str) -> bool:
        child = self.children.get(name)
        if child is None:
            return False
        if isinstance(child, int):
            try:
                pid, _ = os.waitpid(child, os.WNOHANG)
            except ChildProcessError:
                return False
            return pid == 0
        return child.poll() is None

    def supervise(self) -> int:
        """Show progress until the run ends, then wait for the summary; returns exit code."""
        cfg = self.config
        bar = Progress(cfg.steps, cfg.world.ts, enabled=not self.args.quiet)
        # the run's own processes: without the recorder, the world would wait for it
        # (--wait-recorder), or run on unrecorded
        needed = ["world"] + ([] if self.args.no_record else ["recorder"])
        while not self.stop.is_set():
            if self.got_end.wait(0.1):
                break
            bar.update(self.state)
            gone = next((name for name in needed if not self.alive(name)), None)
            if gone is not None:
                if not self.got_end.wait(1.0):  # the end message may still be in flight
                    if self.stop.is_set():  # a terminal's Ctrl-C reached it and spawn at once
                        break
                    bar.close()
                    print(f"spawn: the {gone} exited early; see {self.log_path}", file=sys.stderr)
                    tail(self.log_path)
                    self.lost = gone
                    if gone == "world" and self.alive("recorder"):
                        # the recording holds the steps the world sent: closed now, it is whole
                        self._kill("recorder", signal.SIGTERM)
                        until = time.monotonic() + LOST_SUMMARY
                        said = time.monotonic() + 2.0
                        while self.alive("recorder") and time.monotonic() < until:
                            if self.stop.wait(0.05):
                                break
                            if said is not None and time.monotonic() > said:
                                said = None
                                print("spawn: waiting for the recorder to close the recording",
                                      file=sys.stderr)  # fmt: skip
                        self.got_summary.wait(0.5 if not self.stop.is_set() else 0.0)
                    return 1
                break
        bar.update(self.state)
        bar.close()
        # a terminal's Ctrl-C reaches the world too: its end ("interrupted") may come before
        # spawn's own stop flag is set (seen once in the Ctrl-C test on a busy machine)
        if self.stop.is_set() or (self.end or {}).get("reason") == "interrupted":
            print("spawn: interrupted, stopping every process", file=sys.stderr)
            # a terminal's Ctrl-C reaches every child; a SIGTERM to spawn only reaches spawn
            for name in self.children:
                if name != "router" and self.alive(name):
                    self._kill(name, signal.SIGTERM)
            self.got_end.wait(self._until(STOP_END))
            if not self.args.no_record:
                self.got_summary.wait(self._until(STOP_SUMMARY))
            return 130
        if not self.args.no_record:
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline and not self.got_summary.wait(0.2):
                if self.stop.is_set() or not self.alive("recorder"):
                    self.got_summary.wait(0.5)
                    break
            if not self.got_summary.is_set():
                print(f"spawn: no summary from the recorder; see {self.log_path}", file=sys.stderr)
                tail(self.log_path)
                return 1
        reason = (self.end or {}).get("reason")
        return 0 if reason == "done" else 1

    def shutdown(self) -> None:
        """SIGTERM every child still running, SIGKILL after STOP_GRACE; reap them all."""
        order = [n for n in self.children if n.startswith("agent")] + ["recorder", "world"]
        order = [n for n in order if n in self.children] + (
            ["router"] if "router" in self.children else []
        )
        if self.stop.is_set():  # stopping: the children first (in STOP_CHILDREN), the router last
            deadline = time.monotonic() + self._until(STOP_CHILDREN)
            while time.monotonic() < deadline and any(self.alive(n) for n in order[:-1]):
                time.sleep(0.02)
            for name in order[:-1]:
                if self.alive(name):
                    self._kill(name, signal.SIGKILL)
        # agents and world exit by themselves at the end of the run: give them a moment
        deadline = time.monotonic() + (0.0 if self.stop.is_set() else 1.0)
        while time.monotonic() < deadline and any(self.alive(n) for n in order[:-1]):
            self.stop.wait(0.05)
        if self.trace is not None and not self.stop.is_set():  # it writes the trace now
            deadline = time.monotonic() + TRACE_WAIT
            while time.monotonic() < deadline and self.alive("world"):
                if self.stop.wait(0.05):
                    break
        for name in order:
            if self.alive(name):
                self._kill(name, signal.SIGTERM)
        grace = self._until(STOP_BUDGET - 0.1) if self.stop.is_set() else STOP_GRACE
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline and any(self.alive(n) for n in order):
            time.sleep(0.02)
        for name in order:
            if self.alive(name):
                self._kill(name, signal.SIGKILL)
        for name in order:
            child = self.children[name]
            with contextlib.suppress(ChildProcessError):
                if isinstance(child, int):
                    os.waitpid(child, 0)
                else:
                    child.wait()

    def _kill(self, name: str, sig: int) -> None:
        child = self.children[name]
        with contextlib.suppress(ProcessLookupError):
            os.kill(child if isinstance(child, int) else child.pid, sig)


class Progress:
    """One status line on stderr: sim time, steps/s, edges, components."""

    def __init__(self, steps: int, ts: float, enabled: bool = True) -> None:
        self.steps, self.ts = steps, ts
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.t0 = time.monotonic()
        self.last_print = 0.0
        self.last_decile = -1

    def update(self, state: dict[str, Any] | None) -> None:
        if not self.enabled or state is None:
            return
        k = state["step"]
        now = time.monotonic()
        frac = k / self.steps if self.steps else 1.0
        rate = k / (now - self.t0) if now > self.t0 else 0.0
        st = state.get("stats", {})
        width = 24
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        line = (
            f"[{bar}] t={k * self.ts:6.2f}/{self.steps * self.ts:.2f} s  "
            f"{rate:6.0f} steps/s  edges {st.get('edges', '?'):>3}  "
            f"components {st.get('components', '?')}"
        )
        if self.tty:
            if now - self.last_print > 0.1:
                print("\r" + line, end="", file=sys.stderr, flush=True)
                self.last_print = now
        elif int(frac * 10) > self.last_decile:
            self.last_decile = int(frac * 10)
            print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled and self.tty:
            print(file=sys.stderr)


def tail(path: Path, lines: int = 15) -> None:
    try:
        text = path.read_text(errors="replace").splitlines()[-lines:]
    except OSError:
        return
    for line in text:
        print(f"  {line}", file=sys.stderr)


if __name__ == "__main__":
    exit_with(main)
