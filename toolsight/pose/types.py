"""Pose-stage result types."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from toolsight.geometry.camera import Camera


class PoseStatus(str, Enum):
    """Outcome of pose estimation for one instance; never report a pose without one."""

    OK = "ok"
    NOT_CONVERGED = "not_converged"
    REJECTED = "rejected"


@dataclass
class PoseResult:
    """Pose of one 3D instance.

    Attributes:
        obj_id: instrument id.
        T_world_from_obj: (4, 4) mm.
        T_cam_from_obj: cam_id -> (4, 4) mm, for every view of the frame set.
        coarse_score, final_score: higher is better; their scale is backend-specific.
        score_margin: best minus runner-up coarse score.
        contour_residual_px: cam_id -> median contour reprojection error after refinement (px).
        n_views: number of views used.
        status: ok / not_converged / rejected.
        message: why, when status is not ok.
        timings_s: stage name -> seconds.
    """

    obj_id: int
    T_world_from_obj: np.ndarray
    T_cam_from_obj: dict[int, np.ndarray]
    coarse_score: float
    final_score: float
    score_margin: float
    contour_residual_px: dict[int, float]
    n_views: int
    status: PoseStatus
    message: str = ""
    timings_s: dict[str, float] = field(default_factory=dict)


@dataclass
class PoseView:
    """What the pose stage sees of one instance in one view.

    Attributes:
        cam_id: camera id.
        camera: calibrated camera (`T_cam_from_world`, K, size; distortion allowed — the pose
            stage works on ideal pixels, see `Camera.undistort_points`).
        mask: (H, W) bool modal masklet of the instance in this view.
        rgb: (H, W, 3) uint8 or None.
        depth: (H, W) float32 mm (0 = missing) or None for RGB only.
    """

    cam_id: int
    camera: Camera
    mask: np.ndarray
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
