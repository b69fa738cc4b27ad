"""Secure mode: per-process credentials, the router's access control, and throwaway TLS certs.

In secure mode the router authenticates every process and enforces, per process, which keys
it may publish on and subscribe to (Zenoh's ``access_control``).  Everything is generated from
the run id and the agent count into one directory::

    python -m protocol.security init DIR --run-id R --n 7 [--tls] [--auto-agents]
    python -m protocol.security certs DIR --agents 7        # only the TLS material

which writes

* ``users.txt``: the router's user/password dictionary (``user:password`` a line), one user
  per process: ``world``, ``recorder``, ``spawn`` (the supervisor, and test observers),
  ``agent-0`` ... ``agent-<n-1>`` and, with ``--auto-agents``, a shared ``agent`` user;
* ``acl.json5``: the access-control rules (default deny), see :func:`acl`;
* ``router.json5``: the router's Zenoh config (dictionary, ACL, and TLS with ``--tls``);
* ``<user>.json5``: one Zenoh config per process, its own user and password (and its own
  client certificate with ``--tls``), to pass with ``--zenoh-config``.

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
* recorder: put ``summary``; subscribe ``state``, ``telemetry/*``, ``lifecycle/*``,
  ``beacon/*``, ``command/*``; token ``presence/recorder``;
* spawn: subscribe ``progress``, ``lifecycle/*``, ``summary`` (not ``state``: only the
  recorder sees positions);

plus liveliness subscriptions: agents on ``presence/world``, the world on
``presence/agent/*`` and ``presence/recorder``, the recorder on ``presence/world``.  Each
ingress permission is mirrored by the matching egress one (the router delivers a beacon to
agent ``i`` only on ``beacon/i``).  Anything else is denied, and the router logs each denial.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import re
import secrets
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.keys import Keys

WORLD, RECORDER, SPAWN, AUTO_AGENT = "world", "recorder", "spawn", "agent"
ROUTER_CN = "router"
USERS_FILE, ACL_FILE, ROUTER_FILE = "users.txt", "acl.json5", "router.json5"
CA_CERT, CA_KEY = "ca.pem", "ca-key.pem"


def agent_user(i: int) -> str:
    return f"agent-{i}"


def users_of(n: int, auto_agents: bool = False) -> list[str]:
    """Every user of a run of n agents (the shared ``agent`` user only with auto ids)."""
    out = [WORLD, RECORDER, SPAWN, *(agent_user(i) for i in range(n))]
    return out + ([AUTO_AGENT] if auto_agents else [])


# -- access control -------------------------------------------------------------------------


@dataclass
class _Grant:
    """Messages on keys, for one user, ingress (from it) or egress (to it)."""

    messages: list[str]
    keys: list[str]
    flow: str


def grants(keys: Keys, user: str) -> list[_Grant]:
    """What one user may do (see the module docstring), with what it must be told.

    A Zenoh 1.x client publisher sends only to subscribers it has been told about, and a
    querier only to known queryables: so where a user may put (query), it is also told
    (egress) of the subscribers (queryables) on those keys, declared as they are (the world's
    subscriber is on ``command/*``, which ``command/3`` does not include: the egress rule is
    on ``command/*``).
    """
    out = _grants(keys, user)
    for g in list(out):
        wide = sorted({_widen(k) for k in g.keys})
        if g.flow == "ingress" and "put" in g.messages:
            out.append(_Grant(["declare_subscriber"], wide, "egress"))
        if g.flow == "ingress" and "query" in g.messages:
            out.append(_Grant(["declare_queryable"], wide, "egress"))
    return out


def _widen(key: str) -> str:
    """``a/b/3`` -> ``a/b/*``: the key with a trailing id made a wildcard."""
    head, _, tail = key.rpartition("/")
    return f"{head}/*" if tail.isdigit() else key


def _grants(keys: Keys, user: str) -> list[_Grant]:
    k = keys
    beacon_all = f"{k.root}/beacon/*"
    ing, egr = "ingress", "egress"
    if user == WORLD:
        return [
            _Grant(["put"], [beacon_all, k.state, k.progress, k.lifecycle_all], ing),
            _Grant(["declare_subscriber"], [k.command_all], ing),
            _Grant(["declare_queryable"], [k.join], ing),
            _Grant(["reply"], [k.join], ing),
            _Grant(["liveliness_token"], [k.world_presence], ing),
            _Grant(
                ["declare_liveliness_subscriber", "liveliness_query"],
                [k.agent_presence_all, k.recorder_presence],
                ing,
            ),
            _Grant(["put"], [k.command_all], egr),
            _Grant(["query"], [k.join], egr),
            _Grant(["liveliness_token"], [k.agent_presence_all, k.recorder_presence], egr),
        ]
    if user == RECORDER:
        subs = [k.state, k.telemetry_all, k.lifecycle_all, beacon_all, k.command_all]
        return [
            _Grant(["put"], [k.summary], ing),
            _Grant(["declare_subscriber"], subs, ing),
            _Grant(["liveliness_token"], [k.recorder_presence], ing),
            _Grant(["declare_liveliness_subscriber", "liveliness_query"], [k.world_presence], ing),
            _Grant(["put"], subs, egr),
            _Grant(["liveliness_token"], [k.world_presence], egr),
        ]
    if user == SPAWN:
        subs = [k.progress, k.lifecycle_all, k.summary]
        return [_Grant(["declare_subscriber"], subs, ing), _Grant(["put"], subs, egr)]
    if user == AUTO_AGENT:
        return _agent_grants(keys, "*")
    if user.startswith("agent-") and user[6:].isdigit():
        return _agent_grants(keys, user[6:])
    raise ValueError(f"unknown user {user!r}")


def _agent_grants(k: Keys, i: str) -> list[_Grant]:
    root = k.root
    ing, egr = "ingress", "egress"
    return [
        _Grant(["put"], [f"{root}/command/{i}", f"{root}/telemetry/{i}"], ing),
        _Grant(["declare_subscriber"], [f"{root}/beacon/{i}"], ing),
        _Grant(["liveliness_token"], [f"{root}/presence/agent/{i}"], ing),
        _Grant(["query"], [k.join], ing),
        _Grant(["declare_liveliness_subscriber", "liveliness_query"], [k.world_presence], ing),
        _Grant(["put"], [f"{root}/beacon/{i}"], egr),
        _Grant(["reply"], [k.join], egr),
        _Grant(["liveliness_token"], [k.world_presence], egr),
    ]


def acl(run_id: str, n: int, auto_agents: bool = False, by_cert: bool = False) -> dict[str, Any]:
    """The router's ``access_control`` section for a run: default deny, one policy per user.

    Subjects match by username; with ``by_cert`` by the TLS certificate's common name (which
    :func:`make_certs` sets to the user name) instead.
    """
    keys = Keys(run_id)
    rules, subjects, policies = [], [], []
    for user in users_of(n, auto_agents):
        ids = []
        for j, g in enumerate(grants(keys, user)):
            rid = f"{user}/{j}"
            rules.append(
                {
                    "id": rid,
                    "permission": "allow",
                    "flows": [g.flow],
                    "messages": g.messages,
                    "key_exprs": g.keys,
                }
            )
            ids.append(rid)
        match = {"cert_common_names": [user]} if by_cert else {"usernames": [user]}
        subjects.append({"id": user, **match})
        policies.append({"id": user, "rules": ids, "subjects": [user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# -- TLS ------------------------------------------------------------------------------------


def make_certs(
    out: Path, names: list[str], days: int = 7, router_hosts: list[str] | None = None
) -> Path:
    """A throwaway CA and one key + certificate per name (CN = name) in ``out``.

    The router's certificate is valid for 127.0.0.1, ::1, localhost and ``router_hosts``
    (names or IP addresses: the host clients name in ``--connect tls/HOST:PORT``).  Needs the
    ``cryptography`` package.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)

    def write_key(path: Path, key: Any) -> None:
        path.write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            )
        )
        path.chmod(0o600)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "disagree throwaway CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    write_key(out / CA_KEY, ca_key)
    (out / CA_CERT).write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        sans: list[x509.GeneralName] = [x509.DNSName(name)]
        if name == ROUTER_CN:
            sans += [
                x509.DNSName("localhost"),
                x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                x509.IPAddress(ipaddress.ip_address("::1")),
            ]
            for host in router_hosts or []:
                try:
                    sans.append(x509.IPAddress(ipaddress.ip_address(host)))
                except ValueError:
                    sans.append(x509.DNSName(host))
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        write_key(out / f"{name}-key.pem", key)
        (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return out


def have_cryptography() -> bool:
    try:
        import cryptography  # noqa: F401
    except ImportError:
        return False
    return True


# -- Zenoh configs --------------------------------------------------------------------------


def client_settings(user: str, password: str, certs: Path | None = None) -> dict[str, Any]:
    """Zenoh config entries (path -> value) for a client authenticating as ``user``."""
    out: dict[str, Any] = {
        "transport/auth/usrpwd/user": user,
        "transport/auth/usrpwd/password": password,
    }
    if certs is not None:
        out.update(
            {
                "transport/link/tls/root_ca_certificate": str(certs / CA_CERT),
                "transport/link/tls/enable_mtls": True,
                "transport/link/tls/connect_certificate": str(certs / f"{user}.pem"),
                "transport/link/tls/connect_private_key": str(certs / f"{user}-key.pem"),
                "transport/link/tls/verify_name_on_connect": True,
            }
        )
    return out


def router_settings(
    users_file: Path, acl_conf: dict[str, Any] | None, certs: Path | None = None
) -> dict[str, Any]:
    """Zenoh config entries for the router: the user dictionary, the ACL, TLS."""
    out: dict[str, Any] = {"transport/auth/usrpwd/dictionary_file": str(users_file)}
    if acl_conf is not None:
        out["access_control"] = acl_conf
    if certs is not None:
        out.update(
            {
                "transport/link/tls/root_ca_certificate": str(certs / CA_CERT),
                "transport/link/tls/enable_mtls": True,
                "transport/link/tls/listen_certificate": str(certs / f"{ROUTER_CN}.pem"),
                "transport/link/tls/listen_private_key": str(certs / f"{ROUTER_CN}-key.pem"),
                "transport/link/protocols": ["tls"],
            }
        )
    return out


# a router's network settings, as protocol.transport.make_config gives them (with listen)
ROUTER_NETWORK: dict[str, Any] = {
    "mode": "router",
    "scouting/multicast/enabled": False,
    "scouting/gossip/enabled": False,
    "transport/shared_memory/enabled": False,
    "transport/unicast/max_sessions": 10000,
    "transport/unicast/max_links": 4,
}


def nest(settings: dict[str, Any]) -> dict[str, Any]:
    """``{"a/b": v}`` -> ``{"a": {"b": v}}``: a config file's shape."""
    out: dict[str, Any] = {}
    for path, val in settings.items():
        node = out
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = val
    return out


def apply(conf: Any, settings: dict[str, Any]) -> Any:
    """Insert ``settings`` (path -> value) into a ``zenoh.Config``; returns it."""
    for path, val in settings.items():
        conf.insert_json5(path, json.dumps(val))
    return conf


def _write_private(path: Path, text: str) -> None:
    path.write_text(text)
    path.chmod(0o600)


@dataclass
class Secure:
    """The generated material of one run (see :func:`init`)."""

    dir: Path
    tls: bool

    def config(self, user: str) -> Path:
        """The Zenoh config file of the process authenticating as ``user``."""
        return self.dir / f"{user}.json5"

    @property
    def router(self) -> Path:
        return self.dir / ROUTER_FILE

    @property
    def scheme(self) -> str:
        return "tls" if self.tls else "tcp"

    def password(self, user: str) -> str:
        for line in (self.dir / USERS_FILE).read_text().splitlines():
            name, _, pw = line.partition(":")
            if name == user:
                return pw
        raise KeyError(user)


def init(
    out: Path,
    run_id: str,
    n: int,
    tls: bool = False,
    auto_agents: bool = False,
    acl_by_cert: bool = False,
    router_hosts: list[str] | None = None,
    listen: list[str] | None = None,
) -> Secure:
    """Write every credential, the ACL and the Zenoh config files of a run into ``out``.

    ``listen``: also make ``router.json5`` a whole router config (router mode, these
    endpoints, scouting and shared memory off, as :func:`protocol.transport.make_config`
    sets them), for a router that takes one file, such as the official ``zenohd`` image.
    """
    if n < 0:
        raise ValueError("n must be >= 0")
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    users = users_of(n, auto_agents)
    pw = {u: secrets.token_urlsafe(18) for u in users}
    _write_private(out / USERS_FILE, "".join(f"{u}:{pw[u]}\n" for u in users))
    certs = None
    if tls:
        if not have_cryptography():
            raise SystemExit("--tls needs the cryptography package: pip install cryptography")
        certs = make_certs(out / "certs", [ROUTER_CN, *users], router_hosts=router_hosts)
    acl_conf = acl(run_id, n, auto_agents, by_cert=acl_by_cert)
    (out / ACL_FILE).write_text(json.dumps({"access_control": acl_conf}, indent=1) + "\n")
    router = router_settings(out / USERS_FILE, acl_conf, certs)
    if listen:
        router = {**ROUTER_NETWORK, "listen/endpoints": list(listen), **router}
    _write_private(out / ROUTER_FILE, json.dumps(nest(router), indent=1) + "\n")
    for u in users:
        _write_private(out / f"{u}.json5", json.dumps(nest(client_settings(u, pw[u], certs))))
    return Secure(out, tls)


# -- the router's log of refusals ---------------------------------------------------------

# Zenoh 1.10 traces every access-control decision (target
# zenoh::net::routing::interceptor::access_control, level TRACE, allowed ones too) and logs a
# refused authentication at DEBUG (zenoh_transport::unicast::establishment::accept), all on
# stdout.  DenialLog turns that into one WARNING per new (user, message, key) refusal.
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m protocol.security", description=__doc__)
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
