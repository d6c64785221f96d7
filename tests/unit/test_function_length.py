"""No function in services/ or deploy/ is longer than 80 lines (issue 12's measure)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LIMIT = 80


def long_functions(path: Path, limit: int = LIMIT) -> list[tuple[str, int]]:
    """``(name, lines)`` of every function or method in ``path`` longer than ``limit`` lines, from its
    ``def`` (or first decorator) to its last line, nested functions counted on their own as well."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
            lines = node.end_lineno - first + 1
            if lines > limit:
                out.append((node.name, lines))
    return out


def test_no_function_in_services_or_deploy_exceeds_80_lines():
    """Every function under services/ and deploy/ fits in 80 lines."""
    files = sorted(p for d in ("services", "deploy") for p in (ROOT / d).rglob("*.py"))
    assert len(files) > 20
    over = {str(p.relative_to(ROOT)): found for p in files if (found := long_functions(p))}
    assert over == {}


def test_the_measure_counts_decorators_and_nested_functions(tmp_path):
    """An 81-line decorated function and a long nested one are both found; an 80-line one is not."""
    body = "".join(f"    x{i} = {i}\n" for i in range(78))
    nested = "".join(f"        y{i} = {i}\n" for i in range(80))
    src = tmp_path / "m.py"
    src.write_text("@staticmethod\ndef outer():\n" + body + "    return 0\n\n"
                   "def fits():\n" + body + "    return 0\n\n"
                   "def host():\n    def inner():\n" + nested + "    return inner\n")
    found = dict(long_functions(src))
    assert found.get("outer") == 81
    assert "fits" not in found
    assert found.get("inner") == 81 and found.get("host") == 83
