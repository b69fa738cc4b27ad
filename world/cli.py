"""Command-line flags for scenarios, shared by ``tools/spawn.py`` and ``tools/trials.py``.

Every scenario field and every agent and world parameter becomes a flag (``--k-c 1e5``), built
from the one configuration in ``protocol.config`` so a new parameter gets its flag for free.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from protocol.config import AgentParams, ConfigError, RunConfig, WorldParams, field_docs
from world import scenario


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_scenario_args(parser: argparse.ArgumentParser, adversaries: bool = True) -> None:
    """Add --scenario, the scenario's fields and one flag per agent and world parameter.

    ``adversaries`` also adds ``--adversaries N --adversary-kind KIND`` (tools that make
    adversary counts a grid axis add only the ``--adv-*`` parameter flags).
    """
    g = parser.add_argument_group("scenario")
    g.add_argument(
        "--scenario",
        default="heterogeneous",
        help=f"bundled scenario ({', '.join(scenario.available())}) or a TOML file "
        "(default: %(default)s)",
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
            flag(name),
            dest=f"p_{name}",
            metavar="V",
            help=f"{doc} [{symbol}, {unit}; default {_fmt(default)}]".replace("%", "%%"),
        )
    from agent import adversary

    adversary.add_cli_args(parser, selection=adversaries)
    parser.set_defaults(_adversary_flags=adversaries)
    w = parser.add_argument_group("world parameters")
    for name, symbol, unit, default, doc in field_docs(WorldParams):
        if name == "dim":
            continue
        w.add_argument(
            flag(name),
            dest=f"p_{name}",
            metavar="V",
            help=f"{doc} [{symbol}, {unit}; default {_fmt(default)}]".replace("%", "%%"),
        )


def _fmt(v: Any) -> str:
    if isinstance(v, tuple):
        return ",".join(str(x) for x in v)
    return str(v)


def overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The scenario overrides given on the command line."""
    out: dict[str, Any] = {}
    for key in ("seed", "n", "dim", "duration", "steps", "spread"):
        if getattr(args, key, None) is not None:
            out[key] = getattr(args, key)
    for key, val in vars(args).items():
        if key.startswith("p_") and val is not None:
            out[key[2:]] = val
    from agent import adversary

    if not getattr(args, "_adversary_flags", False):
        return out  # the tool handles adversaries itself
    kind = getattr(args, "adversary_kind", None) or "close"
    count = getattr(args, "adversaries", 0) or 0
    bad = adversary.unused_flags([kind] if count else [], args)
    if bad:
        why = f"kind {kind}" if count else "no --adversaries"
        raise ConfigError(f"{', '.join(bad)} do(es) not apply with {why}")
    if count:
        out["adversaries"] = {
            "count": count,
            "kind": kind,
            **adversary.params_from_args(kind, args),
        }
    return out


def flags(values: dict[str, Any]) -> list[str]:
    """Command-line flags that reproduce ``overrides()`` (to pass a scenario to a process)."""
    out: list[str] = []
    for key, val in values.items():
        if key == "adversaries":
            from agent.adversary import kind_flags

            table = dict(val)
            out += ["--adversaries", str(table.pop("count")), "--adversary-kind", table.pop("kind")]
            names = {
                name: fl for fl, (_, _, uses) in kind_flags().items() for _, name, _, _ in uses
            }
            for name, v in table.items():
                out += [names[name], repr(float(v))]
        elif isinstance(val, tuple | list):
            out += [flag(key), ",".join(repr(float(c)) for c in val)]
        else:
            out += [flag(key), str(val)]
    return out


def scenario_from_args(args: argparse.Namespace) -> scenario.Scenario:
    """Load ``--scenario`` and apply every override flag."""
    return scenario.override(scenario.load(args.scenario), overrides(args))


def resolve_args(args: argparse.Namespace) -> tuple[scenario.Scenario, RunConfig]:
    """(scenario, resolved run) from the command line: ``--config JSON`` or scenario flags.

    With ``--config`` the run is taken as it is; the scenario returned carries its name, seed,
    spread and dim, and the defaults that late joiners beyond n get.
    """
    path = getattr(args, "config", None)
    if not path:
        sc = scenario_from_args(args)
        return sc, scenario.resolve(sc)
    given = overrides(args)
    if given:
        raise ConfigError(f"--config takes the whole run: drop {', '.join(flag(k) for k in given)}")
    try:
        config = RunConfig.from_dict(json.loads(Path(path).read_text()))
    except OSError as e:
        raise ConfigError(f"--config {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"--config {path}: not JSON: {e}") from None
    config.validate()
    sc = scenario.Scenario(
        name=config.name,
        n=config.n,
        dim=config.dim,
        spread=config.spread,
        seed=config.seed,
        steps=config.steps,
    )
    return sc, config
