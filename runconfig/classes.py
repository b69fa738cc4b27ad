"""Robot classes: groups of agents that share parameters (robots that differ, issue 16).

A scenario's ``[[classes]]`` tables each give a ``count`` and values of agent parameters
(``protocol.config.AgentParams``: for example a sensing range ``r``, limits ``u_max_i`` and
``v_max_i``); the classes take the ids in order (the first ``count`` ids the first class, and
so on; ids beyond every class keep the scenario's draws).  A class's values replace the
agent's, after its ``[draw]`` rules and clips: all draws are made as without classes.  A
command-line override of a parameter (``--r 5``) is every agent's: it replaces the classes'
values of it too (``runconfig.scenario.override``).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from protocol.config import AgentParams, ConfigError, coerce


def check(classes: Any, agent_fields: tuple[str, ...], drawn: set[str]) -> list[dict[str, Any]]:
    """The ``[[classes]]`` tables, checked: a ``count`` >= 1 and known agent parameters that no
    ``[draw]`` rule also sets (one value, one place)."""
    if not isinstance(classes, list):
        raise ConfigError("scenario: classes must be a list of tables ([[classes]])")
    out = []
    for c, table in enumerate(classes):
        who = f"scenario class {c}"
        if not isinstance(table, dict):
            raise ConfigError(f"{who}: expected a table")
        count = table.get("count")
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ConfigError(f"{who}: count must be an integer >= 1, got {count!r}")
        bad = set(table) - {"count", "name", *agent_fields}
        if bad:
            raise ConfigError(f"{who}: unknown parameter(s) {sorted(bad)}")
        both = (set(table) - {"count", "name"}) & drawn
        if both:
            raise ConfigError(f"{who}: {sorted(both)} also drawn in [draw]")
        for k, v in table.items():
            if k not in ("count", "name"):
                coerce(AgentParams, k, v)  # refuse a bad value now, with its name
        out.append(dict(table))
    return out


def class_of(classes: list[dict[str, Any]], agent_id: int) -> dict[str, Any] | None:
    """The class table agent ``agent_id`` belongs to (ids in order), or None."""
    at = 0
    for table in classes:
        at += table["count"]
        if agent_id < at:
            return table
    return None


def apply_one(classes: list[dict[str, Any]], agent_id: int, a: AgentParams) -> AgentParams:
    """Agent ``agent_id``'s parameters ``a`` with its class's values in place of its own (an
    id beyond n too: a late joiner with that id is of that class)."""
    table = class_of(classes, agent_id)
    if table is None:
        return a
    vals = {k: coerce(AgentParams, k, v) for k, v in table.items() if k not in ("count", "name")}
    return replace(a, **vals)


def apply(classes: list[dict[str, Any]], agents: list[AgentParams]) -> list[AgentParams]:
    """Every agent's parameters with its class's values in place of its own."""
    return [apply_one(classes, i, a) for i, a in enumerate(agents)]
