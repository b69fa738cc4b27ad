"""Shared fixtures.  Process helpers live in tests/procs.py."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import settings

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("RERUN_ANALYTICS", "false")

from procs import Procs, close_watches  # noqa: E402

# no example database in the repository's .hypothesis/: a run does not depend on earlier ones
settings.register_profile("disagree", database=None)
settings.load_profile("disagree")


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    """Start processes through this; whatever still runs at teardown is killed."""
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        close_watches()
        p.cleanup()


@pytest.fixture
def router(procs: Procs) -> str:
    """A Zenoh router of its own on a free loopback port; yields its endpoint."""
    return procs.router()
