"""The layers hold (tests/layers.py): no upward or sideways import, no cycle, pure maths."""

from __future__ import annotations

import shutil
from pathlib import Path

from layers import LAYERS, check, layer_of, modules

ROOT = Path(__file__).resolve().parent.parent


def test_the_layers_hold() -> None:
    assert check(ROOT) == []


def test_every_module_is_in_a_layer() -> None:
    mods = modules(ROOT)
    assert "runconfig.scenario" in mods and "engine.runner" in mods
    assert [m for m in mods if layer_of(m) is None] == []
    assert layer_of("agent.process")[1] == "agent.process"  # a shell, above the law
    assert layer_of("agent.law")[1] == "agent"


def copy_tree(tmp: Path) -> Path:
    """The layers' packages and tools/, copied, to break on purpose."""
    tops = {p.split(".")[0] for _, ps in LAYERS for p in ps}
    for top in tops:
        shutil.copytree(ROOT / top, tmp / top, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp


def add_line(path: Path, line: str) -> None:
    text = path.read_text()
    at = text.index("from __future__ import annotations\n") + len(
        "from __future__ import annotations\n"
    )
    path.write_text(text[:at] + line + "\n" + text[at:])


def test_an_upward_import_fails(tmp_path: Path) -> None:
    root = copy_tree(tmp_path)
    assert check(root) == []
    add_line(root / "world" / "physics.py", "import engine.runner")
    problems = check(root)
    assert any("world.physics imports engine.runner: upward" in p for p in problems)
    assert any(p.startswith("import cycle:") for p in problems)  # the runner imports physics


def test_an_import_inside_a_function_counts(tmp_path: Path) -> None:
    root = copy_tree(tmp_path)
    path = root / "protocol" / "geometry.py"
    path.write_text(path.read_text() + "\n\ndef later():\n    from runconfig import scenario\n")
    problems = check(root)
    assert any("protocol.geometry imports runconfig.scenario: upward" in p for p in problems)


def test_a_sideways_import_fails(tmp_path: Path) -> None:
    root = copy_tree(tmp_path)
    add_line(root / "agent" / "law.py", "from world.physics import sense")
    problems = check(root)
    assert any("agent.law imports world.physics: sideways" in p for p in problems)


def test_zenoh_in_the_maths_fails(tmp_path: Path) -> None:
    root = copy_tree(tmp_path)
    add_line(root / "world" / "physics.py", "import zenoh")
    assert any("world.physics is pure and imports zenoh" in p for p in check(root))


def test_a_cycle_fails(tmp_path: Path) -> None:
    root = copy_tree(tmp_path)
    add_line(root / "protocol" / "geometry.py", "import protocol.observation")
    add_line(root / "protocol" / "observation.py", "import protocol.geometry")
    assert any(p.startswith("import cycle: protocol.geometry") for p in check(root))
