"""The layout's rules, checked on the source (docs/architecture.md)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("micro_worker", "macro_server", "services")


def _modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            yield ".".join(parts), path


MODULES = dict(_modules())


def _imports(path):
    """(imported module, names, line) of every import outside ``if TYPE_CHECKING``."""
    tree = ast.parse(path.read_text())
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for n in ast.walk(node))
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, [], node.lineno
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module, [a.name for a in node.names], node.lineno


def _resolve(module, names):
    """The project modules an import statement loads (a package's submodules included)."""
    found = []
    if module in MODULES:
        found.append(module)
    for name in names:
        if f"{module}.{name}" in MODULES:
            found.append(f"{module}.{name}")
    return found


GRAPH = {
    name: {
        target
        for module, names, _ in _imports(path)
        for target in _resolve(module, names)
        if target != name
    }
    for name, path in MODULES.items()
}


def test_no_private_names_imported_across_modules():
    bad = []
    for path in MODULES.values():
        for module, names, line in _imports(path):
            if module.split(".")[0] not in PACKAGES:
                continue
            for imported in names:
                if imported.startswith("_") and f"{module}.{imported}" not in MODULES:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}.{imported}")
    assert not bad, "\n".join(bad)


def test_dem_never_imports_the_service_layer_or_the_macro_scale():
    bad = [
        f"{name} imports {target}"
        for name, targets in GRAPH.items()
        if name.startswith("micro_worker.dem")
        for target in targets
        if target.startswith(("micro_worker.service", "macro_server", "services"))
    ]
    assert not bad, "\n".join(bad)


def test_data_flows_one_way_services_to_macro_server_to_micro_worker():
    rank = {"micro_worker": 0, "macro_server": 1, "services": 2}
    bad = [
        f"{name} imports {target}"
        for name, targets in GRAPH.items()
        for target in targets
        if rank[target.split(".")[0]] > rank[name.split(".")[0]]
    ]
    assert not bad, "\n".join(bad)


def _strongly_connected(graph):
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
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
            out.append(component)

    for v in graph:
        if v not in index:
            visit(v)
    return out


def _without_packages(graph):
    """Module-to-module edges: a package ``__init__`` that re-exports is not a dependency
    of the modules inside it (importing ``a.b.c`` runs ``a.b``'s __init__ regardless)."""
    packages = {name for name, path in MODULES.items() if path.name == "__init__.py"}
    return {
        name: {t for t in targets if t not in packages or not name.startswith(t + ".")}
        for name, targets in graph.items()
    }


def test_no_import_cycles():
    cycles = [sorted(c) for c in _strongly_connected(_without_packages(GRAPH)) if len(c) > 1]
    assert not cycles, cycles


def test_the_cycle_finder_finds_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert sorted(map(sorted, _strongly_connected(graph))) == [["a", "b", "c"], ["d"]]


@pytest.mark.parametrize("names", [("BC_PERIODIC = 0", "BC_NAMES = "), ("METHOD_FIRE = 0",)])
def test_one_source_for_the_lists_of_names(names):
    for text in names:
        homes = [n for n, p in MODULES.items() if text in p.read_text()]
        assert len(homes) == 1, (text, homes)


def test_macro_server_layers_import_only_layers_below_them():
    """fe → rve → distributed → job: a layer imports the layers to its left (at run time)."""
    rank = {"fe": 0, "rve": 1, "distributed": 2, "job": 3}

    def layer(name):
        parts = name.split(".")
        return rank.get(parts[1]) if parts[0] == "macro_server" and len(parts) > 1 else None

    bad = [
        f"{name} imports {target}"
        for name, targets in GRAPH.items()
        if layer(name) is not None
        for target in targets
        if layer(target) is not None and layer(target) > layer(name)
    ]
    assert not bad, "\n".join(bad)
