"""The router's log of refusals, read from Zenoh's own trace of its access control."""

from __future__ import annotations

import os
import re
import sys
import threading
from typing import Any

LOG_DIRECTIVES = (
    "warn,zenoh::net::routing::interceptor::access_control=trace,"
    "zenoh_transport::unicast::establishment::accept=debug"
)
_DENIED = re.compile(
    r"access_control: (?:Using cached result: )?(?P<zid>[0-9a-f]+)(?: on (?P<subject>\S+))? "
    r"is unauthorized to (?P<what>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)"
)
_CACHING = re.compile(r"caching permissions for `(?P<key>[^`]+)`")
_THREAD = re.compile(r"ThreadId\((\d+)\)")
_USER = re.compile(r"Username\(([^)]*)\)")
_AUTH = re.compile(r"UsrPwd extension - Recv \w+\. (?P<why>[^.]*)\.")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class DenialLog:
    """Zenoh's own log on stdout, filtered into ``log`` (see LOG_DIRECTIVES).

    Only ingress refusals (a client trying something) are reported; egress ones are the
    router declining to tell a client about others' declarations, which is normal.  When a
    client declares a key, Zenoh first evaluates (and traces) every kind of message on it
    for its cache; those lines are not attempts and are skipped: the attempts that follow
    show as "Using cached result".  Other Zenoh lines (warnings, errors) pass through to the
    original stdout.
    """

    def __init__(self, log: Any) -> None:
        self.log = log
        self.users: dict[str, str] = {}  # zid -> user
        self.seen: dict[tuple[str, str, str], int] = {}
        self.refused_auth = 0
        self.auth_seen: dict[str, int] = {}
        self.caching: dict[str, str] = {}  # Zenoh thread -> key being cached
        self.lock = threading.Lock()

    def install(self) -> DenialLog:
        """Route fd 1 through a pipe read by a thread; sys.stdout keeps the real stdout."""
        sys.stdout.flush()
        real = os.dup(1)
        r, w = os.pipe()
        os.dup2(w, 1)
        os.close(w)
        self.out = os.fdopen(real, "w", buffering=1)
        sys.stdout = self.out
        self.thread = threading.Thread(target=self._read, args=(r,), daemon=True)
        self.thread.start()
        return self

    def _read(self, fd: int) -> None:
        with os.fdopen(fd, "r", errors="replace") as f:
            for line in f:
                self.feed(line)

    def feed(self, line: str) -> None:
        if "access_control" not in line and "UsrPwd" not in line:
            if "TRACE" not in line and "DEBUG" not in line:
                self.out.write(line)
            return
        if "is authorized" in line:
            return
        line = _ANSI.sub("", line)
        th = _THREAD.search(line)
        thread = th.group(1) if th else ""
        c = _CACHING.search(line)
        if c is not None:
            self.caching[thread] = c["key"]
            return
        m = _DENIED.search(line)
        if m is not None:
            cached = "Using cached result" in line
            if not cached and self.caching.get(thread) == m["key"]:
                self._learn(m)  # evaluated for the cache, not attempted
                return
            self.caching.pop(thread, None)
            self._denied(m)
            return
        a = _AUTH.search(line)
        if a is not None:
            with self.lock:
                self.refused_auth += 1
                n = self.auth_seen[a["why"]] = self.auth_seen.get(a["why"], 0) + 1
            if n == 1 or n in (10, 100, 1000) or n % 10000 == 0:
                self.log.warning(
                    "refused a connection: authentication failed (%s; %d time(s))", a["why"], n
                )

    def _learn(self, m: re.Match[str]) -> None:
        if m["subject"]:
            u = _USER.search(m["subject"])
            self.users[m["zid"]] = u.group(1) if u else m["subject"]

    def _denied(self, m: re.Match[str]) -> None:
        zid = m["zid"]
        self._learn(m)
        if m["flow"] != "ingress":
            return
        user = self.users.get(zid, zid)
        what = " ".join(m["what"].replace("Declare/Undeclare", "declare").split()).lower()
        if what.startswith("liveliness token"):
            what = "declare " + what
        key = (user, what, m["key"])
        with self.lock:
            n = self.seen[key] = self.seen.get(key, 0) + 1
        if n == 1 or n in (10, 100, 1000, 10000) or n % 100000 == 0:
            self.log.warning("denied: %s may not %s on %s (%d time(s))", user, what, m["key"], n)

    def summary(self) -> str:
        with self.lock:
            total = sum(self.seen.values())
            return (
                f"{total} refused message(s) of {len(self.seen)} kind(s), "
                f"{self.refused_auth} refused connection attempt(s)"
            )
