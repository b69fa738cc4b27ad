"""The live stream of a recording (Rerun's gRPC server): its flags, checked, and its URL.

Shared by ``python -m recorder`` and ``tools/spawn.py`` (which passes them on to the recorder
process, or to the in-process recorder), so both take the same flags with the same defaults.
"""

from __future__ import annotations

import argparse
import ipaddress
import socket

GRPC_PORT = 9876  # Rerun's usual port for a live stream
SERVE_HOST = "127.0.0.1"  # this host only: the stream has no authentication


def add_stream_args(p: argparse.ArgumentParser) -> None:
    """``--serve``, ``--grpc-port``, ``--serve-host``."""
    p.add_argument("--serve", action="store_true", help="also stream to a live Rerun viewer")
    p.add_argument(
        "--grpc-port",
        type=int,
        default=GRPC_PORT,
        help="port of the live stream (default %(default)s)",
    )
    p.add_argument(
        "--serve-host",
        default=SERVE_HOST,
        help="IP address the live stream listens on (default %(default)s: this host only; "
        "0.0.0.0 for a viewer on another host or outside a container: the stream has no "
        "authentication)",
    )


def check_stream_args(args: argparse.Namespace) -> None:
    """ValueError, saying why, unless ``--serve-host`` is an IP address and ``--grpc-port`` a
    port, and (with ``--serve``) that port free there."""
    try:
        ipaddress.ip_address(args.serve_host)
    except ValueError:
        raise ValueError(
            f"--serve-host must be an IP address (127.0.0.1, 0.0.0.0, ...), got {args.serve_host!r}"
        ) from None
    if not 0 < args.grpc_port < 65536:
        raise ValueError(f"--grpc-port must be in 1..65535, got {args.grpc_port}")
    if getattr(args, "serve", False):
        check_port_free(args.serve_host, args.grpc_port)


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
                f"the live stream cannot listen on {host}:{port} ({e.strerror}): another live "
                "stream or a Rerun viewer may have it; choose a free port with --grpc-port"
            ) from None


def stream_url(serve_host: str, grpc_port: int) -> str:
    """What ``rerun --connect`` takes for a stream on ``serve_host``: this host's name when it
    listens on every interface (0.0.0.0 or ::)."""
    wildcard = ipaddress.ip_address(serve_host).is_unspecified
    host = socket.gethostname() if wildcard else serve_host
    host = f"[{host}]" if ":" in host else host
    return f"rerun+http://{host}:{grpc_port}/proxy"
