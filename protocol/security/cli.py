"""Secure mode: per-process credentials, the router's access control, and throwaway TLS certs.

In secure mode the router authenticates every process and enforces, per process, which keys
it may publish on and subscribe to (Zenoh's ``access_control``).  Everything is generated from
the run id and the agent count into one directory::

    python -m protocol.security init DIR --run-id R --n 7 [--tls] [--auto-agents] [--force]
    python -m protocol.security certs DIR --agents 7 [--force]   # only the TLS material

which writes (DIR of mode 0700, every secret in it 0600)

* ``users.txt``: the router's user/password dictionary (``user:password`` a line), one user
  per process: ``world``, ``recorder``, ``spawn`` (the supervisor, and test observers),
  ``agent-0`` ... ``agent-<n-1>`` and, with ``--auto-agents``, a shared ``agent`` user;
* ``acl.json5``: the access-control rules (default deny), see :func:`acl`;
* ``router.json5``: the router's Zenoh config (dictionary, ACL, and TLS with ``--tls``);
* ``<user>.json5``: one Zenoh config per process, its own user and password (and its own
  client certificate with ``--tls``), to pass with ``--zenoh-config``;
* with ``--tls``, ``certs/``: the throwaway CA's certificate ``ca.pem`` and a key and
  certificate per process, valid for 7 days.  The CA's key is never written: nothing can sign
  another certificate for the run.

A DIR that already holds such material (another run's, whose processes could still log in
with it) is refused; ``--force`` deletes it first (the generated files only: ``users.txt``,
``acl.json5``, ``router.json5``, every ``<user>.json5`` and ``certs/*.pem``; with ``certs``,
every ``*.pem`` in DIR), so nothing of the earlier run is left.

The ACL holds only on the router; a client is policed because, with scouting off, the router
is its only way to the others.  The subjects match by username (user/password
authentication); with TLS they additionally must present a certificate signed by the run's CA
(mutual TLS), and a subject can match by the certificate's common name instead
(``cert_common_names``, see :func:`acl`).

Rules, with ``i`` an agent and every key under ``flock/<run>/``:

* agent ``i``: put ``command/i`` and ``telemetry/i``; subscribe ``beacon/i``; liveliness
  token ``presence/agent/i``; query ``join``;
* world: put ``beacon/*``, ``state``, ``progress``, ``lifecycle/*``; subscribe
  ``command/*``; queryable and replies on ``join``; token ``presence/world``;
* recorder: put ``summary``; subscribe ``state``, ``telemetry/*``, ``lifecycle/*``; token
  ``presence/recorder``;
* spawn: subscribe ``progress``, ``lifecycle/*``, ``summary`` (not ``state``: only the
  recorder sees positions);

plus liveliness subscriptions: agents on ``presence/world``, the world on
``presence/agent/*`` and ``presence/recorder``, the recorder on ``presence/world``.  Each
ingress permission is mirrored by the matching egress one (the router delivers a beacon to
agent ``i`` only on ``beacon/i``).  Anything else is denied, and the router logs each denial.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocol.keys import check_run_id
from protocol.parser import Parser
from protocol.security.certs import MaterialExists, have_cryptography, make_certs
from protocol.security.files import init, listen_problem
from protocol.security.names import ROUTER_CN, users_of


def main(argv: list[str] | None = None) -> int:
    p = Parser(
        prog="python -m protocol.security",
        description=__doc__,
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
    force_help = "replace the generated material of an earlier run in DIR (deleted first)"
    pi.add_argument("--force", action="store_true", help=force_help)
    pc = sub.add_parser("certs", help="only a throwaway CA and per-process certificates")
    pc.add_argument("dir", type=Path)
    pc.add_argument("--agents", type=int, required=True, help="agent-0 .. agent-<N-1>")
    pc.add_argument("--names", nargs="*", default=[], help="more certificate names")
    pc.add_argument(
        "--router-host",
        action="append",
        default=[],
        help="a host name or address the router's certificate is valid for",
    )
    pc.add_argument("--force", action="store_true", help="delete every *.pem in DIR first")
    args = p.parse_args(argv)
    try:
        return _run(p, args)
    except MaterialExists as e:
        print(f"security: {e}: --force replaces it", file=sys.stderr)
        return 2
    except OSError as e:  # the folder: not made, not written
        print(f"security: {args.dir}: cannot write there ({e.strerror or e})", file=sys.stderr)
        return 2


def _run(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.cmd == "certs":
        if args.agents < 0:
            p.error(f"--agents must be >= 0, got {args.agents}")
        if not have_cryptography():
            print("security: certs needs the cryptography package", file=sys.stderr)
            return 2
        names = [ROUTER_CN, *users_of(args.agents), *args.names]
        make_certs(args.dir, names, router_hosts=args.router_host, force=args.force)
        print(f"CA and {len(names)} certificates in {args.dir}")
        return 0
    if args.acl_by_cert and not args.tls:
        p.error("--acl-by-cert needs --tls")
    if args.n < 1:
        p.error(f"--n must be >= 1, got {args.n}")
    try:
        check_run_id(args.run_id)
    except ValueError as e:
        p.error(str(e))
    problem = listen_problem(args.listen, args.tls)
    if problem:
        p.error(problem)
    s = init(
        args.dir,
        args.run_id,
        args.n,
        args.tls,
        args.auto_agents,
        args.acl_by_cert,
        router_hosts=args.router_host,
        listen=args.listen,
        force=args.force,
    )
    print(f"secure material of run {args.run_id} in {s.dir} (router config {s.router})")
    return 0
