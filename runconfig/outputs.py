"""Where a run writes: checked before it starts, so that nothing is lost at its end.

A recording, a trace or an export is written during or after a run that may take hours; a
folder that cannot be made or a file that cannot be written there would cost the whole run
(and the world's trace, written by another process, was lost with an exit code 0).  The
tools call these on their output flags first and refuse with the reason (exit 2).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


class OutputError(ValueError):
    """An output path the run could not write (the message names the flag and the reason)."""


def output_dir(path: str | Path, flag: str) -> Path:
    """The folder ``path``, made if it is not there, and checked writable by writing a
    temporary file in it (as root, permission bits say nothing: ``os.access`` says yes)."""
    p = Path(path)
    where = f"{flag} {path}" if flag else f" {path}"
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"{where}: not a folder") from None
    except OSError as e:
        raise OutputError(f"{where}: cannot be made ({e.strerror})") from None
    try:
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as e:
        raise OutputError(f"{where}: cannot be written in ({e.strerror})") from None
    return p


def output_file(path: str | Path, flag: str) -> Path:
    """The file ``path``, checked writable: its folder made (as the writers do) and
    writable, and the file itself, if it is there, writable.  Nothing is written to it."""
    p = Path(path)
    if str(path).endswith(os.sep) or p.is_dir():
        raise OutputError(f"{flag} {path}: a folder, not a file")
    try:
        output_dir(p.parent, "")
    except OutputError as e:
        raise OutputError(f"{flag} {path}: its folder{e}") from None
    if p.exists():
        try:
            with open(p, "ab"):  # appends nothing: the file is as it was
                pass
        except OSError as e:
            raise OutputError(f"{flag} {path}: cannot write it ({e.strerror})") from None
    return p
