"""The shape of the code: dependencies flow one way (align_ctrl never imports hw or sim, hw never
imports sim, the CLI included), no module cycle, no folder cycle, and no private name (one
leading underscore) of one module used by another.
"""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN = {"align_ctrl": {"hw", "sim"}, "hw": {"sim"}}
FORBIDDEN_ANYWHERE = {"align_ctrl": {"hw", "sim", "benchmarks"}, "hw": {"sim", "benchmarks"}}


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
    files = sorted((REPO / package).rglob("*.py"))
    assert files, f"{package}/ has no Python files"
    for path in files:
        bad = _imported_roots(path) & FORBIDDEN[package]
        assert not bad, f"{path.relative_to(REPO)} imports {sorted(bad)}"


# -- the import graph: every import, module-level or inside a function ---------------------------

PACKAGES = ("align_ctrl", "hw", "sim")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The project modules ``path`` imports (absolute or relative, anywhere in the file)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        targets = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{alias.name}" for alias in node.names] + [base]
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


# The schema is a leaf: what align_ctrl/config.py and its config_*.py modules may import of the
# package besides each other (pure constants, the Gen3's published numbers, the entry-point
# registry); align_ctrl.configure builds the runtime objects from it.
CONFIG_MAY_IMPORT = {"align_ctrl", "align_ctrl.constants", "align_ctrl.gen3", "align_ctrl.registry"}


def _graph() -> dict[str, set[str]]:
    paths = {
        _module_name(p): p for package in PACKAGES for p in sorted((REPO / package).rglob("*.py"))
    }
    known = set(paths)
    return {name: _imports(path, name, known) for name, path in paths.items()}


def test_config_is_a_leaf():
    """No module of the schema imports a runtime module of align_ctrl, at module level or in
    a function; nor do the modules it may import."""
    graph = _graph()
    schema = {m for m in graph if m == "align_ctrl.config" or m.startswith("align_ctrl.config_")}
    assert len(schema) > 2, "the schema's modules are not named align_ctrl/config_*.py"
    for module in sorted(schema):
        imported = {t for t in graph[module] if t.split(".")[0] == "align_ctrl"} - schema
        assert imported <= CONFIG_MAY_IMPORT, (
            f"{module} imports {sorted(imported - CONFIG_MAY_IMPORT)}"
        )
    for allowed in CONFIG_MAY_IMPORT - {"align_ctrl", "align_ctrl.registry"}:
        others = graph[allowed]
        assert others <= CONFIG_MAY_IMPORT, f"{allowed} imports {sorted(others)}"


def _cycles(graph: dict[str, set[str]], modules: bool = True) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan). ``modules``: the nodes
    are modules, and a package ``__init__`` with one of its own modules is not a cycle."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            # A package __init__ importing its own modules is not a cycle of dependencies.
            if len(component) > 1 and not (modules and _only_package_init(component)):
                out.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def _only_package_init(component: list[str]) -> bool:
    inits = [m for m in component if any(o.startswith(m + ".") for o in component)]
    return len(inits) == 1 and len(component) == 2


def test_no_import_cycles_even_inside_functions():
    assert _cycles(_graph()) == []


@pytest.mark.parametrize("package", sorted(FORBIDDEN_ANYWHERE))
def test_no_import_runs_up_the_layers(package):
    """Every import, at module level or hidden in a function, the CLI included."""
    bad = {
        (module, target)
        for module, targets in _graph().items()
        if module.split(".")[0] == package
        for target in targets
        if target.split(".")[0] in FORBIDDEN_ANYWHERE[package]
    }
    assert not bad, f"upward imports: {sorted(bad)}"


def test_benchmarks_are_not_a_top_level_package():
    assert not (REPO / "benchmarks").exists()


def _folder(module: str, graph: dict[str, set[str]]) -> str:
    """The folder (package) a module lives in; a package's ``__init__`` is its own folder."""
    is_package = any(other.startswith(module + ".") for other in graph)
    return module if is_package else module.rpartition(".")[0]


def test_no_folder_cycle():
    """Folders depend one way too (e.g. sim/ may not import sim/study/ while sim/study/ imports
    sim/): a folder is the unit a reader takes in at once."""
    graph = _graph()
    folders: dict[str, set[str]] = {}
    for module, targets in graph.items():
        here = _folder(module, graph)
        folders.setdefault(here, set())
        for target in targets:
            there = _folder(target, graph)
            folders.setdefault(there, set())
            # A package's __init__ gathering its own sub-folders is the folder's front door.
            gathers = module == here and there.startswith(here + ".")
            if there != here and not gathers:
                folders[here].add(there)
    assert _cycles(folders, modules=False) == []


def _private_uses(path: Path, known: set[str]) -> list[str]:
    """``from project.module import _name`` and ``module._name`` for a project module."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    modules: dict[str, str] = {}  # local name -> project module
    uses = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module in known and node.level == 0:
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__"):
                    uses.append(f"{path.relative_to(REPO)}:{node.lineno} imports {alias.name}")
                if f"{node.module}.{alias.name}" in known:
                    modules[alias.asname or alias.name] = f"{node.module}.{alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in known and alias.asname:
                    modules[alias.asname] = alias.name
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in modules
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
        ):
            uses.append(f"{path.relative_to(REPO)}:{node.lineno} uses {node.value.id}.{node.attr}")
    return uses


def test_no_private_name_is_used_across_modules():
    """What one module keeps private (a leading underscore) no other module of the packages
    reaches for: a name another module needs is public, and documented as such."""
    known = set(_graph())
    uses = [
        use
        for package in PACKAGES
        for path in sorted((REPO / package).rglob("*.py"))
        for use in _private_uses(path, known)
    ]
    assert uses == []


# -- sizes a reader can hold: modules ≤ 600 lines, functions ≤ 60 lines (align_ctrl/, hw/) -------

MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 60


def _module_lines() -> dict[str, int]:
    return {
        str(p.relative_to(REPO)): len(p.read_text(encoding="utf-8").splitlines())
        for package in PACKAGES
        for p in sorted((REPO / package).rglob("*.py"))
    }


def _function_lines() -> dict[str, int]:
    out = {}
    for package in ("align_ctrl", "hw"):
        for p in sorted((REPO / package).rglob("*.py")):
            tree = ast.parse(p.read_text(encoding="utf-8"))
            for node in ast.walk(tree):
                if isinstance(node, ast.ClassDef):
                    for child in node.body:
                        if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                            child.qualname = f"{node.name}.{child.name}"  # type: ignore[attr-defined]
            for node in ast.walk(tree):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    name = getattr(node, "qualname", node.name)
                    out[f"{p.relative_to(REPO)}::{name}"] = node.end_lineno - node.lineno + 1
    return out


def test_no_module_is_over_600_lines():
    over = {m: n for m, n in _module_lines().items() if n > MAX_MODULE_LINES}
    assert over == {}, "split these modules"


def test_no_function_is_over_60_lines():
    over = {f: n for f, n in _function_lines().items() if n > MAX_FUNCTION_LINES}
    assert over == {}, "split these functions"
