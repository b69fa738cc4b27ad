"""What combines the agents' law with the world in one process, without any transport: the
in-process reference runner (``engine.runner``), the one lockstep runs are checked against,
and the batched array engine (``engine.batch``), the fast path for studies and large flocks."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

ENGINES = ("reference", "batch")  # --engine of tools/spawn.py and tools/trials.py


def run_function(name: str) -> Callable[..., Any]:
    """``run(config, record=True, on_step=None)`` of the engine ``name`` (one of ENGINES)."""
    if name == "reference":
        from engine.runner import run
    elif name == "batch":
        from engine.batch import run
    else:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {name!r}")
    return run
