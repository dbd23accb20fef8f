"""Pose-stage result types."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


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
