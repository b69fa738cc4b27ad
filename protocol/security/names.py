"""Names of a secure run: its users and the files its material is written to."""

from __future__ import annotations

import hashlib

WORLD, RECORDER, SPAWN, AUTO_AGENT = "world", "recorder", "spawn", "agent"
ROUTER_CN = "router"
USERS_FILE, ACL_FILE, ROUTER_FILE = "users.txt", "acl.json5", "router.json5"
CA_CERT = "ca.pem"  # the throwaway CA's certificate (its key is never written)
CERTS_DIR = "certs"  # init --tls: the certificates, in DIR/certs/


def session_zid(user: str, password: str) -> str:
    """The Zenoh id (``id`` in a client's config) of the one session ``user`` may have.

    Derived from the credentials, so a process given only ``--user`` and ``--password-file``
    has it too.  The ACL matches a user's policy on username *and* this id: a second session
    with the same credentials but another id matches no policy (refused everything), and one
    with the same id is refused by the router while the first is connected.
    """
    digest = hashlib.sha256(f"flock-zid\0{user}\0{password}".encode()).hexdigest()
    return "a" + digest[:31]  # 16 bytes, never a leading zero


def pinned(user: str) -> bool:
    """Users with one session each (not the shared ``agent`` user of ``--id auto``)."""
    return user != AUTO_AGENT


def agent_user(i: int) -> str:
    return f"agent-{i}"


def is_user(name: str) -> bool:
    """Whether ``name`` is a user some run could have (``<name>.json5`` is then its config)."""
    if name in (WORLD, RECORDER, SPAWN, AUTO_AGENT):
        return True
    head, _, tail = name.partition("-")
    return head == "agent" and tail.isascii() and tail.isdigit()


def users_of(n: int, auto_agents: bool = False) -> list[str]:
    """Every user of a run of n agents (the shared ``agent`` user only with auto ids)."""
    out = [WORLD, RECORDER, SPAWN, *(agent_user(i) for i in range(n))]
    return out + ([AUTO_AGENT] if auto_agents else [])
