"""Pose exports for robotics users: 4x4 matrices, R|t and quaternion + metres (ROS).

Conventions (see `toolsight.geometry.conventions`): a pose `T_a_from_b` maps points of frame b
to frame a, `x_a = T_a_from_b @ x_b`; toolsight works in millimetres, ROS in metres.

Each pose is exported as one JSON object (`pose_record`):

    {"matrix_4x4_mm": [[...4], ...4],     row-major homogeneous matrix, translation in mm
     "R": [[...3], ...3],                 row-major rotation matrix (det +1)
     "t_mm": [x, y, z],
     "t_m": [x, y, z],                    the same translation in metres
     "quaternion_xyzw": [x, y, z, w],     unit Hamilton quaternion, scalar LAST, w >= 0
     "ros_pose": {"position": {"x", "y", "z"} (m),
                  "orientation": {"x", "y", "z", "w"}}}   geometry_msgs/Pose field names

The quaternion order is x, y, z, w as in ROS `geometry_msgs/Quaternion`, tf2 and
`scipy.spatial.transform.Rotation.as_quat()`; Eigen's `Quaterniond(w, x, y, z)` constructor and
`transforms3d` take w first. `q` and `-q` are the same rotation; the export picks `w >= 0`.

`poses_document` turns a `PredictionRun` into one JSON document (`write_poses_json`): per
multi-view sample, per instance, the world pose `T_world_from_obj` and the pose in every camera
`T_cam_from_obj` (`cam_id` keys as strings), with status and score; its `versions` holds the
library versions of the process that wrote it (`toolsight.versions.library_versions`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from toolsight.geometry.conventions import quaternion_xyzw_from_R
from toolsight.versions import library_versions

if TYPE_CHECKING:
    from toolsight.pose.types import PoseResult
    from toolsight.predict import PredictionRun, SampleResult

POSES_FORMAT = "toolsight-poses/1"
QUATERNION_ORDER = "x,y,z,w (ROS geometry_msgs/Quaternion: Hamilton, scalar last, w >= 0)"


def _rotation(R: np.ndarray, name: str = "R") -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"{name} must be a finite (3, 3) rotation matrix, got shape {R.shape}")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) <= 0:
        raise ValueError(f"{name} is not a rotation matrix (R^T R != I or det <= 0)")
    return R


def R_from_quaternion_xyzw(q: np.ndarray) -> np.ndarray:
    """(4,) quaternion (x, y, z, w), any non-zero norm -> (3, 3) rotation matrix."""
    from scipy.spatial.transform import Rotation

    a = np.asarray(q, dtype=np.float64).reshape(-1)
    if a.shape != (4,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-12:
        raise ValueError(f"q must be 4 finite values (x, y, z, w), not all zero, got {q!r}")
    return np.asarray(Rotation.from_quat(a / np.linalg.norm(a)).as_matrix(), dtype=np.float64)


def T_from_quaternion_xyzw_m(q: np.ndarray, t_m: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) and translation (3,) in metres -> (4, 4) pose in mm."""
    t = np.asarray(t_m, dtype=np.float64).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"t_m must be 3 finite values (metres), got {t_m!r}")
    T = np.eye(4)
    T[:3, :3] = R_from_quaternion_xyzw(q)
    T[:3, 3] = 1000.0 * t
    return T


def pose_record(T_mm: np.ndarray) -> dict[str, Any]:
    """A (4, 4) pose with translation in mm -> the JSON object of the module docstring."""
    T = np.asarray(T_mm, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_mm must be a finite (4, 4) array, got shape {T.shape}")
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
        raise ValueError(f"T_mm must have last row [0, 0, 0, 1], got {T[3].tolist()}")
    R = _rotation(T[:3, :3], "T_mm[:3, :3]")
    t = T[:3, 3]
    q = quaternion_xyzw_from_R(R)
    t_m = t / 1000.0
    return {
        "matrix_4x4_mm": T.tolist(),
        "R": R.tolist(),
        "t_mm": t.tolist(),
        "t_m": t_m.tolist(),
        "quaternion_xyzw": q.tolist(),
        "ros_pose": {
            "position": {"x": float(t_m[0]), "y": float(t_m[1]), "z": float(t_m[2])},
            "orientation": {
                "x": float(q[0]),
                "y": float(q[1]),
                "z": float(q[2]),
                "w": float(q[3]),
            },
        },
    }


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(float(v)) else None


def _instance_record(p: PoseResult, names: Mapping[int, str]) -> dict[str, Any]:
    """One pose of `poses_document` (poses null when not finite)."""
    finite = bool(np.all(np.isfinite(p.T_world_from_obj)))
    return {
        "obj_id": int(p.obj_id),
        "name": names.get(p.obj_id, f"obj_{p.obj_id:06d}"),
        "status": p.status.value,
        "message": p.message,
        "score": _finite_or_none(p.final_score),
        "confidence": _finite_or_none(p.confidence),
        "image_confidence": _finite_or_none(p.verification.get("image_confidence", math.nan)),
        "expected_error_mm": _finite_or_none(p.expected_error_mm),
        "residual_px": {
            str(c): _finite_or_none(r) for c, r in sorted(p.contour_residual_px.items())
        },
        "n_views": int(p.n_views),
        "T_world_from_obj": pose_record(p.T_world_from_obj) if finite else None,
        "T_cam_from_obj": {
            str(c): pose_record(T) if finite else None for c, T in sorted(p.T_cam_from_obj.items())
        },
    }


def _sample_record(s: SampleResult, names: Mapping[int, str]) -> dict[str, Any]:
    """One sample of `poses_document`: its images, poses, calibration check and answers."""
    return {
        "recording": int(s.sample.recording),
        "index": int(s.sample.index),
        "images": {str(c): [int(a), int(b)] for c, (a, b) in s.sample.images.items()},
        "seconds": float(s.seconds),
        "instances": [_instance_record(p, names) for p in s.poses],
        "calibration_check": [k.as_dict() for _, k in sorted(s.calibration_check.items())],
        "answers": [
            {
                "obj_id": int(a.obj_id),
                "name": names.get(a.obj_id, f"obj_{a.obj_id:06d}"),
                "status": a.status.value,
                "instance": a.pose,
                "confidence": float(a.confidence),
                "reason": a.reason,
            }
            for a in s.answers
        ],
    }


def poses_document(run: PredictionRun, names: Mapping[int, str] | None = None) -> dict[str, Any]:
    """All poses of a prediction run as one JSON-ready document.

    Instances are listed with every status (`ok`, `not_converged`, `rejected`); a pose that is
    not finite (no usable view) is null. `answers` gives one entry per registered instrument:
    `ok` (`instance` indexes `instances`), `rejected` (posed, not verified; `reason`) or
    `absent` (not detected); `confidence` is the verified probability that a pose is right
    (null when it was not verified), lowered by the contour residuals: `image_confidence` is
    the image verification's alone, `expected_error_mm` the position error the residuals
    imply and `residual_px` the per-camera median contour residuals
    (`toolsight.pose.residual_error`). `T_cam_from_obj` has one entry per camera of the sample
    (string cam_id keys); `images` maps cam_id -> [scene_id, im_id] of the BOP dataset.
    `calibration_check` lists per camera its residual against the fused poses (px), the
    other cameras' median and whether it is `flagged` (`toolsight.calibration.check`). With
    self-calibration, `calibrations` gives per recording each camera's correction (deg, mm,
    `T_true_from_written`) and residuals before/after (px).
    """
    names = names or {}
    samples = [_sample_record(s, names) for s in run.samples]
    doc: dict[str, Any] = {
        "format": POSES_FORMAT,
        "units": {"matrix_4x4_mm": "mm", "t_mm": "mm", "t_m": "m", "ros_pose.position": "m"},
        "quaternion_order": QUATERNION_ORDER,
        "convention": "T_a_from_b maps frame-b points to frame a: x_a = T_a_from_b @ x_b",
        "versions": library_versions(),
        "samples": samples,
    }
    if run.calibrations:  # predict --self-calibrate: the corrections per recording
        from toolsight.calibration.report import calibrations_to_dict

        doc["calibrations"] = calibrations_to_dict(run.calibrations)["recordings"]
    return doc


def write_poses_json(
    path: str | Path, run: PredictionRun, names: Mapping[int, str] | None = None
) -> None:
    """Write `poses_document(run, names)` as strict JSON (no NaN) to `path`."""
    Path(path).write_text(json.dumps(poses_document(run, names), indent=1, allow_nan=False))


__all__ = [
    "POSES_FORMAT",
    "QUATERNION_ORDER",
    "R_from_quaternion_xyzw",
    "T_from_quaternion_xyzw_m",
    "pose_record",
    "poses_document",
    "quaternion_xyzw_from_R",
    "write_poses_json",
]
