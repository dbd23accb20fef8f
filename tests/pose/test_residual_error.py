"""`toolsight.pose.residual_error` and the residual factor on the reported confidence
(`toolsight.pose.acceptance.reported_confidence`): a fused pose the views disagree on (a
camera's written extrinsics off by millimetres) reports a larger expected error and a lower
confidence than the pose of an exact rig (issue 15 item 4)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from tests.conftest import PlaneScene
from toolsight.data.frameset import FrameSet, View
from toolsight.estimator import Estimator
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import make_T, rotation_exp
from toolsight.instruments.bundled import bundled_instrument
from toolsight.pose.acceptance import VerifiedAcceptance, reported_confidence
from toolsight.pose.pipeline import instances_from_labelled_masks
from toolsight.pose.residual_error import ResidualDiscount, expected_error_mm
from toolsight.pose.types import PoseResult, PoseStatus, PoseView
from toolsight.render.base import Renderer

K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])


def _view(cam_id: int, weight: float = 1.0) -> PoseView:
    cam = Camera(K, 640, 480, np.eye(4))
    return PoseView(cam_id, cam, np.zeros((480, 640), dtype=bool), weight=weight)


def _at_depth(z: float) -> np.ndarray:
    return make_T(np.eye(3), np.array([0.0, 0.0, z]))


def test_expected_error_is_the_weighted_rms_of_residual_times_depth_over_focal() -> None:
    views = [_view(0), _view(1), _view(2, weight=0.5)]
    T = {0: _at_depth(500.0), 1: _at_depth(1000.0), 2: _at_depth(500.0)}
    # 1 px at 500 mm / 500 px = 1 mm; 1 px at 1000 mm = 2 mm; 4 px at 500 mm = 4 mm (weight 0.5)
    e = expected_error_mm({0: 1.0, 1: 1.0, 2: 4.0}, T, views)
    assert e == pytest.approx(math.sqrt((1.0 + 4.0 + 0.5 * 16.0) / 2.5))
    # a view without a residual or behind its camera does not count; none left: nan
    assert expected_error_mm({0: 1.0, 1: math.nan}, T, views) == pytest.approx(1.0)
    assert math.isnan(expected_error_mm({0: 1.0}, {0: _at_depth(-5.0)}, views))
    assert math.isnan(expected_error_mm({}, T, views))


def test_the_factor_lowers_the_confidence_above_the_free_error_and_keeps_ok_above_m() -> None:
    discount = ResidualDiscount(free_mm=1.0, scale_mm=0.5)
    acc = VerifiedAcceptance(residual=discount)
    assert discount.factor(0.9) == 1.0 and discount.factor(math.nan) == 1.0
    assert discount.factor(1.5) == pytest.approx(math.exp(-1.0))
    cs = [reported_confidence(0.95, e, acc) for e in (0.5, 1.0, 1.5, 2.0, 4.0)]
    assert cs[0] == cs[1] == 0.95 and all(a > b for a, b in zip(cs[1:], cs[2:], strict=False))
    assert all(c >= acc.min_confidence for c in cs)  # an ok pose stays ok
    assert reported_confidence(0.4, 2.0, acc) == pytest.approx(0.4 * math.exp(-2.0))
    with pytest.raises(ValueError, match="scale_mm"):
        ResidualDiscount(scale_mm=0.0)
    with pytest.raises(ValueError, match="free_mm"):
        ResidualDiscount(free_mm=-1.0)


def _shifted(fs: FrameSet, cam_id: int, t_mm: np.ndarray) -> FrameSet:
    """`fs` with camera `cam_id`'s written extrinsics moved by `t_mm` in its own frame (the
    images stay those of the true camera)."""
    views = []
    for v in fs.views:
        cam = v.camera
        if v.cam_id == cam_id:
            cam = replace(cam, T_cam_from_world=make_T(np.eye(3), t_mm) @ cam.T_cam_from_world)
        views.append(View(v.cam_id, cam, v.rgb, v.depth, v.timestamp_us, v.image_ref))
    return FrameSet(views)


def test_a_camera_written_millimetres_off_lowers_the_confidence(
    renderer: Renderer, plane_scene: PlaneScene
) -> None:
    scalpel = bundled_instrument("scalpel")
    T = make_T(rotation_exp(np.array([0.0, 0.0, 0.4])), np.array([10.0, -5.0, 0.0]))
    fs, masks = plane_scene(renderer, scalpel, T, 1)
    est = Estimator([scalpel], renderer, detect=False)

    def pose_of(frameset: FrameSet) -> PoseResult:
        inst = instances_from_labelled_masks(
            frameset, {scalpel.obj_id: masks}, {scalpel.obj_id: scalpel.diameter}
        )
        (p,) = est.estimate(frameset, inst).poses
        return p

    exact = pose_of(fs)
    # camera 2 written 5 mm off: the fused pose fits it by ~3.6 px, the others by < 0.3 px
    off = pose_of(_shifted(fs, 2, np.array([4.0, -3.0, 0.0])))
    assert exact.status == PoseStatus.OK and off.status == PoseStatus.OK
    assert exact.expected_error_mm < VerifiedAcceptance().residual.free_mm
    assert exact.confidence == exact.verification["image_confidence"]
    assert off.expected_error_mm > exact.expected_error_mm + 0.5
    assert off.confidence < exact.confidence - 0.1
