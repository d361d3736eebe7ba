"""The package's layout: layers without cycles or upward imports, small modules, a dolfinx-free config.

The layer table and the graph come from ``scripts/import_graph.py`` (the picture in docs/architecture.md).
"""

import ast
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("import_graph", ROOT / "scripts" / "import_graph.py")
ig = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ig)

#: modules that are one model each (SPEC section) and may be longer than the limit
ONE_MODEL = {
    "heartpatch.circulation": "the closed-loop syspul model (SPEC 7): equations, parameters, valves, integrator",
    "heartpatch.microstructure": "the Laplace-Dirichlet rule-based fibers of Bayer et al. 2012 (SPEC 2)",
}
MAX_LINES = 620


@pytest.fixture(scope="module")
def graph():
    return ig.graph()


def test_no_import_cycles(graph):
    assert ig.cycles(graph) == []
    assert ig.cycles(ig.unit_graph(graph)) == []


def test_no_upward_imports_and_every_unit_placed(graph):
    assert ig.violations(ig.unit_graph(graph)) == []


def test_the_checks_detect_what_they_are_for():
    # a cycle through three modules, and an upward import: both must be reported
    assert ig.cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    bad = ig.violations({"config": {"heart"}, "heart": {"config"}, "nowhere": set()})
    assert "config (layer 0) imports heart (layer 4): upward" in bad
    assert "nowhere: not placed in a layer (add it to LAYERS)" in bad


def test_modules_are_small_unless_one_model():
    long = {}
    for path in sorted((ROOT / "src" / "heartpatch").rglob("*.py")):
        n = len(path.read_text().splitlines())
        name = ig.module_name(path)
        if n > MAX_LINES and name not in ONE_MODEL:
            long[name] = n
    assert long == {}


def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_config_is_plain_schemas(graph):
    """config (every TOML schema) imports no finite-element code, so validating a case is cheap and cycle-free."""
    own = {"heartpatch.config", "heartpatch.config.base", "heartpatch.config.case", "heartpatch.config.hashing"}
    for path in (ROOT / "src" / "heartpatch" / "config").glob("*.py"):
        assert not _imported_roots(path) & {"dolfinx", "ufl", "basix", "petsc4py", "mpi4py", "gmsh"}, path.name
    for name in own:
        assert graph[name] <= own | {"heartpatch.errors", "heartpatch.units"}, name


def test_cli_lists_its_commands():
    """cli.py shows which commands exist: an explicit table, no discovery by pkgutil."""
    assert "pkgutil" not in _imported_roots(ROOT / "src" / "heartpatch" / "cli.py")
