"""Writing a secure run's material: credentials, the ACL, one Zenoh config per process."""

from __future__ import annotations

import json
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.security.acl import acl
from protocol.security.certs import MaterialExists, cert_files, have_cryptography, make_certs
from protocol.security.names import (
    ACL_FILE,
    CA_CERT,
    CERTS_DIR,
    ROUTER_CN,
    ROUTER_FILE,
    USERS_FILE,
    is_user,
    pinned,
    session_zid,
    users_of,
)
from protocol.security.private import private_dir, write_private
from protocol.transport import DATA_LOW_BATCHES


def client_settings(user: str, password: str, certs: Path | None = None) -> dict[str, Any]:
    """Zenoh config entries (path -> value) for a client authenticating as ``user``."""
    out: dict[str, Any] = {
        "transport/auth/usrpwd/user": user,
        "transport/auth/usrpwd/password": password,
    }
    if pinned(user):
        out["id"] = session_zid(user, password)  # the ACL allows this session only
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
    "transport/link/tx/queue/size/data_low": DATA_LOW_BATCHES,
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


def generated(out: Path) -> list[Path]:
    """The files in ``out`` that :func:`init` writes, of this or any earlier run: the
    dictionary, the ACL, the router's config, ``<user>.json5`` of every possible user and
    the certificates in ``certs/``."""
    if not out.is_dir():
        return []
    top = [out / f for f in (USERS_FILE, ACL_FILE, ROUTER_FILE) if (out / f).is_file()]
    configs = [f for f in out.glob("*.json5") if f.name != ROUTER_FILE and is_user(f.stem)]
    return sorted({*top, *configs}) + cert_files(out / CERTS_DIR)


def listen_problem(listen: list[str], tls: bool) -> str | None:
    """Why a router made by ``init`` could not listen on ``listen`` (None: it can): a TLS
    router takes TLS only, and a TLS endpoint needs the certificates of ``--tls``."""
    for ep in listen:
        scheme = ep.split("/", 1)[0]
        if tls and scheme != "tls":
            return f"--listen {ep}: with --tls the router accepts TLS only: use tls/HOST:PORT"
        if not tls and scheme == "tls":
            return f"--listen {ep}: a TLS endpoint needs --tls (the router's certificate)"
    return None


def init(
    out: Path,
    run_id: str,
    n: int,
    tls: bool = False,
    auto_agents: bool = False,
    acl_by_cert: bool = False,
    router_hosts: list[str] | None = None,
    listen: list[str] | None = None,
    force: bool = False,
) -> Secure:
    """Write every credential, the ACL and the Zenoh config files of a run into ``out``
    (a folder of mode 0700; every file in it 0600, created so).

    ``listen``: also make ``router.json5`` a whole router config (router mode, these
    endpoints, scouting and shared memory off, as :func:`protocol.transport.make_config`
    sets them), for a router that takes one file, such as the official ``zenohd`` image.

    A folder that already holds such material (:func:`generated`: another run's, whose
    processes may still log in with it) is refused (:class:`MaterialExists`) unless ``force``,
    which first deletes that material, so no stale ``agent-<i>.json5`` or certificate is
    left.  Other files in ``out`` are left alone.
    """
    if n < 0:
        raise ValueError("n must be >= 0")
    problem = listen_problem(listen or [], tls)
    if problem:
        raise ValueError(problem)
    if tls and not have_cryptography():
        raise SystemExit(
            "--tls needs the cryptography package: pip install -e '.[secure]' "
            "(or pip install cryptography)"
        )
    out = Path(out).resolve()
    old = generated(out)
    if old and not force:
        names = ", ".join(str(f.relative_to(out)) for f in old[:3])
        raise MaterialExists(f"{out} already holds a run's material ({names}, ...)")
    private_dir(out)
    for f in old:
        f.unlink()
    if (out / CERTS_DIR).is_dir() and not any((out / CERTS_DIR).iterdir()):
        (out / CERTS_DIR).rmdir()  # an earlier --tls run's, now empty
    users = users_of(n, auto_agents)
    pw = {u: secrets.token_urlsafe(18) for u in users}
    write_private(out / USERS_FILE, "".join(f"{u}:{pw[u]}\n" for u in users))
    certs = None
    if tls:
        certs = make_certs(out / CERTS_DIR, [ROUTER_CN, *users], router_hosts=router_hosts)
    zids = {u: session_zid(u, pw[u]) for u in users if pinned(u)}
    acl_conf = acl(run_id, n, auto_agents, by_cert=acl_by_cert, zids=zids)
    write_private(out / ACL_FILE, json.dumps({"access_control": acl_conf}, indent=1) + "\n")
    router = router_settings(out / USERS_FILE, acl_conf, certs)
    if listen:
        router = {**ROUTER_NETWORK, "listen/endpoints": list(listen), **router}
    write_private(out / ROUTER_FILE, json.dumps(nest(router), indent=1) + "\n")
    for u in users:
        write_private(out / f"{u}.json5", json.dumps(nest(client_settings(u, pw[u], certs))))
    return Secure(out, tls)


# -- the router's log of refusals ---------------------------------------------------------

# Zenoh 1.10 traces every access-control decision (target
# zenoh::net::routing::interceptor::access_control, level TRACE, allowed ones too) and logs a
# refused authentication at DEBUG (zenoh_transport::unicast::establishment::accept), all on
# stdout.  DenialLog turns that into one WARNING per new (user, message, key) refusal.
