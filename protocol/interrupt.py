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
    from before is put back after (the tests call the tools' ``main`` in their process)."""
    before = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)
