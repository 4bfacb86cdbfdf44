"""Dependencies flow one way: align_ctrl never imports hw or sim; hw never imports sim.

The one exception is ``align_ctrl/cli/``, the wiring layer that puts drivers, plant and
controller together for the command line.
"""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN = {"align_ctrl": {"hw", "sim"}, "hw": {"sim"}}


def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_does_not_import_downstream_layers(package):
    wiring = REPO / "align_ctrl" / "cli"
    files = [p for p in sorted((REPO / package).rglob("*.py")) if wiring not in p.parents]
    assert files, f"{package}/ has no Python files"
    for path in files:
        bad = _imported_roots(path) & FORBIDDEN[package]
        assert not bad, f"{path.relative_to(REPO)} imports {sorted(bad)}"
