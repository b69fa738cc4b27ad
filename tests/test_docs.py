"""The documents say what the code does: docs/model.md's parameter and adversary tables are the
declarations in protocol/config.py and runconfig/kinds/, and the README's layout has every layer."""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

from layers import LAYERS

from protocol.config import AgentParams, WorldParams, field_docs
from runconfig.kinds import KINDS

ROOT = Path(__file__).resolve().parent.parent
MODEL = (ROOT / "docs" / "model.md").read_text()
README = (ROOT / "README.md").read_text()


def table_rows(text: str, first: str) -> dict[str, list[str]]:
    """Markdown table rows whose first cell is a `code` name, by that name."""
    out = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 3 and re.fullmatch(r"`[\w.]+`", cells[0]):
            out[cells[0].strip("`")] = cells[1:]
    return out


def same_value(text: str, val: object) -> bool:
    if isinstance(val, bool):
        return text == str(val).lower()
    if isinstance(val, tuple):
        return [float(x) for x in text.split(",")] == list(val)
    return float(text) == float(val)


def test_the_parameter_tables_are_the_declared_parameters() -> None:
    section = MODEL.split("## Parameters", 1)[1].split("### Validation", 1)[0]
    rows = table_rows(section, "name")
    declared = field_docs(AgentParams) + field_docs(WorldParams)
    assert set(rows) == {name for name, *_ in declared}
    for name, symbol, unit, default, _ in declared:
        sym, un, dflt = rows[name][:3]
        assert (sym, un) == (symbol, unit), name
        assert same_value(dflt, default), (name, dflt, default)


def test_the_adversary_table_is_the_registered_kinds() -> None:
    section = MODEL.split("## Adversaries", 1)[1].split("\n## ", 1)[0]
    got = set()
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 6 and cells[0].startswith("`"):
            kind, param = cells[0].strip("`"), cells[1].strip("`")
            f = {f.name: f for f in fields(KINDS[kind])}[param]
            assert (cells[2], cells[3]) == (f.metadata["symbol"], f.metadata["unit"]), param
            assert float(cells[4]) == f.default, param
            got.add((kind, param))
    assert got == {(k, f.name) for k, cls in KINDS.items() for f in fields(cls)}


def test_the_readme_layout_names_every_layer() -> None:
    layout = README.split("## Layout", 1)[1].split("\n## ", 1)[0]
    for _, prefixes in LAYERS:
        for p in prefixes:
            top = p.split(".")[0]
            assert f"`{top}/`" in layout, top
