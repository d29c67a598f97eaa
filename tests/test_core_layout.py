"""The core's subpackages import only what their docstrings allow (the data flow, one way).

Each subpackage of ``core/`` states what it may import; this test reads every
module's imports (top level and function-local) and holds the tree to it, so a
later stage can never be pulled into an earlier one unnoticed.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parent.parent / "core"

#: Which parts of the core each subpackage may import (besides itself, core.types
#: and core.errors). Stages only look back along the flow.
ALLOWED: dict[str, set[str]] = {
    "io": {"cad"},  # the STEP reader, imported when a STEP model is read
    "capture": set(),
    "points": {"io"},
    "mesh": {"io", "points"},
    "registration": {"points", "cad"},  # a STEP target is sampled through core.cad
    "changes": {"io", "points", "mesh", "registration"},
    "reflect": {"io", "points", "mesh", "changes"},
    "cad": {"io", "points", "mesh", "changes"},
}
TOP_LEVEL = {"types", "errors"}
ABOVE = ("station", "drivers", "simulators", "bench", "tests")


def _core_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            if node.module == "core":
                names.update(f"core.{alias.name}" for alias in node.names)
    return names


def test_every_core_module_lives_in_a_subpackage() -> None:
    loose = sorted(p.name for p in CORE.glob("*.py") if p.stem not in TOP_LEVEL | {"__init__"})
    assert loose == []
    assert sorted(p.name for p in CORE.iterdir() if p.is_dir() and p.name != "__pycache__") == (
        sorted(ALLOWED)
    )


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_subpackage_imports_follow_the_flow(package: str) -> None:
    allowed = ALLOWED[package] | TOP_LEVEL | {package}
    wrong = []
    for path in sorted((CORE / package).glob("*.py")):
        for name in _core_imports(path):
            top = name.split(".")[0]
            if top in ABOVE:
                wrong.append(f"{path.name}: {name}")
            elif top == "core" and name != "core" and name.split(".")[1] not in allowed:
                wrong.append(f"{path.name}: {name}")
    assert wrong == [], f"core/{package} imports outside what it may: {wrong}"
    doc = ast.get_docstring(ast.parse((CORE / package / "__init__.py").read_text()))
    assert doc and "May import" in doc
