"""Where a recording goes besides its file: its flags, checked, and their URLs.

Two ways to watch a run live, both Rerun's own:

- ``--serve``: the recorder hosts Rerun's gRPC server (``rr.GrpcServerSink``) and a viewer
  connects to it (``rerun --connect <url>``), at any time: the server keeps the stream from
  its start for late viewers, up to ``--serve-memory``;
- ``--connect-viewer [URL]``: the recorder connects to a viewer already open (``rerun``, which
  listens on 9876) and streams to it (``rr.GrpcSink``), Rerun's usual "open the viewer, then
  run" workflow.

Shared by ``python -m recorder`` and ``tools/spawn.py`` (which passes them on to the recorder
process, or to the in-process recorder) through :class:`LiveStream`, so both take the same
flags with the same defaults and checks.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import ipaddress
import os
import re
import socket
import stat
import struct
import urllib.parse
from dataclasses import dataclass
from typing import Any

GRPC_PORT = 9876  # Rerun's usual port for a live stream, and the one its viewer listens on
SERVE_HOST = "127.0.0.1"  # this host only: the stream has no authentication
SERVE_MEMORY = "1GiB"  # Rerun's default server_memory_limit
VIEWER_URL = f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"  # a viewer opened with `rerun`
VIEWER_SCHEMES = ("rerun", "rerun+http", "rerun+https")  # what rr.GrpcSink takes
VIEWER_TIMEOUT = 2.0  # s, to find the viewer listening before the run starts
# s a flush may wait for the viewer (--connect-viewer) before it is taken for one that stopped
# reading (frozen, or something on its port that accepts and never answers) and cut off: Rerun
# sends the file and the viewer through one stream, whose flush waits for both, so such a
# viewer held the file up for good.  It is cut off after two such waits in which neither the
# viewer took a byte nor the file grew (recorder.rrd.RunRecorder._flush_past_viewer): 4 s of a
# run at n = 100 in lockstep are about 16,500 messages, inside the recorder's inbox
# (recorder.process.INBOX, 20,000), so nothing is lost meanwhile.
VIEWER_STALL = 2.0
# Rerun's own syntax (re_memory::MemoryLimit::parse), checked here so that a typo stops the
# run before it starts, not the recorder at its first flush
_MEMORY = re.compile(r"(\d+(\.\d+)?) ?(B|kB|MB|GB|TB|KiB|MiB|GiB|TiB)|0|(\d+(\.\d+)?)%")


def add_stream_args(p: argparse.ArgumentParser) -> None:
    """``--serve``, ``--grpc-port``, ``--serve-host``, ``--serve-memory``, ``--connect-viewer``."""
    p.add_argument(
        "--serve",
        action="store_true",
        help="also serve the recording for live Rerun viewers (rerun --connect URL)",
    )
    p.add_argument(
        "--grpc-port",
        type=int,
        default=None,
        help=f"--serve: port of the served stream (default {GRPC_PORT})",
    )
    p.add_argument(
        "--serve-host",
        default=None,
        help=f"--serve: IP address the stream listens on (default {SERVE_HOST}: this host only; "
        "0.0.0.0 for a viewer on another host or outside a container: the stream has no "
        "authentication)",
    )
    p.add_argument(
        "--serve-memory",
        default=None,
        metavar="AMOUNT",
        help="--serve: most memory the stream keeps for viewers that connect late, as Rerun "
        f"writes it (default {SERVE_MEMORY}; 500MB, 2GiB, 10%% of the RAM); past it, the "
        "oldest steps are gone from the stream (never from the file)",
    )
    p.add_argument(
        "--connect-viewer",
        nargs="?",
        const=VIEWER_URL,
        default=None,
        metavar="URL",
        help="also stream the recording to a Rerun viewer already open (default URL "
        f"{VIEWER_URL}: the viewer `rerun` opens on this host)",
    )


@dataclass(frozen=True)
class LiveStream:
    """A recording's live streams: Rerun's server for viewers that connect (``serve`` on
    ``host``:``port``, keeping up to ``memory``) and a viewer to stream to (``viewer``, a URL;
    None: none)."""

    serve: bool = False
    port: int = GRPC_PORT
    host: str = SERVE_HOST
    memory: str = SERVE_MEMORY
    viewer: str | None = None
    stall: float = VIEWER_STALL  # s: see VIEWER_STALL

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> LiveStream:
        """From the flags of :func:`add_stream_args`; ValueError for a flag of the served
        stream without ``--serve`` (it would be ignored)."""
        given = {"--grpc-port": args.grpc_port, "--serve-host": args.serve_host,
                 "--serve-memory": args.serve_memory}  # fmt: skip
        stray = [flag for flag, value in given.items() if value is not None]
        if stray and not args.serve:
            raise ValueError(f"{', '.join(stray)} go(es) with --serve (the served stream's)")
        return cls(
            serve=args.serve,
            port=GRPC_PORT if args.grpc_port is None else args.grpc_port,
            host=SERVE_HOST if args.serve_host is None else args.serve_host,
            memory=SERVE_MEMORY if args.serve_memory is None else args.serve_memory,
            viewer=args.connect_viewer,
        )

    @property
    def on(self) -> bool:
        """Whether there is any live stream."""
        return self.serve or self.viewer is not None

    @property
    def url(self) -> str:
        """What ``rerun --connect`` takes for the served stream."""
        return stream_url(self.host, self.port)

    def names_viewer(self, message: str) -> bool:
        """Whether Rerun's error ``message`` is about the viewer's connection (its client
        names the URL's host and port, ``uri: rerun+http://HOST:PORT/proxy``)."""
        if self.viewer is None:
            return False
        # as Rerun writes it: the host in lower case, the port without leading zeros (the URL
        # as typed, rerun+http://LOCALHOST:9876/proxy, did not match, and a closed viewer was
        # taken for a failure of the file)
        parts = urllib.parse.urlsplit(self.viewer)
        host = parts.hostname or ""
        with contextlib.suppress(ValueError):  # an address as Rerun writes it: [::1], not
            host = ipaddress.ip_address(host).compressed  # [0:0:0:0:0:0:0:1]
        return f"{bracketed(host)}:{parts.port}" in message  # [::1]:PORT too

    def viewer_sockets(self) -> list[socket.socket]:
        """Copies of this process's connections to the viewer (``viewer``'s address; the
        caller closes them): Rerun's client's own, which it does not expose.  Linux
        (``/proc/self/fd``); elsewhere none are found."""
        if self.viewer is None:
            return []
        parts = urllib.parse.urlsplit(self.viewer)
        try:
            peers = _peers(parts.hostname or "", parts.port or 0)
            fds = [int(fd) for fd in os.listdir("/proc/self/fd")]
        except (OSError, ValueError):
            return []
        found, seen = [], set()
        for fd in fds:
            with contextlib.suppress(OSError):  # gone meanwhile, or no connected socket
                st = os.fstat(fd)
                if not stat.S_ISSOCK(st.st_mode) or (st.st_dev, st.st_ino) in seen:
                    continue  # (a copy made below may take a number listed: seen once)
                s = socket.socket(fileno=os.dup(fd))  # a copy: the fd stays Rerun's
                inet = s.family in (socket.AF_INET, socket.AF_INET6)
                try:
                    peer = s.getpeername() if inet else None
                except OSError:
                    peer = None
                if peer is not None and (_ip(peer[0]), peer[1]) in peers:
                    seen.add((st.st_dev, st.st_ino))
                    found.append(s)
                else:
                    s.close()
        return found

    def viewer_progress(self) -> int | None:
        """Bytes the viewer has taken so far over every connection to it (TCP_INFO's
        bytes_acked): a viewer that reads, even over a slow link, takes more; one that
        stopped reading takes nothing once the buffers between are full.  None when no
        connection to it is found (not Linux, or none open)."""
        socks = self.viewer_sockets()
        try:
            return sum(_acked(s) for s in socks) if socks else None
        finally:
            for s in socks:
                s.close()

    def cut_viewer(self) -> int:
        """Shut down this process's connections to the viewer, and return how many there
        were.  Rerun's client, whose sockets they are, then fails on them and stops waiting
        (nor does it connect again): the way to let go of a viewer that stopped reading,
        since Rerun's flush, disconnect and even dropping the stream wait for it without
        end."""
        socks = self.viewer_sockets()
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()
        return len(socks)

    def argv(self) -> list[str]:
        """The flags that give a recorder process this stream."""
        out = []
        if self.serve:
            out += ["--serve", "--grpc-port", str(self.port), "--serve-host", self.host]
            out += ["--serve-memory", self.memory]
        if self.viewer is not None:
            out += ["--connect-viewer", self.viewer]
        return out

    def lines(self) -> list[str]:
        """What to tell the user who started the run."""
        out = [f"live stream: rerun --connect {self.url}"] if self.serve else []
        if self.viewer is not None:
            out.append(f"streaming to the viewer at {self.viewer}")
        return out

    def check(self) -> None:
        """ValueError, saying why, unless the host is an IP address, the port a port, the
        memory in Rerun's syntax, and (with ``serve``) that port free there and (with
        ``viewer``) a viewer listening at that URL, now."""
        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            raise ValueError(
                f"--serve-host must be an IP address (127.0.0.1, 0.0.0.0, ...), got {self.host!r}"
            ) from None
        if not 0 < self.port < 65536:
            raise ValueError(f"--grpc-port must be in 1..65535, got {self.port}")
        m = _MEMORY.fullmatch(self.memory)
        if m is None or (m.group(4) is not None and float(m.group(4)) > 100):
            raise ValueError(
                f"--serve-memory takes an amount such as 1GiB, 500MB or 10% (of the RAM), "
                f"got {self.memory!r}"
            )
        if self.serve:
            check_port_free(self.host, self.port)
        if self.viewer is not None:
            check_viewer(self.viewer)


def _acked(s: socket.socket) -> int:
    """Bytes a TCP socket's peer has acknowledged (Linux's tcp_info.tcpi_bytes_acked, a u64 at
    byte 120; Linux 4.1 on)."""
    info = s.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 232)
    return struct.unpack_from("Q", info, 120)[0]


@functools.lru_cache(maxsize=8)
def _peers(host: str, port: int) -> frozenset[tuple[Any, int]]:
    """The addresses ``host``:``port`` resolves to, once (a lookup that fails raises, and is
    tried again next time)."""
    infos = socket.getaddrinfo(host, port, proto=socket.IPPROTO_TCP)
    return frozenset((_ip(info[4][0]), port) for info in infos)


def _ip(address: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """An address as one to compare: an IPv4 one mapped into IPv6 (``::ffff:127.0.0.1``, a
    dual-stack socket's peer) as the IPv4 one."""
    ip = ipaddress.ip_address(address.split("%")[0])  # fe80::1%eth0: the zone is no part
    return ip.ipv4_mapped or ip if isinstance(ip, ipaddress.IPv6Address) else ip


def check_stream_args(args: argparse.Namespace) -> LiveStream:
    """The live stream the flags ask for; ValueError, saying why, if they are wrong
    (:meth:`LiveStream.check`)."""
    live = LiveStream.from_args(args)
    live.check()
    return live


def bracketed(host: str) -> str:
    """An IP address as Rerun's server takes it and as a URL writes it: an IPv6 one in
    brackets (``[::1]``: Rerun refuses ``::1`` as "invalid socket address syntax")."""
    return f"[{host}]" if ":" in host else host


def check_port_free(host: str, port: int) -> None:
    """ValueError unless a server could listen on ``host``:``port`` now.  Rerun's server
    fails on a taken port only in its own thread, later: the recorder would stop at its
    first flush, with the run waiting for it (a Rerun viewer listens on 9876 itself)."""
    family = socket.AF_INET6 if ipaddress.ip_address(host).version == 6 else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers bind
        try:
            s.bind((host, port))
        except OSError as e:
            raise ValueError(
                f"the live stream cannot listen on {bracketed(host)}:{port} ({e.strerror}): "
                "another live "
                "stream or a Rerun viewer may have it; choose a free port with --grpc-port"
            ) from None


def check_viewer(url: str) -> None:
    """ValueError unless ``url`` is a viewer's URL (``rerun+http://HOST:PORT/proxy``) and
    something listens there now.  Rerun's client would otherwise hold every log call for
    seconds while it tries, and then fail the recorder's flush."""
    parts = urllib.parse.urlsplit(url)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme not in VIEWER_SCHEMES or parts.path != "/proxy" or not parts.hostname:
        port = None
    if port is None:
        raise ValueError(
            f"--connect-viewer takes a viewer's URL with its port, such as {VIEWER_URL}, "
            f"got {url!r}"
        )
    try:
        socket.create_connection((parts.hostname, port), timeout=VIEWER_TIMEOUT).close()
    except OSError as e:
        raise ValueError(
            f"no Rerun viewer answers at {url} ({e.strerror or e}): open one first (`rerun` "
            f"listens on {GRPC_PORT}), or record with --serve and connect the viewer to the run"
        ) from None


def stream_url(serve_host: str, grpc_port: int) -> str:
    """What ``rerun --connect`` takes for a stream on ``serve_host``: this host's name when it
    listens on every interface (0.0.0.0 or ::)."""
    wildcard = ipaddress.ip_address(serve_host).is_unspecified
    host = socket.gethostname() if wildcard else serve_host
    return f"rerun+http://{bracketed(host)}:{grpc_port}/proxy"
