"""The package's layers: every import (module level or inside a function) points down, no cycles."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "mpc_casadi"

#: Layer order, bottom first. Packages of one layer (linear, nmpc) never import each other.
LAYERS = [
    ("core",),
    ("qp",),
    ("estimation",),
    ("shell",),
    ("linear", "nmpc"),
    ("sim",),
    ("codegen",),
    ("delphin2",),
    ("studies",),
    ("cli", "models", "solvers", "__init__"),  # the public surface: CLI, root re-exports, aliases
]
RANK = {name: rank for rank, names in enumerate(LAYERS) for name in names}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def layer_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def imports_of(path: Path) -> set[str]:
    """Every mpc_casadi module ``path`` imports, wherever the statement stands."""
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("mpc_casadi"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("mpc_casadi"):
                continue
            # ``from package import module`` imports the module, not (only) the package
            subs = {f"{mod}.{a.name}" for a in node.names} & set(ALL_MODULES)
            found.update(subs or {mod})
    return found


MODULES = {module_name(p): p for p in PKG.rglob("*.py")}
ALL_MODULES = set(MODULES)
GRAPH = {m: imports_of(p) for m, p in MODULES.items()}  # after ALL_MODULES


def test_every_folder_is_a_known_layer():
    inits = [p for p in PKG.rglob("__init__.py") if p.parent != PKG]
    folders = {p.parent.relative_to(PKG).parts[0] for p in inits}
    assert folders <= set(RANK), f"a package without a layer: {sorted(folders - set(RANK))}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down(module):
    mine = layer_of(module)
    bad = []
    for target in GRAPH[module]:
        theirs = layer_of(target)
        if target == "mpc_casadi" and mine != "__init__":
            bad.append(target)  # the root re-exports every layer
        elif theirs != mine and RANK[theirs] >= RANK[mine]:
            bad.append(target)
    assert not bad, f"{module} (layer {mine}) imports {sorted(bad)} from its own layer or above"


def test_no_import_cycle():
    # edges between modules; an import of a package counts as an import of its __init__
    def resolve(target):
        while target not in MODULES and "." in target:
            target = target.rsplit(".", 1)[0]
        return target

    edges = {m: {resolve(t) for t in ts} - {m} for m, ts in GRAPH.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(edges.get(m, ())):
            if state.get(t) == 1:
                cycle = [*stack[stack.index(t):], t]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m)


def test_no_package_dir_mapping():
    text = (ROOT / "pyproject.toml").read_text()
    assert "package-dir" not in text
    assert not (ROOT / "models").exists() and not (ROOT / "solvers").exists()
