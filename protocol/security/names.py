"""Names of a secure run: its users and the files its material is written to."""

from __future__ import annotations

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
