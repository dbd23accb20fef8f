"""No function of `toolsight` or `services` is longer than 120 lines (issue 17): a longer one
is split into named steps (docs/architecture.md, code rules)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_LINES = 120


def _long_functions(path: Path, max_lines: int, root: Path = ROOT) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    return [
        f"{path.relative_to(root)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
        for n in ast.walk(tree)
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)
        and n.end_lineno is not None
        and n.end_lineno - n.lineno + 1 > max_lines
    ]


def test_no_function_is_longer_than_120_lines() -> None:
    files = [p for pkg in ("toolsight", "services") for p in sorted((ROOT / pkg).rglob("*.py"))]
    assert len(files) > 100
    assert [f for p in files for f in _long_functions(p, MAX_LINES)] == []


def test_the_length_check_sees_a_long_function(tmp_path: Path) -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    p = tmp_path / "example.py"
    p.write_text(f"def long():\n{body}\n\n\ndef short():\n    return 1\n", encoding="utf-8")
    assert [s.split()[1] for s in _long_functions(p, MAX_LINES, tmp_path)] == ["long"]
