"""Architecture rules of the package (issue 4/5): no import cycles, no long functions, no
benchmark code inside the library.

The import graph is read from the source with ``ast``: every ``import gom_graph...`` and
``from gom_graph... import`` counts, at module level or inside a function (a deferred import
still ties the two modules together). ``factors/`` is installed as ``gom_graph.factors`` and
counts as such. A package's ``__init__`` importing its own submodules (to re-export them or to
fill a registry) is no edge.
"""

from __future__ import annotations

import ast
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
SOURCES = ((ROOT / "gom_graph", "gom_graph"), (ROOT / "factors", "gom_graph.factors"))
"""Source folders of the installed package and the dotted name each is installed as."""
MAX_FUNCTION_LINES = 60


# ----------------------------------------------------------------------------- the import graph
def module_files(sources=SOURCES) -> dict[str, Path]:
    """Dotted module name -> source file, for every ``.py`` file under ``sources``."""
    modules = {}
    for folder, package in sources:
        for path in sorted(Path(folder).rglob("*.py")):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([package, *parts])] = path
    return modules


def _imported_names(node: ast.AST, module: str, is_package: bool) -> list[str]:
    """Dotted names an import statement of ``module`` reaches (a name per imported item)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    source = node.module or ""
    if node.level:  # relative: from the module's package, one level up per extra dot
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[: len(base) - node.level + 1]
        source = ".".join(base + ([node.module] if node.module else []))
    return [f"{source}.{alias.name}" for alias in node.names]


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The module of ``modules`` that ``name`` (a module, or a name inside one) lives in."""
    while name not in modules and "." in name:
        name = name.rsplit(".", 1)[0]
    return name if name in modules else None


def import_graph(sources=SOURCES) -> dict[str, set[str]]:
    """Module -> the package modules it imports, at module level or inside functions."""
    modules = module_files(sources)
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            for imported in _imported_names(node, name, is_package):
                target = _resolve(imported, modules)
                if target is None or target == name:
                    continue
                if is_package and target.startswith(name + "."):
                    continue  # a package's own __init__ importing its submodules
                graph[name].add(target)
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while not component or component[-1] != node:
                component.append(stack.pop())
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(cycles)


def _write(folder: Path, files: dict[str, str]) -> None:
    for relative, text in files.items():
        path = folder / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_import_graph_sees_function_level_relative_and_re_exported_imports(tmp_path):
    _write(tmp_path / "pkg", {
        "__init__.py": "from pkg.low import helper\n",  # re-export: no edge
        "low.py": "def helper():\n    from pkg.high import run\n    return run\n",
        "high.py": "from .low import helper\n",
        "side.py": "import pkg.low\nfrom pkg import low, high\n",
    })
    graph = import_graph(((tmp_path / "pkg", "pkg"),))
    assert graph["pkg"] == set()
    assert graph["pkg.side"] == {"pkg.low", "pkg.high"}
    assert import_cycles(graph) == [["pkg.high", "pkg.low"]]


def test_import_graph_covers_factors_as_gom_graph_factors():
    graph = import_graph()
    assert "gom_graph.factors.rendering" in graph and "gom_graph.types" in graph
    assert all(name.split(".")[0] == "gom_graph" for name in graph)
    into_factors = {source for source, targets in graph.items()
                    if not source.startswith("gom_graph.factors")
                    and any(t.startswith("gom_graph.factors.") for t in targets)}
    assert into_factors  # the back-end's imports of the factors are edges


def test_no_import_cycles():
    cycles = import_cycles(import_graph())
    assert cycles == [], f"import cycles: {cycles}"


# ----------------------------------------------------------------------------- function size
def long_functions(sources=SOURCES, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """``path:line name (N lines)`` of each function or method longer than ``limit`` lines
    (from its ``def`` line to its last line)."""
    found = []
    for path in module_files(sources).values():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > limit:
                    found.append(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}"
                                 f":{node.lineno} {node.name} ({lines} lines)")
    return found


def test_long_functions_are_found(tmp_path):
    body = "".join(f"    x{i} = {i}\n" for i in range(61))
    _write(tmp_path / "pkg", {"mod.py": f"class A:\n    def short(self):\n        return 1\n\n"
                                        f"def long():\n{body}"})
    assert [f.rsplit(" ", 3)[-3:] for f in long_functions(((tmp_path / "pkg", "pkg"),))] == [
        ["long", "(62", "lines)"]]


def test_no_function_longer_than_the_limit():
    assert long_functions() == []


# ----------------------------------------------------------------------------- benchmarks
def test_package_has_no_bench_subpackage():
    assert [name for name in module_files() if name.split(".")[:2] == ["gom_graph", "bench"]] == []


def test_library_never_imports_the_benchmarks():
    """``gom_graph_bench`` sits beside the library and uses it, never the other way round."""
    found = []
    for name, path in module_files().items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            imported = _imported_names(node, name, path.name == "__init__.py")
            found += [f"{name} imports {i}" for i in imported
                      if i.split(".")[0] == "gom_graph_bench"]
    assert found == []
