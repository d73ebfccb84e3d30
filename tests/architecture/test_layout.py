"""The shape of the code: the import graph, the layers' direction, package surfaces.

These read the source (no imports of the package), so they hold for every
module, not only the ones a test happens to load.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE_DIRS = {"reflexd": "reflexd", "daemon": "reflexd.daemon", "drivers": "reflexd.drivers",
                "skills": "reflexd.skills", "sim_backend": "reflexd.sim_backend"}
# what each layer may import of ours (besides itself)
ALLOWED = {
    "reflexd.skills": set(),
    "reflexd.drivers": set(),
    "reflexd.sim_backend": {"reflexd.drivers"},
    "reflexd.daemon": {"reflexd.drivers", "reflexd.skills", "reflexd.sim_backend"},
}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT)
    parts = [PACKAGE_DIRS[rel.parts[0]], *rel.parts[1:]]
    parts[-1] = parts[-1][:-3]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    out = {}
    for top in PACKAGE_DIRS:
        for p in sorted((ROOT / top).rglob("*.py")):
            out[module_name(p)] = p
    return out


MODULES = modules()


def _type_checking_only(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return True
    return False


def imports_of(name: str) -> set[str]:
    """The reflexd modules ``name`` imports, anywhere in its body (lazy imports
    inside functions count: they are cycles all the same when they run)."""
    tree = ast.parse(MODULES[name].read_text())
    parents = {c: p for p in ast.walk(tree) for c in ast.iter_child_nodes(p)}
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("reflexd"):
            if _type_checking_only(node, parents):
                continue
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in MODULES else node.module)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("reflexd") and not _type_checking_only(node, parents):
                    found.add(alias.name)
    found.discard(name)
    return {m for m in found if m in MODULES}


def _with_parents(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    # importing a.b.c runs a/__init__ and a.b/__init__ first
    out = {}
    for m, deps in graph.items():
        full = set(deps)
        for d in deps:
            parts = d.split(".")
            full |= {".".join(parts[:i]) for i in range(2, len(parts))} & MODULES.keys()
        full.discard(m)
        out[m] = {d for d in full if not m.startswith(d + ".")}
    return out


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_the_import_graph_has_no_cycle() -> None:
    graph = _with_parents({m: imports_of(m) for m in MODULES})
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


def _layer(m: str) -> str:
    """The layer a module belongs to: ``reflexd.<folder>``, or ``reflexd`` for the top
    package's own modules (the version and the shared value checks), which every layer may use."""
    parts = m.split(".")
    head = ".".join(parts[:2])
    if len(parts) == 1 or head not in MODULES or MODULES[head].name != "__init__.py":
        return "reflexd"
    return ".".join(parts[:2])


@pytest.mark.parametrize("name", sorted(MODULES))
def test_each_layer_imports_only_the_layers_below_it(name: str) -> None:
    layer = _layer(name)
    if layer not in ALLOWED:
        return
    bad = {d for d in imports_of(name)
           if _layer(d) != layer and _layer(d) != "reflexd" and _layer(d) not in ALLOWED[layer]}
    assert not bad, f"{name} imports {sorted(bad)}"


def _top_level_names(tree: ast.Module) -> set[str]:
    names: set[str] = set()
    for n in tree.body:
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(n.name)
        elif isinstance(n, ast.Assign):
            names |= {t.id for t in n.targets if isinstance(t, ast.Name)}
        elif isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name):
            names.add(n.target.id)
    return names


@pytest.mark.parametrize("name", sorted(m for m, p in MODULES.items() if p.name != "__init__.py"))
def test_no_module_but_a_package_init_re_exports(name: str) -> None:
    tree = ast.parse(MODULES[name].read_text())
    aliases = [f"{n.module}.{a.name}" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
               for a in n.names if a.asname and a.asname == a.name]
    assert not aliases, f"{name}: 'import X as X' aliases {aliases}"
    exported: list[str] = []
    for n in tree.body:
        if isinstance(n, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__"
                                             for t in n.targets):
            exported = [ast.literal_eval(e) for e in n.value.elts]
    foreign = sorted(set(exported) - _top_level_names(tree))
    assert not foreign, f"{name}: __all__ names what it does not define: {foreign}"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_module_imports_a_private_name_of_another(name: str) -> None:
    tree = ast.parse(MODULES[name].read_text())
    private = [f"{n.module}.{a.name}" for n in ast.walk(tree)
               if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("reflexd")
               for a in n.names if a.name.startswith("_") and not a.name.startswith("__")]
    assert not private, f"{name} imports private names {private}"


def test_no_function_in_the_daemon_is_longer_than_80_lines() -> None:
    long = []
    for name, path in MODULES.items():
        if not name.startswith("reflexd.daemon"):
            continue
        for n in ast.walk(ast.parse(path.read_text())):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = n.end_lineno - n.lineno + 1
                if length > 80:
                    long.append(f"{name}.{n.name}: {length} lines")
    assert not long, long
