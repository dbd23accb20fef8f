"""JSON read/write for BOP files: errors that name the file, atomic compact writes."""

from __future__ import annotations

import json
import os
from pathlib import Path

from toolsight.data.bop_types import DatasetError


def read_json(path: Path) -> object:
    """Parse `path`; a missing file or bad JSON raises `DatasetError` naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(
            f"{path}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}"
        ) from None


def dumps_bop(obj: object) -> str:
    """bop_toolkit-like layout: one line per top-level key or list element, exact floats."""
    if isinstance(obj, dict) and obj:
        body = ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(v)}" for k, v in obj.items())
        return "{\n" + body + "\n}\n"
    if isinstance(obj, list) and obj:
        return "[\n" + ",\n".join(f"  {json.dumps(v)}" for v in obj) + "\n]\n"
    return json.dumps(obj) + "\n"


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write to a temporary file beside `path`, then rename over it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def write_json_atomic(path: Path, obj: object) -> None:
    """`dumps_bop(obj)` to `path`, atomically."""
    write_bytes_atomic(path, dumps_bop(obj).encode("utf-8"))
