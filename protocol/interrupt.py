"""How the tools stop: SIGTERM taken as Ctrl-C, for the one-process tools (spawn
``--in-process``, trials), a reader that goes away (``| head``) as no error, and a child
that dies with its parent.

No Zenoh here: trials imports it and runs without a session.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import select
import signal
import sys
from collections.abc import Callable, Iterator
from typing import Any, NoReturn

PIPE_CLOSED = 128 + signal.SIGPIPE  # the exit code of a process a closed pipe ended: 141
PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGKILL) -> None:
    """In a child (a ``preexec_fn``, or right after a fork): get ``sig`` when the parent dies,
    so that no process outlives the one that started it (Linux's PR_SET_PDEATHSIG)."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, sig)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_ctrl_c() -> Iterator[None]:
    """Within the block, SIGTERM raises KeyboardInterrupt as Ctrl-C does, so the tool stops
    the same way for both (it closes what it writes and says what it kept); the handler
    from before is put back after (the tests call the tools' ``main`` in their process).

    SIGINT too: a process started with SIGINT ignored (``nohup``, ``cmd &`` in a script)
    inherits the ignoring, and Python then installs no handler of its own, so ``kill -INT``
    of an ``--in-process`` run did nothing (spawn's processes, with their own handlers, did
    stop)."""
    before = {sig: signal.signal(sig, _raise_interrupt) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def exit_with(main: Callable[[], int]) -> NoReturn:
    """``sys.exit(main())`` of a tool, where the reader of its output going away (``review.py
    R | head -3``) ends it quietly with code 141, as SIGPIPE would, instead of a
    BrokenPipeError traceback (Python ignores SIGPIPE, so the write raises)."""
    try:
        code = main()
        sys.stdout.flush()  # here, so that a closed pipe raises here, not at the exit
    except BrokenPipeError:
        if not _stdout_closed():  # another pipe (a child's): a real error, with its traceback
            raise
        devnull = os.open(os.devnull, os.O_WRONLY)  # what is left to flush goes nowhere
        os.dup2(devnull, sys.stdout.fileno())
        code = PIPE_CLOSED
    sys.exit(code)


def _stdout_closed() -> bool:
    """Whether standard output is a pipe whose reader has gone (poll says POLLERR), or a
    socket whose other end has (POLLHUP)."""
    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poll.poll(0))
    except (OSError, ValueError):
        return False
