"""The layering the architecture promises, checked on the source: only shared/bus.py speaks Zenoh, and inside each
service only its `main` (the edge that wires the pure parts to the bus) reaches the bus."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Besides each service's main.py: the command line, the demo runner and `skyhand status`, which are bus clients.
BUS_CLIENTS = {"services/cli.py", "services/demo/run.py", "services/status.py"}


def imported_modules(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def sources() -> list[Path]:
    return sorted(p for folder in ("shared", "services", "bench", "scripts") for p in (ROOT / folder).rglob("*.py"))


def test_only_the_bus_adapter_imports_zenoh():
    offenders = [str(p.relative_to(ROOT)) for p in sources()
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
