"""Poses as `geometry_msgs` dicts (field names of the messages; metres, quaternion x, y, z, w).

`pose_stamped(T_frame_from_obj, frame_id, stamp)` is a `geometry_msgs/PoseStamped`: the pose of
the object in `frame_id` (tf: the object's frame is the child of `frame_id`);
`transform_stamped` is the same pose as a `geometry_msgs/TransformStamped` for tf2. Quaternions
are canonical (w >= 0).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from toolsight.export import R_from_quaternion_xyzw, quaternion_xyzw_from_R

MM_PER_M = 1000.0


def stamp_from_us(time_us: int) -> dict[str, int]:
    """Microseconds since the epoch -> `builtin_interfaces/Time` {sec, nanosec}."""
    sec, rem = divmod(int(time_us), 1_000_000)
    return {"sec": sec, "nanosec": rem * 1000}


def _T(T_mm: np.ndarray) -> np.ndarray:
    T = np.asarray(T_mm, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"pose must be a finite (4, 4) matrix, got shape {T.shape}")
    return T


def pose_to_ros(T_mm: np.ndarray) -> dict[str, dict[str, float]]:
    """(4, 4) pose, mm -> `geometry_msgs/Pose` {position (m), orientation (x, y, z, w)}."""
    T = _T(T_mm)
    q = quaternion_xyzw_from_R(T[:3, :3])
    p = T[:3, 3] / MM_PER_M
    return {
        "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
        "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }


def _header(frame_id: str, stamp: Mapping[str, int] | None) -> dict[str, Any]:
    if not frame_id or frame_id.startswith("/"):
        raise ValueError(f"frame_id must be a tf2 frame name (no leading '/'), got {frame_id!r}")
    return {
        "stamp": dict(stamp) if stamp is not None else {"sec": 0, "nanosec": 0},
        "frame_id": frame_id,
    }


def pose_stamped(
    T_frame_from_obj: np.ndarray, frame_id: str, stamp: Mapping[str, int] | None = None
) -> dict[str, Any]:
    """`geometry_msgs/PoseStamped` dict of the object pose in `frame_id` (mm in, m out)."""
    return {"header": _header(frame_id, stamp), "pose": pose_to_ros(T_frame_from_obj)}


def transform_stamped(
    T_parent_from_child: np.ndarray,
    frame_id: str,
    child_frame_id: str,
    stamp: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """`geometry_msgs/TransformStamped` dict: tf's transform from `child_frame_id` to
    `frame_id` (the pose of the child in the parent), metres."""
    if not child_frame_id or child_frame_id.startswith("/"):
        raise ValueError(f"child_frame_id must be a tf2 frame name, got {child_frame_id!r}")
    pose = pose_to_ros(T_parent_from_child)
    return {
        "header": _header(frame_id, stamp),
        "child_frame_id": child_frame_id,
        "transform": {"translation": pose["position"], "rotation": pose["orientation"]},
    }


def _xyz(value: Any, keys: tuple[str, ...], where: str) -> np.ndarray:
    if isinstance(value, Mapping):
        missing = [k for k in keys if k not in value]
        if missing:
            raise ValueError(f"{where}: fields {missing} are missing")
        value = [value[k] for k in keys]
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected {len(keys)} numbers, got {value!r}") from None
    if arr.size != len(keys) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: expected {len(keys)} finite numbers ({', '.join(keys)})")
    return arr


def T_from_ros_pose(
    position: Any, orientation: Any, where: str = "pose", units_to_mm: float = MM_PER_M
) -> np.ndarray:
    """`position` ({x, y, z} or [x, y, z], metres by default) and `orientation` ({x, y, z, w}
    or [x, y, z, w]) -> (4, 4) pose, mm."""
    T = np.eye(4)
    try:
        T[:3, :3] = R_from_quaternion_xyzw(_xyz(orientation, ("x", "y", "z", "w"), where))
    except ValueError as exc:
        raise ValueError(f"{where} rotation: {exc}") from None
    T[:3, 3] = _xyz(position, ("x", "y", "z"), f"{where} translation") * units_to_mm
    return T


def T_from_transform(msg: Mapping[str, Any], where: str = "transform") -> np.ndarray:
    """A `geometry_msgs/Transform` dict {translation, rotation} (m) -> T_parent_from_child, mm."""
    for key in ("translation", "rotation"):
        if key not in msg:
            raise ValueError(f"{where}: field '{key}' is missing")
    return T_from_ros_pose(msg["translation"], msg["rotation"], where)
