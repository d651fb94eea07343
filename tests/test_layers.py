"""The package's layers (docs/library.md): each module imports only from its own layer and the ones
below, and the modules' imports form no cycle. Read from the source, nothing is imported."""

from __future__ import annotations

import ast
from pathlib import Path

import vacgrasp_jax

PACKAGE = Path(vacgrasp_jax.__file__).parent
# Lowest first; the root modules that are plumbing share the ground floor.
LAYERS = {
    "_deprecation": 0, "types": 0, "errors": 0, "files": 0, "geometry": 0, "cache": 0,
    "devices": 0, "demo": 3,
    "world": 1, "sim": 2, "data": 3, "viz": 3, "learn": 4, "grasping": 5, "cli": 6,
    "__init__": 7, "__main__": 7,
}  # fmt: skip
# Imports allowed to run up: the old names kept for one release, made when used.
DEPRECATED = {("vacgrasp_jax.sim.design", "vacgrasp_jax.data.design_study")}


def _modules() -> dict[str, Path]:
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("vacgrasp_jax", *path.relative_to(PACKAGE).with_suffix("").parts)
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imports(path: Path, modules, top_level_only: bool) -> set[str]:
    """The package's modules that `path` imports (`from m import x`: m.x where that is a module)."""
    tree = ast.parse(path.read_text())
    names = set()
    for node in tree.body if top_level_only else ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                names.add(full if full in modules else node.module)
        elif isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
    return names & set(modules)


def _layer(module: str) -> int:
    parts = module.split(".")
    return LAYERS["__init__" if len(parts) == 1 else parts[1]]


def test_no_import_runs_up_a_layer():
    modules = _modules()
    up = []
    for module, path in modules.items():
        for target in _imports(path, modules, top_level_only=False):
            if _layer(target) > _layer(module) and (module, target) not in DEPRECATED:
                up.append(f"{module} -> {target}")
    assert not up, up


def test_no_import_cycle():
    modules = _modules()
    graph = {m: _imports(p, modules, top_level_only=True) for m, p in modules.items()}
    # A package's __init__ may import its own modules; a module's import of its package is then
    # only of what that package has already defined.
    graph = {m: {t for t in ts if t != m and not m.startswith(t + ".")} for m, ts in graph.items()}
    done, active = set(), []

    def visit(module):
        if module in active:
            raise AssertionError(" -> ".join(active[active.index(module) :] + [module]))
        if module in done:
            return
        active.append(module)
        for target in sorted(graph[module]):
            visit(target)
        active.pop()
        done.add(module)

    for module in sorted(graph):
        visit(module)
