"""Where a run writes: checked before it starts, so that nothing is lost at its end.

A recording, a trace or an export is written during or after a run that may take hours; a
folder that cannot be made or a file that cannot be written there would cost the whole run
(and the world's trace, written by another process, was lost with an exit code 0).  The
tools call these on their output flags first and refuse with the reason (exit 2).
"""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def available_bytes() -> int | None:
    """The memory a run may still take, bytes: MemAvailable of /proc/meminfo (None where
    there is none). One reading for every memory check (spawn's recording buffers, the batch
    engine's limit, review's arrays): free pages alone leave out the page cache the kernel
    gives back, and refused runs that fit."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


class OutputError(ValueError):
    """An output path the run could not write (the message names the flag and the reason)."""


def _folder_problem(p: Path) -> str | None:
    """Why the folder ``p`` cannot be written in, after trying to make it (None: it can)."""
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        return "not a folder"
    except OSError as e:
        return f"cannot be made ({e.strerror})"
    try:  # as root, permission bits say nothing (os.access says yes): write a file
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as e:  # (/proc says "No such file or directory" of a folder that is there)
        why = "no file can be made there" if e.errno == errno.ENOENT else e.strerror
        return f"cannot be written in ({why})"
    return None


def output_dir(path: str | Path, flag: str) -> Path:
    """The folder ``path``, made if it is not there, and checked writable."""
    p = Path(path)
    problem = _folder_problem(p)
    if problem:
        raise OutputError(f"{flag} {path}: {problem}")
    return p


def output_file(path: str | Path, flag: str) -> Path:
    """The file ``path``, checked writable: its folder made (as the writers do) and
    writable, and the file itself, if it is there, writable.  Nothing is written to it."""
    p = Path(path)
    if str(path).endswith(os.sep) or p.is_dir():
        raise OutputError(f"{flag} {path}: a folder, not a file")
    problem = _folder_problem(p.parent)
    if problem:
        raise OutputError(f"{flag} {path}: its folder {p.parent}: {problem}")
    if p.exists():
        try:
            with open(p, "ab"):  # appends nothing: the file is as it was
                pass
        except OSError as e:
            raise OutputError(f"{flag} {path}: cannot write it ({e.strerror})") from None
    return p


def free_path(path: Path, *also: str) -> Path:
    """``path``, or ``<stem>-2<suffix>``, ``-3``... : the first that does not exist yet (a
    recording is never overwritten); with ``also`` (suffixes), the first stem with no file of
    any of those suffixes either (a run's recording and its log: ``<id>-2.rrd``,
    ``<id>-2.log``)."""

    def taken(p: Path) -> bool:
        return p.exists() or any(p.with_suffix(s).exists() for s in also)

    if not taken(path):
        return path
    n = 2
    while taken(alt := path.with_name(f"{path.stem}-{n}{path.suffix}")):
        n += 1
    return alt


def file_key(path: Path) -> tuple[int, int, int] | None:
    """What tells one file at ``path`` from the next (inode, mtime in ns, size; None: no
    file): a file left there earlier is not one written since, whatever the clocks say."""
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_ino, st.st_mtime_ns, st.st_size)


def write_whole(path: Path, write: Callable[[Path], object]) -> None:
    """``write`` the file into a ``.part`` beside ``path``, then move it into place: a kill or
    a full disk leaves the file of before (or none), never half of one."""
    part = path.with_name(path.name + ".part")
    try:
        write(part)
        os.replace(part, path)
    finally:
        part.unlink(missing_ok=True)
