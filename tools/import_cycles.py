"""Find import cycles among the modules of the labelfactory package.

Builds the module import graph from the source alone (``ast``, nothing is imported): one node
per module of ``labelfactory/``, ``stages/`` (installed as ``labelfactory.stages``) and
``schemas/`` (``labelfactory.schemas``); one edge ``a -> b`` for every import of ``b`` in ``a``
(module level, ``if TYPE_CHECKING:`` blocks and function bodies alike: each ties the two modules
together). ``from pkg import name`` points at ``pkg.name`` when that is a module, else at
``pkg``; the implicit import of a parent package's ``__init__`` is not an edge. Every strongly
connected component of more than one module (Tarjan) is a cycle; a module importing itself is one
too.

Prints every cycle, one per line (the modules of the component, then one closed import path
through them), and exits 1 if there is any, 0 otherwise.

    .venv/bin/python tools/import_cycles.py            # the repository this file lies in
    .venv/bin/python tools/import_cycles.py --root DIR # another checkout
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

#: source directory (relative to the repository root) -> the package name it is installed as.
PACKAGES: dict[str, str] = {
    "labelfactory": "labelfactory",
    "stages": "labelfactory.stages",
    "schemas": "labelfactory.schemas",
}


def discover_modules(root: Path) -> dict[str, Path]:
    """Dotted module name -> source file, for every ``.py`` under the :data:`PACKAGES` dirs."""
    modules: dict[str, Path] = {}
    for src, package in PACKAGES.items():
        base = root / src
        if not base.is_dir():
            continue
        for path in sorted(base.rglob("*.py")):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([package, *parts])] = path
    return modules


def _resolve_base(module: str, is_package: bool, level: int, target: str | None) -> str | None:
    """The absolute name of ``from <level dots><target> import ...`` written in ``module``."""
    if level == 0:
        return target
    anchor = module.split(".") if is_package else module.split(".")[:-1]
    if level - 1 > len(anchor):
        return None
    anchor = anchor[: len(anchor) - (level - 1)]
    return ".".join(anchor + ([target] if target else []))


def _known(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is one of ``modules`` (None for outside imports)."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in modules:
            return candidate
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules of ``modules`` that ``module`` (source ``path``) imports anywhere."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                hit = _known(alias.name, modules)
                if hit:
                    out.add(hit)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve_base(module, is_package, node.level, node.module)
            if base is None:
                continue
            for alias in node.names:
                hit = _known(f"{base}.{alias.name}", modules) if alias.name != "*" else None
                hit = hit or _known(base, modules)
                if hit:
                    out.add(hit)
    return out


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the set of package modules it imports."""
    modules = discover_modules(root)
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative), each sorted, in discovery order."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            advanced = False
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                    advanced = True
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            if advanced:
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                components.append(sorted(component))
    return components


def _closed_path(graph: dict[str, set[str]], members: list[str]) -> list[str]:
    """One import path inside ``members`` from its first module back to itself (BFS)."""
    inside = set(members)
    start = members[0]
    previous: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for child in sorted(graph[node] & inside):
                if child == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(previous[path[-1]])
                    return path[::-1] + [start]
                if child not in previous:
                    previous[child] = node
                    following.append(child)
        frontier = following
    raise AssertionError(f"no closed path through {members}")  # a component always has one


def find_cycles(root: Path) -> list[tuple[list[str], list[str]]]:
    """Every import cycle under ``root``: (the component's modules, one closed path through it)."""
    graph = import_graph(root)
    cycles = []
    for component in strongly_connected(graph):
        if len(component) > 1 or component[0] in graph[component[0]]:
            cycles.append((component, _closed_path(graph, component)))
    return cycles


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1],
                        help="repository root holding labelfactory/, stages/, schemas/")
    args = parser.parse_args(argv)
    if not (args.root / "labelfactory").is_dir():
        print(f"error: {args.root} has no labelfactory/ directory; pass the repository root "
              f"with --root", file=sys.stderr)
        return 2
    cycles = find_cycles(args.root)
    for members, path in cycles:
        print(f"cycle of {len(members)}: {', '.join(members)}")
        print(f"    {' -> '.join(path)}")
    print(f"{len(cycles)} import cycle(s)")
    return 1 if cycles else 0


if __name__ == "__main__":
    sys.exit(main())
