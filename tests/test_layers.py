"""The layers run one way: app -> server -> ropecpd, and pybullet only under app/sim."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _imports(path: Path) -> set[str]:
    """Top-level package names a module imports (absolute imports, anywhere in the file)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("ropecpd", {"server", "app", "pybullet", "fastapi", "viser"}),
        ("server", {"app", "pybullet", "viser"}),
    ],
)
def test_a_lower_layer_imports_nothing_of_the_layers_above_it(package, forbidden):
    found = {
        f"{p.relative_to(ROOT)} imports {m}"
        for p in (ROOT / package).rglob("*.py")
        for m in _imports(p) & forbidden
    }
    assert not found, sorted(found)


def test_pybullet_is_imported_only_under_app_sim():
    found = [
        str(p.relative_to(ROOT))
        for p in (ROOT / "app").rglob("*.py")
        if "pybullet" in _imports(p) and (ROOT / "app" / "sim") not in p.parents
    ]
    assert not found, found
