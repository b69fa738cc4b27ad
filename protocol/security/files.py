"""Writing a secure run's material: credentials, the ACL, one Zenoh config per process."""

from __future__ import annotations

import json
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.security.acl import acl
from protocol.security.certs import have_cryptography, make_certs
from protocol.security.names import (
    ACL_FILE,
    CA_CERT,
    ROUTER_CN,
    ROUTER_FILE,
    USERS_FILE,
    pinned,
    session_zid,
    users_of,
)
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
    zids = {u: session_zid(u, pw[u]) for u in users if pinned(u)}
    acl_conf = acl(run_id, n, auto_agents, by_cert=acl_by_cert, zids=zids)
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
