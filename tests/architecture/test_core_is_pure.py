"""docs/architecture.md code rule 1: the core library never imports service frameworks or reads
the environment."""

from __future__ import annotations

import ast
from pathlib import Path

import toolsight

FORBIDDEN_MODULES = {
    "fastapi",
    "redis",
    "pydantic",
    "pydantic_settings",
    "uvicorn",
    "starlette",
    "services",
}
CORE = Path(toolsight.__file__).parent


def _imports(tree: ast.AST) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_core_does_not_import_service_frameworks() -> None:
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        bad = _imports(ast.parse(path.read_text())) & FORBIDDEN_MODULES
        if bad:
            offenders.append(f"{path.relative_to(CORE.parent)}: {sorted(bad)}")
    assert not offenders, "core imports service frameworks:\n" + "\n".join(offenders)


def test_core_does_not_read_environment() -> None:
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        src = path.read_text()
        if "os.environ" in src or "getenv(" in src:
            offenders.append(str(path.relative_to(CORE.parent)))
    assert not offenders, f"core reads environment variables: {offenders}"
