#!/usr/bin/env python
"""Where the time of a lockstep step goes: CPU per process role, and inside an agent's step.

On 2 cores with n agent processes the runtime is bound by CPU, not by latency (from about
n = 30 on), so a step costs what every process spends on it.  This samples the CPU time
(``/proc/<pid>/stat``: user + system) of every process of a run over its middle part and
divides by the steps done meanwhile:

- **lockstep**: ``tools/spawn.py --no-agents`` (router, world, no recorder) and n agents
  forked by this script, each with its beacon callback timed by part (decode, law, encode,
  put, telemetry; the rest of the callback; and outside it, Zenoh's own threads, from the
  agent's first beacon to its last: its start-up, join and exit are not a step's);
- **floor**: ``tools/floor.py``, the same round trips with echo processes (no law).

``tools/bench.py --only profile`` prints the table; by hand::

    python tools/cpu_share.py --n 100 --steps 600

The timing wrappers cost about 1 us each (``time.thread_time`` calls), a few per step.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from protocol.interrupt import exit_with  # noqa: E402
from protocol.parser import Parser  # noqa: E402

HZ = os.sysconf("SC_CLK_TCK")
PARTS = ("decode", "law", "encode", "put", "telemetry")  # timed parts of an agent's step
SAMPLE = 0.25  # s between two samples of every process's CPU time
WINDOW = (0.25, 0.9)  # the part of the run measured (start-up and the end are left out)


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a process (None once it is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / HZ


def descendants(root: int) -> list[int]:
    """``root`` and every process below it."""
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        try:
            tasks = list(Path(f"/proc/{pid}/task").iterdir())
        except OSError:  # gone meanwhile
            continue
        for task in tasks:
            try:
                todo += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
    return out


@dataclass
class Samples:
    """CPU seconds of each pid at each sample time."""

    times: list[float] = field(default_factory=list)
    cpu: list[dict[int, float]] = field(default_factory=list)
    cmdline: dict[int, str] = field(default_factory=dict)  # read once, while they run

    def take(self, roots: list[int]) -> None:
        snap = {}
        for root in roots:
            for pid in descendants(root):
                c = cpu_seconds(pid)
                if c is not None:
                    snap[pid] = c
                if pid not in self.cmdline:
                    try:
                        words = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                        self.cmdline[pid] = b" ".join(words).decode(errors="replace")
                    except OSError:
                        pass
        self.times.append(time.monotonic())
        self.cpu.append(snap)

    def window(self, alive: int) -> tuple[float, dict[int, float]]:
        """(wall seconds, CPU seconds per pid) between WINDOW's fractions of the samples
        that saw at least ``alive`` processes."""
        full = [a for a, s in enumerate(self.cpu) if len(s) >= alive]
        if len(full) < 4:
            raise RuntimeError(
                f"the run ended before samples {SAMPLE} s apart saw every process of it 4 "
                "times: give it more --steps"
            )
        a = full[int(len(full) * WINDOW[0])]
        b = full[min(len(full) - 1, int(len(full) * WINDOW[1]))]
        used = {p: self.cpu[b][p] - c for p, c in self.cpu[a].items() if p in self.cpu[b]}
        return self.times[b] - self.times[a], used


# -- the instrumented agents (run in a child: ``--agents``) -----------------------------------


def _agents(run_id: str, endpoint: str, n: int) -> int:
    """Fork n agents whose beacon callback is timed by part; print one JSON line each."""
    import zenoh  # noqa: F401  (imported once, before the fork, as spawn does)

    from agent import law as law_mod
    from agent import process as ap
    from protocol import messages as msgs
    from protocol.interrupt import die_with_parent

    acc: dict[str, list[float]] = {}

    def timed(name: str, f):  # type: ignore[no-untyped-def]
        def g(*a, **k):  # type: ignore[no-untyped-def]
            t0 = time.thread_time()
            try:
                return f(*a, **k)
            finally:
                e = acc.setdefault(name, [0.0, 0])
                e[0] += time.thread_time() - t0
                e[1] += 1

        return g

    ap.m.decode_beacon = timed("decode", msgs.decode_beacon)  # type: ignore[attr-defined]
    ap.m.command = timed("encode", msgs.command)  # type: ignore[attr-defined]
    law_mod.Agent.step = timed("law", law_mod.Agent.step)  # type: ignore[method-assign]
    ap.AgentProcess.flush_telemetry = timed("telemetry", ap.AgentProcess.flush_telemetry)
    on_beacon = timed("callback", ap.AgentProcess.on_beacon)
    span: list[float] = []  # the process's CPU seconds at the first beacon and after the last

    def spanned(self, sample):  # type: ignore[no-untyped-def]
        if not span:
            span.append(time.process_time())
        try:
            return on_beacon(self, sample)
        finally:
            span[1:] = [time.process_time()]

    ap.AgentProcess.on_beacon = spanned  # type: ignore[method-assign]

    class TimedPut:
        def __init__(self, pub: object) -> None:
            self.pub = pub

        def put(self, payload: bytes) -> None:
            timed("put", self.pub.put)(payload)  # type: ignore[attr-defined]

    declare = ap.AgentProcess._declare

    def _declare(self, session, i):  # type: ignore[no-untyped-def]
        declare(self, session, i)
        self.cmd_pub = TimedPut(self.cmd_pub)

    ap.AgentProcess._declare = _declare  # type: ignore[method-assign]
    pids = []
    for i in range(n):
        pid = os.fork()
        if pid == 0:
            die_with_parent()  # not orphaned when the --agents process is killed
            try:
                ap.main(["--id", str(i), "--run-id", run_id, "--connect", endpoint,
                         "--join-timeout", "120", "--log-level", "WARNING"])  # fmt: skip
                steps = acc.get("callback", [0.0, 0])[1]
                out = {k: v[0] for k, v in acc.items()}
                # from its first beacon to its last: start-up, join and exit left out
                out.update(steps=steps, process=span[-1] - span[0] if span else 0.0)
                os.write(1, (json.dumps(out) + "\n").encode())  # one write: lines stay whole
            finally:
                os._exit(0)
        pids.append(pid)
    for pid in pids:
        os.waitpid(pid, 0)
    return 0


# -- the measurements -------------------------------------------------------------------------


def tied() -> None:
    """A child's ``preexec_fn``: SIGTERM when this process dies (spawn then stops its run as
    on Ctrl-C), so that a killed benchmark leaves no run behind."""
    from protocol.interrupt import die_with_parent

    die_with_parent(signal.SIGTERM)


def router_of(line: str) -> re.Match[str] | None:
    """The router endpoint in spawn's --no-agents line (``... at router tcp/H:P; log ...``):
    group 1."""
    return re.search(r"router (tcp/[^\s;,]+)", line)


class Refused(RuntimeError):
    """spawn.py refused the run's flags (its one line; this tool exits 2)."""


class SpawnFailed(RuntimeError):
    """spawn.py's run failed: its own line, which names its log (kept for it)."""


def lockstep(
    n: int, steps: int, spread: float | None = None, record_dir: str | None = None
) -> dict[str, float]:
    """CPU per step of a lockstep run of n agents: ms per role, us per agent-step by part;
    recorded into ``record_dir`` when given (the recorder is a role then).  spawn's log goes
    there too, or into a temporary folder (never the working folder's ``runs/``), removed
    unless the run failed: the error names the log, which is then kept."""
    tmp = tempfile.mkdtemp(prefix="cpu-share-")
    keep = False
    try:
        return _lockstep(n, steps, spread, record_dir, tmp)
    except SpawnFailed:
        keep = record_dir is None  # (else the log is in record_dir)
        raise
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)


def _lockstep(
    n: int, steps: int, spread: float | None, record_dir: str | None, tmp: str
) -> dict[str, float]:
    rid = f"cpu-{n}-{os.getpid()}"
    cmd = [sys.executable, str(ROOT / "tools" / "spawn.py"), "--n", str(n), "--steps", str(steps),
           "--no-agents", "--quiet", "--run-id", rid,
           "--record-dir", record_dir or tmp]  # fmt: skip
    if not record_dir:
        cmd += ["--no-record"]
    if spread is not None:
        cmd += ["--spread", repr(spread)]
    spawn = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=tied
    )
    agents = None
    try:
        assert spawn.stdout is not None
        head = spawn.stdout.readline()
        found = router_of(head)
        if not found:
            try:  # a refusal ends spawn at once; anything else is killed below
                spawn.wait(timeout=10)
            except subprocess.TimeoutExpired:
                raise RuntimeError(f"spawn did not name its router: {head!r}") from None
            said = (head + spawn.stdout.read()).strip()
            if spawn.returncode == 2:  # spawn refused a flag: its own line says which
                raise Refused(said.splitlines()[-1] if said else "spawn.py refused the run")
            raise RuntimeError(f"spawn.py failed (exit {spawn.returncode}): {said[-500:]!r}")
        agents = subprocess.Popen(
            [sys.executable, __file__, "--agents", rid, found.group(1), str(n)],
            stdout=subprocess.PIPE,
            text=True,
            preexec_fn=tied,
        )
        samples = Samples()
        while spawn.poll() is None:
            samples.take([spawn.pid, agents.pid])
            time.sleep(SAMPLE)
        table = spawn.stdout.read()
        lines, _ = agents.communicate(timeout=60)
    finally:
        for p in (spawn, agents):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    if spawn.returncode != 0:  # a table of part of a run, or none: no figures from it
        said = [ln for ln in table.splitlines() if ln.startswith("spawn: ")]
        log = Path(record_dir or tmp) / f"{rid}.log"
        why = said[0] if said else f"no message; its log: {log}"
        raise SpawnFailed(f"spawn.py failed (exit {spawn.returncode}): {why} (log kept)")
    rate = _table_value(table, "steps/s")
    wall, used = samples.window(n + 4 + bool(record_dir))
    done = rate * wall
    roles = _spawn_roles(spawn.pid, used, agents.pid, samples.cmdline)
    per_agent = [json.loads(x) for x in lines.splitlines() if x.startswith("{")]
    total = {k: sum(a.get(k, 0.0) for a in per_agent) for k in (*PARTS, "callback", "process")}
    agent_steps = sum(a["steps"] for a in per_agent) or 1
    out = {"steps_per_s": rate, "wall_ms": 1e3 / rate}
    for role, secs in roles.items():
        out[f"{role}_ms"] = secs / done * 1e3
    us = 1e6 / agent_steps
    out["agent_us"] = roles["agents"] / (done * n) * 1e6
    for k in PARTS:
        out[f"{k}_us"] = total[k] * us
    out["callback_other_us"] = (total["callback"] - sum(total[k] for k in PARTS)) * us
    out["outside_us"] = (total["process"] - total["callback"]) * us
    return out


def _spawn_roles(
    spawn_pid: int, used: dict[int, float], agents_root: int, cmdline: dict[int, str]
) -> dict[str, float]:
    """CPU seconds by role: router, world, agents (and spawn itself)."""
    roles = {"router": 0.0, "world": 0.0, "recorder": 0.0, "agents": 0.0, "spawn": 0.0}
    for pid, secs in used.items():
        text = cmdline.get(pid, "")
        if "protocol.router" in text:
            roles["router"] += secs
        elif "-m world" in text:
            roles["world"] += secs
        elif "-m recorder" in text:
            roles["recorder"] += secs
        elif pid in (spawn_pid, agents_root):
            roles["spawn"] += secs
        elif "--agents" in text:
            roles["agents"] += secs
    return roles


def floor(n: int, rounds: int) -> dict[str, float]:
    """CPU per round of ``tools/floor.py``: ms of the driver and the router, us per echo."""
    cmd = [sys.executable, str(ROOT / "tools" / "floor.py"), "--n", str(n), "--rounds", str(rounds)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, preexec_fn=tied)
    samples = Samples()
    try:
        while proc.poll() is None:
            samples.take([proc.pid])
            time.sleep(SAMPLE)
        text, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if not text.startswith("rounds/s"):
        raise RuntimeError(f"floor.py failed: {text!r}")
    rate = float(text.split()[1])
    wall, used = samples.window(n + 2)
    done = rate * wall
    kids = sorted(p for p in used if p != proc.pid)
    router = kids[0] if kids else None  # the driver forks its router first
    echo = sum(used[p] for p in kids[1:])
    return {
        "rounds_per_s": rate,
        "driver_ms": used.get(proc.pid, 0.0) / done * 1e3,
        "router_ms": (used[router] if router else 0.0) / done * 1e3,
        "echo_us": echo / (done * n) * 1e6,
    }


def spawn_table(text: str) -> dict[str, str]:
    """spawn.py's summary table (``label  value``, at least two spaces between) as a map;
    other lines of ``text`` give keys no label has."""
    out = {}
    for line in text.splitlines():
        parts = re.split(r"\s{2,}", line.strip(), maxsplit=1)
        if len(parts) == 2:
            out[parts[0]] = parts[1]
    return out


def _table_value(table: str, key: str) -> float:
    vals = spawn_table(table)
    if key not in vals:
        raise RuntimeError(f"no {key} in spawn's table:\n{table}")
    return float(vals[key])


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="tools/cpu_share.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=30, help="agents (default %(default)s)")
    p.add_argument("--steps", type=int, default=600, help="lockstep steps (default %(default)s)")
    p.add_argument("--spread", type=float, help="initial spread, m (default: the scenario's)")
    p.add_argument("--record", action="store_true", help="with the recorder (into a temp dir)")
    p.add_argument("--agents", nargs=3, metavar=("RUN", "ENDPOINT", "N"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.agents:
        return _agents(args.agents[0], args.agents[1], int(args.agents[2]))
    if args.n < 1 or args.steps < 50:
        p.error("--n must be >= 1 and --steps >= 50")
    rec = tempfile.mkdtemp(prefix="cpu-share-rec-") if args.record else None
    try:
        ls = lockstep(args.n, args.steps, args.spread, rec)
        fl = floor(args.n, args.steps)
    except Refused as e:
        print(f"cpu_share: {e}", file=sys.stderr)
        return 2
    except SpawnFailed as e:  # its log (and recording) kept: spawn's line names them
        print(f"cpu_share: {e}", file=sys.stderr)
        rec = None
        return 1
    except RuntimeError as e:  # a run too short to sample, a floor that failed: one line
        print(f"cpu_share: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ncpu_share: interrupted", file=sys.stderr)
        return 130
    finally:
        if rec is not None:
            shutil.rmtree(rec, ignore_errors=True)
    print(json.dumps({"lockstep": ls, "floor": fl}, indent=1))
    return 0


if __name__ == "__main__":
    exit_with(main)
