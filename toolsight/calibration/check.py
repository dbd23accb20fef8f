"""Calibration check per frame set: does each camera agree with the fused poses?

After the multi-view fusion (the contour refinement over all views), each camera's residual is
the median, over the frame set's accepted poses, of that pose's median contour residual in that
view (`PoseResult.contour_residual_px`), pixels. With a good calibration every camera fits the
fused poses to a fraction of a pixel; a camera whose extrinsics are off (bumped, drifted) is
pulled away from the others and shows a residual well above theirs. A camera is flagged when its
residual exceeds both `min_px` and `ratio` times the median residual of the other cameras; its
views then get `weight` in a second fusion (`refuse_with_weights`), so that it no longer drags
the poses the other cameras agree on.

The thresholds were chosen on tuning seed 41 (2 recordings x 5 frame sets x 5 cameras, GT
masks): clean, the largest residual 0.55 px and ratio 1.4; `--real-rig` (0.15 deg / 1.5 mm on
every camera, CAD and time errors) 2.2 px and 4.5; camera 2 turned by 1 deg: 7.1-11.1 px and
ratio 18-32. Thresholds 3 px and 5x flag none of the first two and every frame set of the third.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from toolsight.config_checks import check_at_least, check_range
from toolsight.instruments.instrument import Instrument
from toolsight.pose.contour import refine_contour
from toolsight.pose.contour_config import ContourRefineConfig
from toolsight.pose.residual_error import expected_error_mm
from toolsight.pose.types import PoseResult, PoseStatus, PoseView
from toolsight.render.base import Renderer


@dataclass(frozen=True)
class CalibrationCheckConfig:
    """When a camera disagrees with the others.

    Attributes:
        min_px: a camera is flagged only above this residual, pixels.
        ratio: ... and above this multiple of the other cameras' median residual.
        min_poses: accepted poses the frame set needs for the check (fewer: nothing flagged).
        weight: fusion weight of a flagged camera's views in the second fusion.
    """

    min_px: float = 3.0
    ratio: float = 5.0
    min_poses: int = 1
    weight: float = 0.1

    def __post_init__(self) -> None:
        check_at_least(self, 0, "min_px")
        check_at_least(self, 1, "ratio")
        check_range(self, "weight", lo=0, hi=1, lo_open=True)


@dataclass(frozen=True)
class CameraCheck:
    """One camera in one frame set.

    Attributes:
        cam_id: camera id.
        residual_px: median contour residual of the accepted poses in this camera, pixels
            (nan when no accepted pose was seen by it).
        others_px: median residual of the other cameras, pixels (nan when none).
        n_poses: accepted poses seen by this camera.
        flagged: the camera disagrees with the others (see the module docstring).
    """

    cam_id: int
    residual_px: float
    others_px: float
    n_poses: int
    flagged: bool

    def as_dict(self) -> dict[str, object]:
        def f(v: float) -> float | None:
            return float(v) if np.isfinite(v) else None

        return {
            "cam_id": self.cam_id,
            "residual_px": f(self.residual_px),
            "others_px": f(self.others_px),
            "n_poses": self.n_poses,
            "flagged": self.flagged,
        }


def is_accepted(p: PoseResult) -> bool:
    """An `ok` pose with a finite `T_world_from_obj` (what the check and the targets use)."""
    return p.status == PoseStatus.OK and bool(np.all(np.isfinite(p.T_world_from_obj)))


def check_cameras(
    poses: Sequence[PoseResult],
    cam_ids: Sequence[int],
    config: CalibrationCheckConfig | None = None,
) -> dict[int, CameraCheck]:
    """The calibration check of one frame set: cam_id -> `CameraCheck` for every camera."""
    cfg = config or CalibrationCheckConfig()
    ok = [p for p in poses if is_accepted(p)]
    per: dict[int, list[float]] = {int(c): [] for c in cam_ids}
    for p in ok:
        for c, r in p.contour_residual_px.items():
            if int(c) in per and np.isfinite(r):
                per[int(c)].append(float(r))
    med = {c: float(np.median(v)) if v else float("nan") for c, v in per.items()}
    out = {}
    for c in per:
        others = [m for d, m in med.items() if d != c and np.isfinite(m)]
        others_px = float(np.median(others)) if others else float("nan")
        flagged = bool(
            len(ok) >= cfg.min_poses
            and np.isfinite(med[c])
            and np.isfinite(others_px)
            and med[c] > cfg.min_px
            and med[c] > cfg.ratio * others_px
        )
        out[c] = CameraCheck(c, med[c], others_px, len(per[c]), flagged)
    return out


def flagged_cameras(checks: Mapping[int, CameraCheck]) -> list[int]:
    """The cam_ids a check flags, sorted."""
    return sorted(c for c, k in checks.items() if k.flagged)


def refuse_with_weights(
    renderer: Renderer,
    poses: Sequence[PoseResult],
    views: Sequence[list[PoseView]],
    instruments: Mapping[int, Instrument],
    mesh_keys: Mapping[int, str],
    weights: Mapping[int, float],
    config: ContourRefineConfig | None = None,
) -> list[PoseResult]:
    """The accepted poses fused again with per-camera view weights (others unchanged).

    Args:
        poses: one frame set's poses; views: each pose's `PoseView`s (aligned).
        weights: cam_id -> weight (cameras not listed keep 1).
        config: the contour refinement settings the poses were refined with.

    Returns:
        New `PoseResult`s (pose, per-camera poses, residuals and `expected_error_mm` replaced;
        status, confidence and verification kept: the pose moved by a fraction of a
        millimetre, and the confidence stays lowered by the first fusion's disagreement).
    """
    out = []
    for p, vs in zip(poses, views, strict=True):
        if not is_accepted(p) or len(vs) < 2:
            out.append(p)
            continue
        wv = [replace(v, weight=float(weights.get(v.cam_id, 1.0))) for v in vs]
        ins = instruments[p.obj_id]
        ref = refine_contour(
            renderer, mesh_keys[p.obj_id], ins.info, wv, p.T_world_from_obj, config
        )
        T_cam = {
            c: vs_cam.camera.T_cam_from_world @ ref.T_world_from_obj
            for vs_cam in vs
            for c in [vs_cam.cam_id]
        }
        # cameras without a view of this instance keep their pose mapped through the new one
        for c, T_old in p.T_cam_from_obj.items():
            if c not in T_cam:
                T_cw = T_old @ np.linalg.inv(p.T_world_from_obj)
                T_cam[c] = T_cw @ ref.T_world_from_obj
        out.append(
            replace(
                p,
                T_world_from_obj=ref.T_world_from_obj,
                T_cam_from_obj=dict(sorted(T_cam.items())),
                contour_residual_px=dict(ref.residual_px),
                expected_error_mm=expected_error_mm(ref.residual_px, T_cam, wv),
            )
        )
    return out
