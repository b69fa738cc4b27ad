"""Command-line flags of a run's configuration, shared by every process and tool.

Every scenario field, every agent and world parameter (``--k-c 1e5``) and every adversary kind's
parameter (``--adv-separation 3``) becomes a flag, built from their one declaration
(``protocol.config``, ``runconfig.kinds``), so a new parameter or kind gets its flag for free.
:func:`resolve_args` turns the flags into the run: scenario file, overrides, draws, roles.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from pathlib import Path
from typing import Any

from protocol.config import AgentParams, ConfigError, WorldParams, field_docs
from runconfig import scenario
from runconfig.kinds import DEFAULT_KIND, KINDS
from runconfig.run import RunConfig

DEFAULT_SCENARIO = "heterogeneous"
TOP = ("seed", "n", "dim", "duration", "steps", "spread")


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_scenario_args(
    parser: argparse.ArgumentParser,
    adversaries: bool = True,
    default_scenario: str | None = DEFAULT_SCENARIO,
) -> None:
    """Add --scenario, --config, the scenario's fields and one flag per parameter.

    ``adversaries`` also adds ``--adversaries N --adversary-kind KIND`` (tools that make
    adversary counts a grid axis add only the ``--adv-*`` parameter flags).
    ``default_scenario`` None: no scenario unless one is given (see :func:`given`).
    """
    g = parser.add_argument_group("scenario")
    g.add_argument(
        "--scenario",
        default=default_scenario,
        help=f"bundled scenario ({', '.join(scenario.available())}) or a TOML file "
        f"(default: {default_scenario or 'none'})",
    )
    g.add_argument(
        "--config",
        metavar="JSON",
        help="a resolved run configuration (the 'config' of an export or recording) instead "
        "of a scenario; no other scenario flag may be given with it",
    )
    g.add_argument("--seed", type=int, help="seed of every random draw")
    g.add_argument("--n", type=int, help="number of agents")
    g.add_argument("--dim", type=int, choices=(2, 3), help="dimension")
    g.add_argument("--duration", type=float, help="simulated seconds")
    g.add_argument("--steps", type=int, help="number of steps (overrides --duration)")
    g.add_argument("--spread", type=float, help="side of the initial box, m")
    a = parser.add_argument_group("agent parameters (the same for every agent; replace a draw)")
    for name, symbol, unit, default, doc in field_docs(AgentParams):
        a.add_argument(
            flag(name), dest=f"p_{name}", metavar="V", help=_help(doc, symbol, unit, default)
        )
    add_adversary_args(parser, selection=adversaries)
    parser.set_defaults(_adversary_flags=adversaries)
    w = parser.add_argument_group("world parameters")
    for name, symbol, unit, default, doc in field_docs(WorldParams):
        if name != "dim":
            w.add_argument(
                flag(name), dest=f"p_{name}", metavar="V", help=_help(doc, symbol, unit, default)
            )


def _help(doc: str, symbol: str, unit: str, default: Any) -> str:
    text = ",".join(str(x) for x in default) if isinstance(default, tuple) else str(default)
    return f"{doc} [{symbol}, {unit}; default {text}]".replace("%", "%%")


# ---- adversary kinds ------------------------------------------------------------------------


def _adv_flag(name: str) -> str:
    return "--adv-" + name.replace("_", "-")


def kind_flags() -> dict[str, tuple[str, str, list[tuple[str, str, float, str]]]]:
    """flag -> (dest, unit, [(kind, field, default, doc)]) of every kind's parameters: kinds
    that share a field name (``close`` and ``far``: ``separation``) share its flag."""
    out: dict[str, tuple[str, str, list[tuple[str, str, float, str]]]] = {}
    for kind, cls in KINDS.items():
        for f in fields(cls):  # type: ignore[arg-type]
            entry = out.setdefault(_adv_flag(f.name), ("adv_" + f.name, f.metadata["unit"], []))
            entry[2].append((kind, f.name, f.default, f.metadata["doc"]))
    return out


def add_adversary_args(parser: argparse.ArgumentParser, selection: bool = True) -> None:
    """``--adversaries N``, ``--adversary-kind KIND`` and one flag per kind parameter.

    ``selection=False`` adds only the parameter flags (``--adv-separation`` etc.), for tools
    such as ``tools/trials.py`` that choose counts and kinds themselves.
    """
    g = parser.add_argument_group("adversaries (runconfig/kinds/)")
    if selection:
        g.add_argument(
            "--adversaries",
            type=int,
            metavar="N",
            help="make the last N agents adversaries (default: the scenario's [adversaries] "
            "count, else 0; 0 turns a scenario's adversaries off)",
        )
        g.add_argument(
            "--adversary-kind",
            choices=list(KINDS),
            help=f"kind of the adversaries (default: the scenario's, else {DEFAULT_KIND}; "
            "another kind than the scenario's drops its kind's parameters)",
        )
    for fl, (dest, unit, uses) in kind_flags().items():
        text = "; ".join(f"{kind}: {doc}, default {default:g}" for kind, _, default, doc in uses)
        g.add_argument(fl, dest=dest, type=float, metavar=unit.upper(), help=f"[{unit}] {text}")


def kind_args(kind: str, args: argparse.Namespace) -> dict[str, float]:
    """The parameters of ``kind`` given as ``--adv-*`` flags (only those that were given)."""
    out: dict[str, float] = {}
    for dest, _, uses in kind_flags().values():
        val = getattr(args, dest, None)
        if val is not None:
            out.update({name: float(val) for k, name, _, _ in uses if k == kind})
    return out


def stray_trust_flags(args: argparse.Namespace) -> list[str]:
    """The trust extension's parameter flags (``--trust-*``, not ``--trust`` itself) given on
    the command line: they change nothing in a run without the extension."""
    names = [name for name, *_ in field_docs(AgentParams) if name.startswith("trust_")]
    return [flag(n) for n in names if getattr(args, f"p_{n}", None) is not None]


def unused_kind_flags(kinds: list[str], args: argparse.Namespace) -> list[str]:
    """``--adv-*`` flags given on the command line that apply to none of ``kinds``."""
    return [
        fl
        for fl, (dest, _, uses) in kind_flags().items()
        if getattr(args, dest, None) is not None and not any(k in kinds for k, *_ in uses)
    ]


# ---- from flags to a run --------------------------------------------------------------------


def overrides(args: argparse.Namespace, base: Any = None) -> dict[str, Any]:
    """The scenario overrides given on the command line (adversaries as a scenario table).

    ``base``: the scenario file's ``[adversaries]`` table, which the adversary flags change
    key by key: ``--adversaries`` its count (0: none), ``--adversary-kind`` its kind (another
    kind drops the table's parameters, which were the old kind's), ``--adv-*`` a parameter.
    Without any of them the table stands as it is (no ``adversaries`` override)."""
    out: dict[str, Any] = {k: getattr(args, k) for k in TOP if getattr(args, k, None) is not None}
    for key, val in vars(args).items():
        if key.startswith("p_") and val is not None:
            out[key[2:]] = val
    if not getattr(args, "_adversary_flags", False):
        return out  # the tool handles adversaries itself
    if getattr(args, "adversary", None):
        return out  # python -m agent --adversary KIND: the --adv-* flags are this process's
    count, kind = getattr(args, "adversaries", None), getattr(args, "adversary_kind", None)
    adv = any(getattr(args, dest, None) is not None for dest, *_ in kind_flags().values())
    if count is None and kind is None and not adv:
        return out
    table = dict(base) if isinstance(base, dict) else {}
    old_kind = table.pop("kind", DEFAULT_KIND)
    old_count = table.pop("count", 0)
    kind = kind or old_kind
    count = old_count if count is None else count
    if kind != old_kind:
        table = {}  # the old kind's parameters
    bad = unused_kind_flags([kind] if count else [], args)
    if bad:
        why = f"kind {kind}" if count else "no --adversaries"
        raise ConfigError(f"{', '.join(bad)} do(es) not apply with {why}")
    if count:
        out["adversaries"] = {"count": count, "kind": kind, **table, **kind_args(kind, args)}
    elif base:
        out["adversaries"] = {"count": 0}  # the scenario's adversaries, turned off
    return out


def given(args: argparse.Namespace) -> bool:
    """Whether the command line names a run (a scenario, a configuration or an override)."""
    return bool(args.scenario or getattr(args, "config", None) or overrides(args))


def flags(values: dict[str, Any]) -> list[str]:
    """Command-line flags that reproduce ``overrides()`` (to pass a scenario to a process),
    each ``--flag=value`` in one word: a value such as ``-5.0,0.0`` is then not read as a flag."""
    out: list[str] = []
    names = {name: fl for fl, (_, _, uses) in kind_flags().items() for _, name, _, _ in uses}
    for key, val in values.items():
        if key == "adversaries":  # the whole table: it stands for the file's (see overrides)
            table = dict(val)
            out.append(f"--adversaries={table.pop('count')}")
            if "kind" in table:
                out.append(f"--adversary-kind={table.pop('kind')}")
            for name, v in table.items():
                out.append(f"{names[name]}={float(v)!r}")
        elif isinstance(val, tuple | list):
            out.append(f"{flag(key)}={','.join(repr(float(c)) for c in val)}")
        else:
            out.append(f"{flag(key)}={val}")
    return out


def scenario_flags(args: argparse.Namespace) -> list[str]:
    """The flags that give another process this command line's scenario: ``--scenario`` and
    :func:`flags` of the overrides (the adversaries merged with the file's table), each
    ``--flag=value`` in one word (a value that starts with "-" is not read as a flag)."""
    name = args.scenario or DEFAULT_SCENARIO
    given = overrides(args, scenario.load(name).adversaries)
    return [f"--scenario={name}", *flags(given)]


def resolve_for_wire(args: argparse.Namespace) -> tuple[scenario.Scenario, RunConfig]:
    """:func:`resolve_args` for a run of processes, which refuses a flock too large for the
    wire (ids 0 <= id < ``protocol.messages.MAX_AGENTS``): ``--n`` before the flock is placed
    (placing 10^8 agents takes many minutes), a scenario file's n after."""
    from protocol.messages import MAX_AGENTS

    def refuse(what: str) -> ConfigError:
        return ConfigError(
            f"{what}: a run of processes has at most {MAX_AGENTS:,} agents (the wire's ids "
            f"are 0..{MAX_AGENTS - 1:,}); --in-process --engine batch runs larger flocks"
        )

    n = getattr(args, "n", None)
    if n is not None and n > MAX_AGENTS:
        raise refuse(f"--n {n}")
    sc, config = resolve_args(args)
    if config.n > MAX_AGENTS:
        raise refuse(f"n = {config.n}")
    return sc, config


def scenario_from_args(args: argparse.Namespace) -> scenario.Scenario:
    """Load ``--scenario`` (the default one when none is given) and apply every override."""
    sc = scenario.load(args.scenario or DEFAULT_SCENARIO)
    return scenario.override(sc, overrides(args, sc.adversaries))


def resolve_args(args: argparse.Namespace) -> tuple[scenario.Scenario, RunConfig]:
    """(scenario, resolved run) from the command line: ``--config JSON`` or scenario flags.

    With ``--config`` the run is taken as it is; the scenario returned carries its name, seed,
    spread and dim, and the defaults that late joiners beyond n get.
    """
    path = getattr(args, "config", None)
    for name, value, what in (
        ("--config", path, "a JSON file"),
        ("--scenario", args.scenario, "a name or a .toml file"),
    ):
        if value is not None and not value.strip():  # not taken as "not given"
            raise ConfigError(f"{name} is empty: give {what}, or leave {name} out")
    if path is None:
        sc = scenario_from_args(args)
        config = scenario.resolve(sc)
        stray = stray_trust_flags(args)
        if stray and not any(a.trust for a in config.agents):
            raise ConfigError(
                f"{', '.join(stray)}: the trust extension's, and it is off in this run: give "
                "--trust on too, or leave them out"
            )
        return sc, config
    given_flags = [flag(k) for k in overrides(args)]
    given_flags += [
        flag(name)
        for name in ("adversaries", "adversary_kind")
        if getattr(args, name, None) is not None and flag(name) not in given_flags
    ]
    if given_flags or args.scenario not in (None, DEFAULT_SCENARIO):
        drop = given_flags or ["--scenario"]
        raise ConfigError(f"--config takes the whole run: drop {', '.join(drop)}")
    try:
        config = RunConfig.from_dict(json.loads(Path(path).read_text()))
    except OSError as e:
        raise ConfigError(f"--config {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"--config {path}: not JSON: {e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"--config {path}: not JSON (not even text)") from None
    config.validate()
    return scenario.of_config(config), config
