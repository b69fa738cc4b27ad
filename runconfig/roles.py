"""Who is an adversary: part of the run's configuration, never something an agent says.

:func:`assign` marks the **last** ``count`` ids (n - count .. n - 1) as adversaries of one kind
(``runconfig.kinds``).  Positions are drawn from the seed before roles are assigned, so the
adversaries' places are random, and a run with adversaries has exactly the honest agents'
draws of the same seed without them.  The resolved, complete parameters of each adversary's
kind are stored per agent in ``RunConfig.adversary``, so a run describes itself.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from protocol.config import ConfigError
from runconfig.kinds import DEFAULT_KIND, HONEST, kind_params
from runconfig.run import RunConfig

TABLE = "adversaries"  # the scenario file's table


def assign(
    config: RunConfig,
    count: int,
    kind: str,
    params: Mapping[str, Any] | None = None,
) -> RunConfig:
    """Make the last ``count`` ids (n - count .. n - 1) adversaries of ``kind``; rest honest.

    ``params`` are the kind's parameters (defaults for any missing).  ``count = 0`` gives an
    all-honest run, whatever the configuration's roles were (a scenario's ``[adversaries]``).
    """
    if isinstance(count, bool) or int(count) != count:
        raise ConfigError(f"adversaries must be an integer, got {count!r}")
    count = int(count)
    if not 0 <= count <= config.n:
        raise ConfigError(f"adversaries must be in [0, n = {config.n}], got {count}")
    first = config.n - count
    behaviour = kind_params(kind, params).to_dict() if count else {}  # 0: any kind, none used
    roles = tuple(HONEST if i < first else kind for i in range(config.n))
    adv = tuple({} if i < first else behaviour for i in range(config.n))
    return replace(config, roles=roles, adversary=adv)


def from_scenario_table(config: RunConfig, table: Mapping[str, Any] | None) -> RunConfig:
    """Apply a scenario file's ``[adversaries]`` table to a resolved run.

    Shape: ``count`` (int, default 0), ``kind`` (default ``close``) and that kind's parameters
    by their field names, e.g. ``[adversaries]`` ``count = 2``, ``kind = "close"``,
    ``separation = 3.0``.  Unknown keys, or parameters of another kind, are refused.
    """
    if not table:
        return config
    if not isinstance(table, Mapping):
        raise ConfigError(f"scenario [{TABLE}]: expected a table")
    rest = dict(table)
    count = rest.pop("count", 0)
    kind = rest.pop("kind", DEFAULT_KIND)
    if not isinstance(kind, str):
        raise ConfigError(f"scenario [{TABLE}]: kind must be a string, got {kind!r}")
    if isinstance(count, bool) or not isinstance(count, int):
        raise ConfigError(f"scenario [{TABLE}]: count must be an integer, got {count!r}")
    try:
        behaviour = kind_params(kind, rest)
    except ConfigError as e:
        raise ConfigError(f"scenario [{TABLE}]: {e}") from None
    if not count:
        if rest:
            raise ConfigError(f"scenario [{TABLE}]: parameters given but count = 0")
        return config
    return assign(config, count, kind, behaviour.to_dict())


def validate_roles(config: RunConfig) -> None:
    """Refuse unknown roles and invalid adversary parameters, naming the agent."""
    for i in adversary_ids(config):
        try:
            kind_params(config.role(i), config.adversary_params(i))
        except ConfigError as e:
            raise ConfigError(f"agent {i}: {e}") from None


def adversary_ids(config: RunConfig) -> list[int]:
    """Ids whose role is not honest, ascending."""
    return [i for i in range(config.n) if config.role(i) != HONEST]


def honest_mask(config: RunConfig) -> np.ndarray:
    """(n,) bool: True for honest agents."""
    return np.array([config.role(i) == HONEST for i in range(config.n)], dtype=bool)


def role_array(config: RunConfig) -> np.ndarray:
    """The export's ``role`` array, (n,) of strings: ``honest`` or the adversary's kind."""
    roles = [config.role(i) for i in range(config.n)]
    return np.array(roles, dtype=f"<U{max([len(r) for r in roles] + [len(HONEST)])}")


def bounds_warnings(config: RunConfig) -> list[str]:
    """Where an adversary's separation is not out of every honest agent's bounds as its kind
    promises (``close`` below every honest d_min, ``far`` above every honest d_max and inside
    its own r, ...: each kind's ``promises``), one message each."""
    honest = [config.agents[i] for i in range(config.n) if config.role(i) == HONEST]
    if not honest:
        return []
    lo = min(a.d_min for a in honest)
    hi = max(a.d_max for a in honest)
    out = []
    for i in adversary_ids(config):
        kind = config.role(i)
        b = kind_params(kind, config.adversary_params(i))
        out += [f"agent {i} ({kind}): {w}" for w in b.promises(lo, hi, config.agents[i].r)]
    return out
