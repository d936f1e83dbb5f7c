"""The layering the architecture promises, checked on the source: only shared/bus.py speaks Zenoh; inside each
service only its `main` (the edge that wires the pure parts to the bus) reaches the bus; the running services never
load the offline package (training, evaluation, datasets, recording, the compared methods) or the training extra;
and no module imports itself back through others."""

import ast
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Besides each service's main.py: the command line, the demo runner and `skyhand status`, which are bus clients.
BUS_CLIENTS = {"services/cli.py", "services/demo/run.py", "services/status.py", "services/emulators/cli.py"}
# The packages whose import graph must have no cycle.
GRAPH_ROOTS = ("shared", "services", "offline", "bench", "scripts")
# The training extra of pyproject.toml: a running service imports none of it.
TRAINING_EXTRA = ("torch", "onnx")


def imported_modules(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def sources(folders: tuple[str, ...] = ("shared", "services", "bench", "scripts")) -> list[Path]:
    return sorted(p for folder in folders for p in (ROOT / folder).rglob("*.py"))


def test_only_the_bus_adapter_imports_zenoh():
    offenders = [str(p.relative_to(ROOT)) for p in sources(GRAPH_ROOTS)
                 if any(m == "zenoh" or m.startswith("zenoh.") for m in imported_modules(p))]
    assert offenders == ["shared/bus.py"]


def test_service_logic_does_not_reach_the_bus():
    offenders = []
    for p in sources():
        rel = str(p.relative_to(ROOT))
        if not rel.startswith("services/") or p.name == "main.py" or rel in BUS_CLIENTS:
            continue
        if any(m == "shared.bus" or m.startswith("shared.bus.") for m in imported_modules(p)):
            offenders.append(rel)
    assert offenders == [], offenders


# -- the running services and the offline package ---------------------------------------------------------------


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST, in_function: bool = False) -> Iterator[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement with whether it sits inside a function, leaving out `if TYPE_CHECKING:` bodies (those
    run only under a type checker)."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node, in_function
        elif isinstance(node, ast.If) and _is_type_checking(node.test):
            for other in node.orelse:
                yield from _imports(other, in_function)
        else:
            nested = in_function or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
            yield from _imports(node, nested)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _targets(node: ast.Import | ast.ImportFrom, importer: str, is_package: bool) -> list[str]:
    """The dotted names an import statement loads: `from a import b` loads a.b where b is a module, else a."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:  # relative: from the importer's own package upwards
        package = importer.split(".") if is_package else importer.split(".")[:-1]
        anchor = package[: len(package) - node.level + 1]
        base = ".".join([*anchor, *([base] if base else [])])
    return [base, *(f"{base}.{alias.name}" for alias in node.names)]


def test_no_service_module_imports_the_offline_package():
    """services/ and shared/ import nothing of offline/. The one exception: services/cli.py's dispatch of `skyhand
    train|eval|record`, which imports offline lazily inside a function, so `skyhand run ...` never loads it."""
    offenders = []
    for p in sources(("shared", "services")):
        rel = str(p.relative_to(ROOT))
        for node, in_function in _imports(ast.parse(p.read_text(), rel)):
            loads = _targets(node, _module_name(p), p.name == "__init__.py")
            if not any(m == "offline" or m.startswith("offline.") for m in loads):
                continue
            if rel == "services/cli.py" and in_function:
                continue
            offenders.append(f"{rel}:{node.lineno}")
    assert offenders == [], offenders


def test_the_running_vision_worker_loads_no_training_code():
    """A fresh interpreter that imports the vision worker's service module (and builds nothing) holds no module of
    offline/ and none of the training extra (torch, onnx)."""
    probe = ("import sys, services.vision_worker.main\n"
             f"roots = {('offline', *TRAINING_EXTRA)!r}\n"
             "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in roots)))\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == [], f"the vision worker loads {done.stdout.strip()}"


# -- no import cycles ---------------------------------------------------------------------------------------------


def graph_of(modules: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    """Module → the modules of `modules` it imports, from their source ({name: (source, is_package)}): every
    import, at module level or inside a function, except those under `if TYPE_CHECKING:`."""
    graph: dict[str, set[str]] = {}
    for name, (source, is_package) in modules.items():
        graph[name] = {target for node, _ in _imports(ast.parse(source, name))
                       for target in _targets(node, name, is_package) if target in modules and target != name}
    return graph


def import_graph(roots: tuple[str, ...] = GRAPH_ROOTS) -> dict[str, set[str]]:
    return graph_of({_module_name(p): (p.read_text(), p.name == "__init__.py") for p in sources(roots)})


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph as [a, b, ..., a], or None: a depth-first search that stops at the first back edge."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt):], nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)) is not None:
            return found
    return None


def test_find_cycle_names_the_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]


def test_import_graph_reads_lazy_imports_and_skips_type_checking_ones():
    modules = {
        "pkg": ("", True),
        "pkg.a": ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import b\n"
                  "def f():\n    from . import c\n", False),
        "pkg.b": ("import pkg.a\n", False),
        "pkg.c": ("class C:\n    def m(self):\n        from pkg.b import x\n", False),
    }
    # `from . import c` loads the package (its __init__) and then c; the TYPE_CHECKING import loads nothing.
    assert graph_of(modules) == {"pkg": set(), "pkg.a": {"pkg", "pkg.c"}, "pkg.b": {"pkg.a"}, "pkg.c": {"pkg.b"}}
    assert find_cycle(graph_of(modules)) == ["pkg.a", "pkg.c", "pkg.b", "pkg.a"]
    assert "offline.evaluate" in import_graph()["services.cli"]  # the CLI's dispatch, inside a function


def test_no_import_cycles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])
