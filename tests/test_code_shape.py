"""The shape the architecture promises, checked on the source: no function over 80 lines and no class over 250 in
the running code (services/ and shared/), so each stays one readable thing."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LIMITS = {"function": 80, "class": 250}


def too_long(root: Path, folders: tuple[str, ...]) -> list[str]:
    """Every function and class under ``folders`` of ``root`` longer than its limit, as 'path:line name (n lines)'."""
    found = []
    for folder in folders:
        for path in sorted((root / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                    continue
                kind = "class" if isinstance(node, ast.ClassDef) else "function"
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > LIMITS[kind]:
                    found.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({lines} lines)")
    return found


def test_no_function_over_80_lines_and_no_class_over_250_in_services_and_shared():
    assert too_long(ROOT, ("services", "shared")) == []


def test_the_check_finds_a_long_function_and_a_long_class(tmp_path):
    package = tmp_path / "pkg"
    package.mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(80))
    methods = "\n".join(f"    def m{i}(self):\n        return {i}\n" for i in range(84))
    (package / "short.py").write_text("def fine():\n    return 1\n")
    (package / "long.py").write_text(f"def long():\n{body}\n\n\nclass Big:\n{methods}")
    assert too_long(tmp_path, ("pkg",)) == ["pkg/long.py:1 long (81 lines)", "pkg/long.py:84 Big (252 lines)"]
