"""Small helpers shared by the YAML-based readers (Kalibr, ROS)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from toolsight.rig.rig_file import RigError, read_text


def load_yaml(path: Path) -> Any:
    """The YAML document of `path` (safe loader); `RigError` when absent or malformed. A
    leading OpenCV `%YAML:1.0` directive (not valid YAML 1.1) is skipped."""
    import yaml

    text = read_text(path)
    if text.startswith("%YAML:"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RigError(f"{path}: not valid YAML ({exc})") from None


def numbers(value: Any, n: int | None, where: str) -> np.ndarray:
    """`value` as a flat float64 array (of `n` values when given); `RigError` naming `where`."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise RigError(f"{where}: expected a list of numbers, got {value!r}") from None
    if n is not None and arr.size != n:
        raise RigError(f"{where}: expected {n} numbers, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise RigError(f"{where}: non-finite numbers")
    return arr


def field(entry: Any, key: str, where: str) -> Any:
    """`entry[key]`; `RigError` when `entry` is not a mapping or lacks `key`."""
    if not isinstance(entry, dict):
        raise RigError(f"{where}: expected a mapping, got {type(entry).__name__}")
    if key not in entry:
        raise RigError(f"{where}: field '{key}' is missing")
    return entry[key]
