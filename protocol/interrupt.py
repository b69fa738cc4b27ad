"""SIGTERM taken as Ctrl-C, for the one-process tools (spawn ``--in-process``, trials).

No Zenoh here: trials imports it and runs without a session.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any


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
