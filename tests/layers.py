"""The project's layers, and a checker that reads every import (wherever it is written).

Lowest first; a module may import its own layer and the layers below, never one above.  In
the layer of the law and the world, ``agent`` and ``world`` are siblings: neither imports the
other (what they share, geometry and the observation, lives in ``protocol``).  A module is in
the layer of the longest prefix that names it (``agent.process`` is a process shell, above the
law).  Imports inside functions count like any other (no import may dodge a layer), and so do
the ones under ``if TYPE_CHECKING:``, except that those are not edges of the import graph for
the cycle check.  ``tests`` may import anything.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("protocol", ("protocol",)),
    ("run configuration", ("runconfig",)),
    ("law and world", ("agent", "world")),
    (
        "combiners",
        ("engine", "agent.process", "agent.__main__", "world.process", "world.__main__"),
    ),
    ("recorder", ("recorder",)),
    ("study", ("study",)),
    ("tools", ("tools",)),
)
SIBLINGS = {"agent": "world", "world": "agent"}  # packages of one layer that must not meet
PURE_PREFIXES = ("protocol.config", "protocol.geometry", "protocol.observation", "runconfig")
PURE_PREFIXES += ("agent.law", "agent.adversary", "world.physics", "world.metrics")
PURE_PREFIXES += ("world.membership", "world.export", "engine")
IMPURE = ("zenoh", "rerun")  # what the pure modules (no I/O, no transport) may not import


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # the imported project module
    line: int
    typing_only: bool  # under ``if TYPE_CHECKING:``


def layer_of(module: str) -> tuple[int, str] | None:
    """(index, prefix) of the layer a module belongs to, by its longest prefix; None if none."""
    best: tuple[int, str] | None = None
    for idx, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (
                best is None or len(p) > len(best[1])
            ):
                best = (idx, p)
    return best


def modules(root: Path) -> dict[str, Path]:
    """Every project module under ``root`` (the layers' packages and tools/), by dotted name."""
    out: dict[str, Path] = {}
    tops = {p.split(".")[0] for _, ps in LAYERS for p in ps}
    for top in sorted(tops):
        base = root / top
        if not base.is_dir():
            continue
        for path in sorted(base.rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def imports(name: str, path: Path, known: set[str]) -> list[Import]:
    """The project modules ``name`` imports, anywhere in its file."""
    tree = ast.parse(path.read_text(), str(path))
    typing_lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                typing_lines |= {n.lineno for n in ast.walk(sub) if hasattr(n, "lineno")}
    out = []
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for t in targets:
            # the deepest project module the name refers to (a package, or a module in it)
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.append(Import(name, t, node.lineno, node.lineno in typing_lines))
    return out


def check(root: Path) -> list[str]:
    """Every breach of the layers under ``root``, one line each (empty: the layers hold)."""
    mods = modules(root)
    known = set(mods)
    problems = []
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        mine = layer_of(name)
        for imp in imports(name, path, known):
            theirs = layer_of(imp.target)
            if mine is None or theirs is None:
                continue
            where = f"{path.relative_to(root)}:{imp.line}: {name} imports {imp.target}"
            if theirs[0] > mine[0]:
                problems.append(
                    f"{where}: upward, from {LAYERS[mine[0]][0]} to {LAYERS[theirs[0]][0]}"
                )
            elif theirs[0] == mine[0] and SIBLINGS.get(mine[1]) == theirs[1]:
                problems.append(f"{where}: sideways, {mine[1]} and {theirs[1]} are siblings")
            if not imp.typing_only:
                graph[name].add(imp.target)
        if name.startswith(PURE_PREFIXES):
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module:
                    names = [node.module]
                for n in names:
                    if n.split(".")[0] in IMPURE:
                        problems.append(
                            f"{path.relative_to(root)}:{node.lineno}: {name} is pure and "
                            f"imports {n}"
                        )
    problems += [f"import cycle: {' -> '.join(c)}" for c in cycles(graph)]
    return problems


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp) + [sorted(comp)[0]])

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out
