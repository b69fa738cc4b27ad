"""``python -m protocol.security init|certs ...``: see :mod:`protocol.security`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocol import security
from protocol.security.certs import have_cryptography, make_certs
from protocol.security.files import init
from protocol.security.names import ROUTER_CN, users_of


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m protocol.security",
        description=security.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    pi = sub.add_parser("init", help="credentials, ACL and Zenoh configs of a run")
    pi.add_argument("dir", type=Path)
    pi.add_argument("--run-id", required=True)
    pi.add_argument("--n", type=int, required=True, help="number of agents (ids 0..n-1)")
    pi.add_argument("--tls", action="store_true", help="also mutual TLS (throwaway CA)")
    pi.add_argument(
        "--auto-agents", action="store_true", help="also a shared 'agent' user for --id auto"
    )
    pi.add_argument(
        "--acl-by-cert", action="store_true", help="ACL subjects by certificate CN (with --tls)"
    )
    hosts_help = "with --tls: a host name or address the router's certificate is valid for"
    pi.add_argument("--router-host", action="append", default=[], help=hosts_help)
    pi.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="make router.json5 a whole router config listening here (for zenohd)",
    )
    pc = sub.add_parser("certs", help="only a throwaway CA and per-process certificates")
    pc.add_argument("dir", type=Path)
    pc.add_argument("--agents", type=int, required=True, help="agent-0 .. agent-<N-1>")
    pc.add_argument("--names", nargs="*", default=[], help="more certificate names")
    pc.add_argument("--router-host", action="append", default=[], help=hosts_help)
    args = p.parse_args(argv)
    if args.cmd == "certs":
        if not have_cryptography():
            print("security: certs needs the cryptography package", file=sys.stderr)
            return 2
        names = [ROUTER_CN, *users_of(args.agents), *args.names]
        make_certs(args.dir, names, router_hosts=args.router_host)
        print(f"CA and {len(names)} certificates in {args.dir}")
        return 0
    if args.acl_by_cert and not args.tls:
        p.error("--acl-by-cert needs --tls")
    s = init(
        args.dir,
        args.run_id,
        args.n,
        args.tls,
        args.auto_agents,
        args.acl_by_cert,
        router_hosts=args.router_host,
        listen=args.listen,
    )
    print(f"secure material of run {args.run_id} in {s.dir} (router config {s.router})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
