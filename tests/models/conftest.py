"""Helpers shared by the model tests."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path


def standin_dirs(
    root: Path, write: Callable[[Path, str], object], variants: Sequence[str]
) -> dict[str, Path]:
    """One stand-in directory `root / v` per file variant `v`, written by `write(root / v, v)`."""
    out = {}
    for v in variants:
        write(root / v, v)
        out[v] = root / v
    return out
