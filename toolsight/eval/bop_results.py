"""BOP19 pose results CSV: `scene_id,im_id,obj_id,score,R,t,time`.

One row per estimate; `R` is 9 space-separated values (row-major), `t` 3 space-separated values in
mm, both mapping object to camera coordinates of that image; `time` is the wall time in seconds
spent on the image (BOP requires the same value for all estimates of an image), -1 if unknown.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolsight.geometry.conventions import T_from_bop, T_to_bop

BOP19_HEADER = "scene_id,im_id,obj_id,score,R,t,time"

#: Max deviation of R^T R from identity accepted when reading (results are often rounded).
_ORTHO_TOL = 1e-3


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """One pose estimate of object `obj_id` in image (`scene_id`, `im_id`).

    T_cam_from_obj: (4, 4) float64, translation in mm. time_s: seconds for the image, -1 if unknown.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_cam_from_obj: np.ndarray
    time_s: float = -1.0

    def __post_init__(self) -> None:
        T = np.asarray(self.T_cam_from_obj, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_cam_from_obj must have shape (4, 4), got {T.shape}")
        if not np.all(np.isfinite(T)):
            raise ValueError("T_cam_from_obj must be finite")
        if not math.isfinite(float(self.score)):
            raise ValueError(f"score must be finite, got {self.score}")
        object.__setattr__(self, "T_cam_from_obj", T)


def _fmt(v: float) -> str:
    return repr(float(v))


def format_bop_csv(estimates: Iterable[PoseEstimate]) -> str:
    """BOP19 CSV text (header + one line per estimate, '\\n' line ends)."""
    lines = [BOP19_HEADER]
    for e in estimates:
        R, t = T_to_bop(e.T_cam_from_obj)
        lines.append(
            f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{_fmt(e.score)},"
            f"{' '.join(_fmt(v) for v in R)},{' '.join(_fmt(v) for v in t)},{_fmt(e.time_s)}"
        )
    return "\n".join(lines) + "\n"


def write_bop_csv(path: str | Path, estimates: Iterable[PoseEstimate]) -> None:
    """Write estimates to a BOP19 results CSV at `path`."""
    Path(path).write_text(format_bop_csv(estimates), encoding="utf-8")


def _floats(field: str, name: str, n: int, where: str) -> list[float]:
    parts = field.split()
    if len(parts) != n:
        raise ValueError(f"{where}: {name} needs {n} space-separated values, got {len(parts)}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{where}: {name} has a non-numeric value: {field!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{where}: {name} has a non-finite value: {field!r}")
    return vals


def _int(field: str, name: str, where: str) -> int:
    try:
        return int(field.strip())
    except ValueError:
        raise ValueError(f"{where}: {name} must be an integer, got {field!r}") from None


def _float(field: str, name: str, where: str) -> float:
    try:
        v = float(field.strip())
    except ValueError:
        raise ValueError(f"{where}: {name} must be a number, got {field!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{where}: {name} must be finite, got {field!r}")
    return v


def parse_bop_csv(text: str, source: str = "<string>") -> list[PoseEstimate]:
    """Parse BOP19 CSV text; errors name `source` and the 1-based line number.

    The header line is required. Blank lines are skipped. R must be a rotation up to rounding
    (|R^T R - I| <= 1e-3, det > 0).
    """
    lines = text.splitlines()
    if not lines or lines[0].strip().replace(" ", "") != BOP19_HEADER:
        got = lines[0].strip() if lines else ""
        raise ValueError(f"{source}:1: expected header {BOP19_HEADER!r}, got {got!r}")
    out: list[PoseEstimate] = []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        where = f"{source}:{lineno}"
        fields = line.split(",")
        if len(fields) != 7:
            raise ValueError(f"{where}: expected 7 comma-separated fields, got {len(fields)}")
        scene_id = _int(fields[0], "scene_id", where)
        im_id = _int(fields[1], "im_id", where)
        obj_id = _int(fields[2], "obj_id", where)
        score = _float(fields[3], "score", where)
        R = np.asarray(_floats(fields[4], "R", 9, where)).reshape(3, 3)
        t = _floats(fields[5], "t", 3, where)
        time_s = _float(fields[6], "time", where)
        if time_s < 0 and time_s != -1:
            raise ValueError(f"{where}: time must be >= 0 s or -1 (unknown), got {time_s}")
        if np.abs(R.T @ R - np.eye(3)).max() > _ORTHO_TOL or np.linalg.det(R) <= 0:
            raise ValueError(f"{where}: R is not a rotation matrix: {fields[4]!r}")
        out.append(PoseEstimate(scene_id, im_id, obj_id, score, T_from_bop(R, t), time_s))
    return out


def read_bop_csv(path: str | Path) -> list[PoseEstimate]:
    """Read a BOP19 results CSV (see `parse_bop_csv`)."""
    p = Path(path)
    return parse_bop_csv(p.read_text(encoding="utf-8"), source=str(p))


__all__ = [
    "BOP19_HEADER",
    "PoseEstimate",
    "format_bop_csv",
    "parse_bop_csv",
    "read_bop_csv",
    "write_bop_csv",
]
