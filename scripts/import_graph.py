"""The import graph of heartpatch: which module imports which, layer by layer.

    python scripts/import_graph.py            # the layers, the edges, cycles and upward imports (text)
    python scripts/import_graph.py --mermaid  # a mermaid flowchart of the packages, for docs/architecture.md

Every import counts, at module level or inside a function (an import hidden in a function body is still a
dependency), except those under ``if TYPE_CHECKING:``, which only name types for annotations. A module may import modules of its own layer or of lower layers, never of a higher one, and no two modules
(nor two top-level units) may import each other through any chain; ``tests/test_architecture.py`` fails on a
cycle, an upward import, a module the table below does not place, or a module over the size limit.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "src" / "heartpatch"

#: layer of each top-level module or package of heartpatch, from the bottom (0) to the top
LAYERS: dict[str, int] = {
    # 0: vocabulary: errors, units and the TOML schemas of every section
    "errors": 0,
    "units": 0,
    "config": 0,
    # 1: array-level mesh tools, files, and the models that need no mesh
    "meshkit": 1,
    "fields": 1,
    "output": 1,
    "outdir": 1,
    "progress": 1,
    "checkpoint": 1,
    "activation": 1,
    "circulation": 1,
    "constitutive": 1,
    "metrics": 1,
    "surrogate": 1,
    "timestepping": 1,
    "jit": 1,
    "convergence": 1,
    # 2: the mesh, and the run directory's file contract
    "geometry": 2,
    "rundir": 2,
    # 3: fields on the mesh and the finite-element problem
    "microstructure": 3,
    "fiberfile": 3,
    "tissue": 3,
    "mechanics": 3,
    "boundary": 3,
    "solver": 3,
    # 4: the assembled heart and what drives it
    "heart": 4,
    "inflation": 4,
    "heartbeat": 4,
    # 5: checking and running a case
    "validation": 5,
    "run": 5,
    "render": 5,
    "verification": 5,
    # 6: workflows on many runs
    "calibration": 6,
    "study": 6,
    "report": 6,
    "design": 6,
    # 7: the command line
    "commands": 7,
    "cli": 7,
}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> str | None:
    if node.level == 0:
        return node.module
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _is_type_checking(node: ast.AST) -> bool:
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and (
        (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
        or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")
    )


def _runtime_nodes(tree: ast.AST):
    """Every node of ``tree`` except those under ``if TYPE_CHECKING:`` (annotations only, never imported)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        if _is_type_checking(node):
            todo.extend(node.orelse)
            continue
        todo.extend(ast.iter_child_nodes(node))


def imports(path: Path) -> set[str]:
    """The heartpatch modules that ``path`` imports at run time (anywhere in the file), as dotted names."""
    module = module_name(path)
    found = set()
    for node in _runtime_nodes(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("heartpatch")}
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node, path.name == "__init__.py")
            if target and target.startswith("heartpatch"):
                found.add(target)
                # `from heartpatch import geometry` imports the module heartpatch.geometry
                for a in node.names:
                    candidate = f"{target}.{a.name}"
                    if (ROOT.parent / candidate.replace(".", "/")).with_suffix(".py").exists() or (
                        ROOT.parent / candidate.replace(".", "/")
                    ).is_dir():
                        found.add(candidate)
    found.discard(module)
    return found


def top(module: str) -> str | None:
    """The top-level unit of a dotted heartpatch module (``heartpatch.geometry.io`` -> ``geometry``)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def graph() -> dict[str, set[str]]:
    return {module_name(p): imports(p) for p in sorted(ROOT.rglob("*.py"))}


def unit_graph(g: dict[str, set[str]]) -> dict[str, set[str]]:
    """The graph between top-level units (modules and packages), without self-edges."""
    units = defaultdict(set)
    for m, deps in g.items():
        u = top(m)
        if u is None:
            continue
        units[u]
        for d in deps:
            v = top(d)
            if v is not None and v != u:
                units[u].add(v)
    return dict(units)


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in g:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in g:
        if v not in index:
            visit(v)
    return out


def violations(units: dict[str, set[str]]) -> list[str]:
    """Upward imports and units without a layer (imports within a layer are allowed; cycles are not)."""
    bad = [f"{u}: not placed in a layer (add it to LAYERS)" for u in units if u not in LAYERS]
    for u, deps in units.items():
        for d in deps:
            if u not in LAYERS or d not in LAYERS:
                continue
            if LAYERS[d] > LAYERS[u]:
                bad.append(f"{u} (layer {LAYERS[u]}) imports {d} (layer {LAYERS[d]}): upward")
    return sorted(bad)


def mermaid(units: dict[str, set[str]]) -> str:
    lines = ["flowchart BT"]
    by_layer = defaultdict(list)
    for u in units:
        by_layer[LAYERS.get(u, -1)].append(u)
    for layer in sorted(by_layer):
        lines.append(f"  subgraph L{layer} [layer {layer}]")
        lines += [f"    {u}" for u in sorted(by_layer[layer])]
        lines.append("  end")
    for u in sorted(units):
        for d in sorted(units[u]):
            lines.append(f"  {u} --> {d}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mermaid", action="store_true", help="print a mermaid flowchart of the top-level units")
    args = ap.parse_args(argv)
    g = graph()
    units = unit_graph(g)
    if args.mermaid:
        print(mermaid(units))
        return 0
    for layer in sorted(set(LAYERS.values())):
        names = sorted(u for u in units if LAYERS.get(u) == layer)
        print(f"layer {layer}: {', '.join(names)}")
    print()
    for u in sorted(units, key=lambda u: (LAYERS.get(u, 99), u)):
        print(f"{u:15s} -> {', '.join(sorted(units[u])) or '-'}")
    problems = [f"cycle: {' <-> '.join(c)}" for c in cycles(g) + cycles(units)] + violations(units)
    print()
    print("\n".join(problems) if problems else "no cycles, no upward imports")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
