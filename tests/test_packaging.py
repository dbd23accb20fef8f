"""What the wheel ships, read from pyproject.toml (no build here): the `toolsight` library only.
The services run from a source checkout or the Docker image (deploy/Dockerfile copies
`services/` to /app, on PYTHONPATH); a top-level `services` package in site-packages would
clash with any other project's."""

from __future__ import annotations

import re
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]
SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def _matches(pattern: str, package: str) -> bool:
    """setuptools' `find` patterns are shell-style: `*` matches any run, dots included."""
    return re.fullmatch(re.escape(pattern).replace(r"\*", ".*"), package) is not None


def _packages() -> list[str]:
    """Dotted names of the regular packages in the tree (like setuptools' `find_packages`:
    folders with an `__init__.py` below folders with one)."""
    out: list[str] = []
    stack = [d for d in ROOT.iterdir() if (d / "__init__.py").is_file()]
    while stack:
        d = stack.pop()
        out.append(".".join(d.relative_to(ROOT).parts))
        stack += [c for c in d.iterdir() if (c / "__init__.py").is_file()]
    return sorted(out)


def test_the_wheel_ships_no_services_package() -> None:
    find = SETUPTOOLS["packages"]["find"]
    include = find.get("include", ["*"])  # setuptools' default: every package found
    for pkg in ("services", "services.gateway", "services.common"):
        assert not any(_matches(p, pkg) for p in include), f"{pkg} is packaged by {include}"
    # what setuptools' discovery then finds in this tree
    found = [p for p in _packages() if any(_matches(i, p) for i in include)]
    assert "toolsight.client" in found
    assert not [p for p in found if p.split(".")[0] != "toolsight"], found
    assert not [k for k in SETUPTOOLS.get("package-data", {}) if k.startswith("services")]


def test_the_wheel_ships_the_library() -> None:
    include = SETUPTOOLS["packages"]["find"]["include"]
    for pkg in ("toolsight", "toolsight.client", "toolsight.pose", "toolsight.tracking"):
        assert any(_matches(p, pkg) for p in include), f"{pkg} is not packaged by {include}"
    assert "py.typed" in SETUPTOOLS["package-data"]["toolsight"]
