"""Helpers for tests that start real processes: a router, worlds, agents, recorders.

Every process is started through :class:`Procs`, which kills whatever is still running at
teardown, so a failing test leaves nothing behind.  Waiting is always on a condition with a
deadline (:func:`wait_for`), never a bare sleep.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def tool(name: str) -> Any:
    """A script of tools/ imported as a module (``tool("spawn").main([...])``)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"tool_{name}", ROOT / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # where dataclasses look up a module's annotations
    spec.loader.exec_module(mod)
    return mod


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond: Callable[[], Any], timeout: float, what: str, poll: float = 0.02) -> Any:
    """Poll ``cond`` until it returns something truthy; fail with ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        val = cond()
        if val:
            return val
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        threading.Event().wait(poll)


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e.setdefault("RERUN_ANALYTICS", "false")
    e["PYTHONUNBUFFERED"] = "1"
    return e


def rerun_cli() -> str:
    """Rerun's CLI binary itself: ``python -m rerun`` runs it as a child, which a kill of the
    wrapper leaves behind (and which the wrapper SIGKILLs on Ctrl-C)."""
    import rerun_cli as cli

    return str(Path(cli.__file__).parent / "rerun")


def save_stream(url: str, out: Path) -> subprocess.Popen:
    """Rerun's CLI, as a viewer would, saving the live stream at ``url`` into ``out``: it
    exits by itself, the file written, once the stream's server closes it."""
    cmd = [rerun_cli(), url, "--save", str(out), "--port", str(free_port())]
    return subprocess.Popen(cmd, env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something accepts connections on ``host``:``port`` now."""
    with socket.socket() as c:
        return c.connect_ex((host, port)) == 0


@contextlib.contextmanager
def open_viewer(out: Path, port: int) -> Iterator[subprocess.Popen]:
    """Rerun's CLI as a viewer already open on ``port`` (``rerun --port P``, no window),
    listening when the block starts, saving whatever SDKs send it into ``out`` as it comes;
    stopped with Ctrl-C at the end of the block (which it dies of: wait for what it should
    have saved before), killed if it does not exit."""
    cmd = [rerun_cli(), "--port", str(port), "--save", str(out)]
    viewer = subprocess.Popen(cmd, env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: port_open(port) or viewer.poll() is not None, 60, "the viewer to listen")
        yield viewer
    finally:
        if viewer.poll() is None:
            viewer.send_signal(signal.SIGINT)
        try:
            said, _ = viewer.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            viewer.kill()
            said, _ = viewer.communicate()
        viewer.said = said.decode(errors="replace")  # type: ignore[attr-defined]


class Proc:
    def __init__(self, name: str, popen: subprocess.Popen, log: Path) -> None:
        self.name, self.popen, self.log = name, popen, log

    @property
    def pid(self) -> int:
        return self.popen.pid

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{self.name} did not exit within {timeout} s; log:\n{self.text()[-3000:]}"
            ) from None

    def running(self) -> bool:
        return self.popen.poll() is None


class Procs:
    """Starts processes with their output in log files; :meth:`cleanup` kills the rest."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.all: list[Proc] = []

    def start(self, name: str, args: list[str], **kw: Any) -> Proc:
        log = self.tmp / f"{name.replace(' ', '_')}.log"
        f = open(log, "ab")  # noqa: SIM115
        popen = subprocess.Popen(
            [sys.executable, *args],
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env(),
            cwd=str(self.tmp),
            **kw,
        )
        f.close()
        p = Proc(name, popen, log)
        self.all.append(p)
        return p

    def router(self) -> str:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        p = self.start("router", ["-m", "protocol.router", "--listen", endpoint])
        wait_for(lambda: "router ready" in p.text() or not p.running(), 15, "the router")
        assert p.running(), p.text()
        return endpoint

    def cleanup(self) -> None:
        for p in self.all:
            if p.running():
                with _quiet():
                    os.killpg(p.pid, signal.SIGKILL) if _own_group(p) else p.popen.kill()
        for p in self.all:
            with _quiet():
                p.popen.wait(5)


def _own_group(p: Proc) -> bool:
    try:
        return os.getpgid(p.pid) == p.pid
    except OSError:
        return False


class _quiet:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> bool:
        return True


class Watch:
    """A Zenoh client in the test process that follows a run's world state and end."""

    def __init__(self, endpoint: str, run_id: str, dim: int = 2) -> None:
        import zenoh

        from protocol import messages as m
        from protocol.keys import Keys
        from protocol.transport import make_config

        self.m = m
        self.dim = dim
        self.step = -1
        self.states: dict[int, dict[str, Any]] = {}
        self.end: dict[str, Any] | None = None
        keys = Keys(run_id)
        self.keys = keys
        self.session = zenoh.open(make_config("client", connect=[endpoint]))
        OPEN_WATCHES.add(self)  # closed by the procs fixture if a test fails before close()
        self._subs = [
            self.session.declare_subscriber(keys.state, self._state),
            self.session.declare_subscriber(keys.end, self._end),
        ]

    def _state(self, sample: Any) -> None:
        for msg in self.m.decode_state_any(sample.payload.to_bytes(), self.dim):
            self.states[msg["step"]] = msg
            self.step = max(self.step, msg["step"])

    def _end(self, sample: Any) -> None:
        self.end = self.m.decode_lifecycle(sample.payload.to_bytes())

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def close(self) -> None:
        OPEN_WATCHES.discard(self)
        self.session.close()


OPEN_WATCHES: set[Watch] = set()  # a session left open hangs the test process at its exit


def close_watches() -> None:
    """Close every :class:`Watch` a test left open (one that failed before its close)."""
    for watch in list(OPEN_WATCHES):
        watch.close()


def descendants(pid: int) -> set[int]:
    """All descendants of pid, from /proc."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = (task / "children").read_text().split()
            except OSError:
                continue
            for c in map(int, kids):
                if c not in out:
                    out.add(c)
                    todo.append(c)
    return out


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def cmdline(pid: int) -> bytes:
    """A process's command line, NUL-separated (empty once it has exited)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def working_in(folder: Path) -> set[int]:
    """The processes whose working directory is ``folder`` (spawn's children inherit it)."""
    out = set()
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            with contextlib.suppress(OSError):
                if Path(os.readlink(proc / "cwd")) == folder:
                    out.add(int(proc.name))
    return out


def kill_all(tool: subprocess.Popen, kids: set[int], folder: Path) -> None:
    """Kill ``tool`` (started in a session of its own) with its process group, ``kids`` and
    whatever is left from a tool that exited first (what the tests look for) or outside its
    group (spawn's router): every process working in ``folder``; then reap it."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(tool.pid, signal.SIGKILL)
    for k in kids | working_in(folder):
        if k != os.getpid() and alive(k):
            with contextlib.suppress(ProcessLookupError):
                os.kill(k, signal.SIGKILL)
    tool.wait(5)
