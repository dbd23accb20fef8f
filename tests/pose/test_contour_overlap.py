"""`mask_overlap`: the undistorted fast path (counts in the crop's window) gives exactly the
figures of mapping every rendered pixel into the image."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from toolsight.geometry.camera import Camera
from toolsight.pose.contour_views import (
    ModelView,
    ObservedView,
    _mask_overlap_mapped,
    mask_overlap,
)


def _views(left: int, top: int, seed: int) -> tuple[ObservedView, ModelView]:
    rng = np.random.default_rng(seed)
    W, H = 64, 48
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    cam = Camera(K, W, H, np.eye(4))
    obs = np.zeros((H, W), bool)
    obs[10:40, 5:50] = rng.random((30, 45)) < 0.7
    crop = np.zeros((32, 32), bool)
    crop[4:28, 3:30] = rng.random((24, 27)) < 0.6
    ov = ObservedView(
        0, cam, K, np.eye(4), np.zeros((0, 2)), np.zeros((0, 2)), obs, int(obs.sum()), None
    )
    e3 = np.zeros((0, 3))
    mv = ModelView(e3, np.zeros((0, 2)), crop, (left, top), 8.0, e3, e3, e3)
    return ov, mv


@pytest.mark.parametrize(("left", "top"), [(0, 0), (10, 5), (40, 30), (60, 44), (70, 50)])
def test_fast_overlap_equals_mapped(left: int, top: int) -> None:
    for seed in range(3):
        ov, mv = _views(left, top, seed)
        assert not ov.camera.has_distortion
        grown = cv2.dilate(mv.crop_mask.view(np.uint8), np.ones((3, 3), np.uint8))
        want = _mask_overlap_mapped(ov, mv, grown.view(bool))
        assert mask_overlap(ov, mv) == want
