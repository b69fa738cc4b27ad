"""The code is as the guide's standard has it: `ruff check` and `ruff format --check` clean, with
the rules of pyproject.toml.  A lint slip (a line of 102 characters) once went through a green
suite unseen: the suite is what CI runs, so it checks this too."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytest.importorskip("ruff", reason="ruff (in the test extras) is not installed")
PINNED = "0.17."  # pyproject.toml's test extras: another ruff may format otherwise


def ruff(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ruff", *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize("command", [["check"], ["format", "--check"]], ids=" ".join)
def test_ruff_is_clean(command: list[str]) -> None:
    version = ruff("--version").stdout.split()[-1]
    if not version.startswith(PINNED):
        pytest.skip(
            f"ruff {version}, not the {PINNED}x of the test extras: pip install -e '.[test]'"
        )
    out = ruff(*command, "--no-cache", ".")
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
