"""The router's access control for a run: what each user may put, subscribe to and query."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from protocol.keys import Keys
from protocol.security.names import AUTO_AGENT, RECORDER, SPAWN, WORLD, users_of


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
    """``a/b/3`` -> ``a/b/*``: the key with a trailing id (or ``auto``) made a wildcard."""
    head, _, tail = key.rpartition("/")
    return f"{head}/*" if tail.isdigit() or tail == "auto" else key


def _grants(keys: Keys, user: str) -> list[_Grant]:
    k = keys
    ing, egr = "ingress", "egress"
    if user == WORLD:
        return [
            _Grant(["put"], [k.beacon_all, k.state, k.progress, k.lifecycle_all], ing),
            _Grant(["declare_subscriber"], [k.command_all], ing),
            _Grant(["declare_queryable"], [k.join_all], ing),
            _Grant(["reply"], [k.join_all], ing),
            _Grant(["liveliness_token"], [k.world_presence], ing),
            _Grant(
                ["declare_liveliness_subscriber", "liveliness_query"],
                [k.agent_presence_all, k.recorder_presence],
                ing,
            ),
            _Grant(["put"], [k.command_all], egr),
            _Grant(["query"], [k.join_all], egr),
            _Grant(["liveliness_token"], [k.agent_presence_all, k.recorder_presence], egr),
        ]
    if user == RECORDER:
        subs = [k.state, k.telemetry_all, k.lifecycle_all]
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
    if user == AUTO_AGENT:  # any agent key, but it may only ask for the lowest free id
        return _agent_grants(keys, None)
    if user.startswith("agent-") and user[6:].isdigit():
        return _agent_grants(keys, int(user[6:]))
    raise ValueError(f"unknown user {user!r}")


def _agent_grants(k: Keys, i: int | None) -> list[_Grant]:
    """Agent ``i``'s grants; None: any agent's keys (the shared ``agent`` user), join/auto."""
    if i is None:
        command, telemetry, presence = k.command_all, k.telemetry_all, k.agent_presence_all
        beacon = k.beacon_all
    else:
        command, telemetry, presence = k.command(i), k.telemetry(i), k.agent_presence(i)
        beacon = k.beacon(i)
    join = k.join(i)  # join/<i>, or join/auto
    ing, egr = "ingress", "egress"
    return [
        _Grant(["put"], [command, telemetry], ing),
        _Grant(["declare_subscriber"], [beacon], ing),
        _Grant(["liveliness_token"], [presence], ing),
        _Grant(["query"], [join], ing),
        _Grant(["declare_liveliness_subscriber", "liveliness_query"], [k.world_presence], ing),
        _Grant(["put"], [beacon], egr),
        _Grant(["reply"], [join], egr),
        _Grant(["liveliness_token"], [k.world_presence], egr),
    ]


def acl(
    run_id: str,
    n: int,
    auto_agents: bool = False,
    by_cert: bool = False,
    zids: dict[str, str] | None = None,
) -> dict[str, Any]:
    """The router's ``access_control`` section for a run: default deny, one policy per user.

    Subjects match by username; with ``by_cert`` by the TLS certificate's common name (which
    :func:`make_certs` sets to the user name) instead; and, for a user in ``zids``, also by
    that Zenoh id (both must match: a second session of the same user gets nothing).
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
        match: dict[str, Any] = {"cert_common_names": [user]} if by_cert else {"usernames": [user]}
        if zids and user in zids:
            match["zids"] = [zids[user]]
        subjects.append({"id": user, **match})
        policies.append({"id": user, "rules": ids, "subjects": [user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
