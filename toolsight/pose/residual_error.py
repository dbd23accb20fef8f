"""How far off a final pose probably is, from its contour residuals (issue 15: honest confidence).

The image verification (`toolsight.pose.acceptance`) says whether a pose is *right* (ADD(-S)
below a tenth of the diameter); it cannot tell a pose 0.2 mm off from one 2 mm off, which a
real rig (extrinsics off by 0.15 deg / 1.5 mm per camera, a CAD file 0.5 % off, docs/
calibration.md) produces: the views then disagree and the fused pose fits none of them
exactly. The contour refinement leaves that disagreement in its per-view residuals
(`PoseResult.contour_residual_px`, the median |point-to-line distance| of the matched contour
points, px). Converted to the object's depth plane (residual x depth / focal length) it is an
expected position error in mm, and `ResidualDiscount.factor` turns it into the factor by which
the verified confidence is lowered.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from toolsight.config_checks import check_at_least, check_positive
from toolsight.pose.types import PoseView


def expected_error_mm(
    residual_px: Mapping[int, float],
    T_cam_from_obj: Mapping[int, np.ndarray],
    views: Sequence[PoseView],
) -> float:
    """Expected position error of a fused pose, mm: the view-weighted root mean square over
    the views with a finite residual of residual_px x depth / focal length.

    Args:
        residual_px: cam_id -> the view's median contour residual at the final pose, px.
        T_cam_from_obj: cam_id -> (4, 4) mm, the final pose in each camera (depth = t_z).
        views: the `PoseView`s the pose was fused from (their cameras' K and their weights).

    Returns:
        mm; nan when no view has a finite residual in front of its camera. The RMS (not the
        median) so that one camera pulled away from the others raises it.
    """
    num, den = 0.0, 0.0
    for v in views:
        r = float(residual_px.get(v.cam_id, math.nan))
        T = T_cam_from_obj.get(v.cam_id)
        if T is None or not math.isfinite(r) or v.weight <= 0:
            continue
        z = float(np.asarray(T, dtype=np.float64)[2, 3])
        if not (math.isfinite(z) and z > 0):
            continue
        f = 0.5 * float(v.camera.K[0, 0] + v.camera.K[1, 1])
        num += v.weight * (r * z / f) ** 2
        den += v.weight
    return math.sqrt(num / den) if den > 0 else math.nan


@dataclass(frozen=True)
class ResidualDiscount:
    """How the expected error lowers the verified confidence (`toolsight.pose.acceptance.
    reported_confidence`).

    Attributes:
        free_mm: expected error an exact rig and model leave: no discount up to it, mm.
        scale_mm: above it the factor is exp(-(error - free_mm) / scale_mm), mm (inf: no
            discount).

    1.0 mm and 0.5 mm were chosen on tuning seed 41 (GT masks, clean and `--real-rig` pooled:
    the best Spearman correlation between confidence and ADD(-S), -0.67 -> -0.85, on a grid of
    `benchmarks/confidence_residuals.py --tune`; docs/calibration.md, "Honest confidence").
    """

    free_mm: float = 1.0
    scale_mm: float = 0.5

    def __post_init__(self) -> None:
        check_at_least(self, 0.0, "free_mm")
        check_positive(self, "scale_mm")

    def factor(self, error_mm: float) -> float:
        """Factor in (0, 1] on the verified confidence: 1 up to `free_mm`, then
        exp(-(error - free_mm) / scale_mm); 1 for nan (no residual: not refined)."""
        if not math.isfinite(error_mm):
            return 1.0
        return math.exp(-max(0.0, error_mm - self.free_mm) / self.scale_mm)


__all__ = ["ResidualDiscount", "expected_error_mm"]
