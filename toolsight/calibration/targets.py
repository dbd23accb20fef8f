"""Calibration targets from the pose stage's results, and frame sets in corrected cameras."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from toolsight.calibration.check import is_accepted
from toolsight.calibration.self_calibration import CalibrationTarget, SelfCalibrationResult
from toolsight.data.frameset import FrameSet, View
from toolsight.detection.types import Instance3D
from toolsight.instruments.instrument import Instrument
from toolsight.pose.types import PoseResult, PoseView


def calibration_targets(
    frame_set: int,
    poses: Sequence[PoseResult],
    views: Sequence[list[PoseView]],
    instruments: Mapping[int, Instrument],
    mesh_keys: Mapping[int, str],
    min_views: int = 2,
) -> list[CalibrationTarget]:
    """The `ok` poses of one frame set (seen in at least `min_views` views) as targets.

    Args:
        frame_set: index of the frame set within its recording.
        poses: the estimator's poses; views: each pose's `PoseView`s (aligned with `poses`).
        instruments, mesh_keys: obj_id -> the instrument and its mesh key in the renderer.
    """
    out = []
    for p, vs in zip(poses, views, strict=True):
        if not is_accepted(p) or len(vs) < min_views:
            continue
        ins = instruments[p.obj_id]
        out.append(
            CalibrationTarget(
                frame_set, p.obj_id, mesh_keys[p.obj_id], ins.info, p.T_world_from_obj, list(vs)
            )
        )
    return out


def instance_views(
    frameset: FrameSet, instance: Instance3D, min_mask_px: int, use_depth: bool
) -> list[PoseView]:
    """The `PoseView`s of one 3D instance (as the pose stage builds them)."""
    out = []
    for v in frameset.views:
        m = instance.masklets.get(v.cam_id)
        if m is None or int(np.count_nonzero(m.mask)) < min_mask_px:
            continue
        out.append(PoseView(v.cam_id, v.camera, m.mask, v.rgb, v.depth if use_depth else None))
    return out


def corrected_frameset(frameset: FrameSet, calibration: SelfCalibrationResult) -> FrameSet:
    """`frameset` with each camera's extrinsics corrected by `calibration`."""
    return FrameSet(
        [
            View(
                v.cam_id,
                calibration.corrected_camera(v.camera, v.cam_id),
                v.rgb,
                v.depth,
                v.timestamp_us,
                v.image_ref,
            )
            for v in frameset.views
        ]
    )
