"""Contour diagnostics (toolsight.pose.contour_diagnostics): used vs dropped contour points.

Scene: a 150 x 30 x 10 mm bar 500 mm in front of camera 0 (320 x 240, f = 300 px) and seen from
the side by camera 1; in camera 0 a plate between camera and bar hides one long edge of the bar.
"""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np
import pytest
import trimesh

from tests.conftest import renderer_with
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at, make_T, rotation_exp
from toolsight.instruments import ModelInfo
from toolsight.pose.contour import ContourRefineConfig, refine_contour
from toolsight.pose.contour_diagnostics import contour_diagnostics
from toolsight.pose.contour_views import prepare_observed
from toolsight.pose.types import PoseView
from toolsight.render import Renderer, RenderItem

W, H, F = 320, 240, 300.0
K = np.array([[F, 0.0, W / 2 - 0.5], [0.0, F, H / 2 - 0.5], [0.0, 0.0, 1.0]])
BAR = trimesh.creation.box((150.0, 30.0, 10.0))
PLATE = trimesh.creation.box((300.0, 60.0, 4.0))
T_BAR = make_T(rotation_exp(np.array([0.2, -0.1, 0.3])), [0.0, 0.0, 500.0])
# the plate covers the bar's +y half (its +y long edge) in camera 0, 100 mm in front of it
T_PLATE = make_T(T_BAR[:3, :3], T_BAR[:3, :3] @ np.array([0.0, 30.0 + 2.0, 0.0]) * 0.8)
T_PLATE[:3, 3] += 0.8 * T_BAR[:3, 3]


def _cams() -> list[Camera]:
    side = look_at(np.array([400.0, 0.0, 300.0]), T_BAR[:3, 3], np.array([0.0, -1.0, 0.0]))
    return [Camera(K, W, H, np.eye(4)), Camera(K, W, H, inverse(side))]


@pytest.fixture(scope="module")
def renderer() -> Iterator[Renderer]:
    with renderer_with({"bar": BAR, "plate": PLATE}) as r:
        yield r


def _info() -> ModelInfo:
    lo, hi = BAR.bounds
    return ModelInfo(float(np.linalg.norm(hi - lo)), tuple(lo), tuple(hi - lo))


def _views(renderer: Renderer) -> tuple[list[PoseView], np.ndarray]:
    """Views with the bar's modal mask; the plate occludes it in camera 0 only. Also returns
    the plate's mask in camera 0."""
    views = []
    occ = np.zeros((H, W), bool)
    for i, cam in enumerate(_cams()):
        items = [RenderItem("bar", cam.T_cam_from_world @ T_BAR, 1)]
        if i == 0:
            items.append(RenderItem("plate", cam.T_cam_from_world @ T_PLATE, 2))
        out = renderer.render(items, cam, rgb=False)
        if i == 0:
            occ = out.instance == 2
        views.append(PoseView(i, cam, out.instance == 1))
    return views, occ


def _near(mask: np.ndarray, uv: np.ndarray, px: float) -> np.ndarray:
    """Whether each point (N, 2) lies within `px` of the boundary of `mask`."""
    edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    dist = cv2.distanceTransform(1 - edge, cv2.DIST_L2, 3)
    pix = np.clip(np.rint(uv).astype(int), 0, [W - 1, H - 1])
    return dist[pix[:, 1], pix[:, 0]] <= px


def test_occluder_edge_points_are_dropped_outline_points_used(renderer: Renderer) -> None:
    views, occ = _views(renderer)
    full = renderer.render([RenderItem("bar", T_BAR, 1)], _cams()[0], rgb=False).mask
    assert occ.any() and views[0].mask.sum() < 0.6 * full.sum()  # the plate hides the bar
    diag = contour_diagnostics(renderer, "bar", _info(), views, T_BAR)
    d0, d1 = diag[0], diag[1]
    cfg = ContourRefineConfig()
    for v in views:  # every observed point is classified exactly once
        assert diag[v.cam_id].n_observed == prepare_observed(v, cfg).uv.shape[0]
    # camera 0: the occluder cuts the bar's +y edge: those points are dropped and lie on the
    # plate's outline
    assert d0.dropped_uv.shape[0] >= 20
    assert np.mean(_near(occ, d0.dropped_uv, 2.0)) >= 0.95
    # camera 1 sees the whole bar: nothing dropped, the outline is used
    assert d1.dropped_uv.shape[0] <= 3
    assert d1.used_uv.shape[0] >= 0.9 * d1.n_observed
    # at the true pose the used points are on the rendered outline (sub-pixel residual)
    assert np.mean(_near(full, d0.used_uv, 1.5)) >= 0.98
    assert d0.residual_px < 0.5 and d1.residual_px < 0.5
    assert d0.model_uv.shape[0] > 50


def test_filter_off_drops_nothing(renderer: Renderer) -> None:
    views, _ = _views(renderer)
    diag = contour_diagnostics(
        renderer, "bar", _info(), views, T_BAR, ContourRefineConfig(occlusion_filter=False)
    )
    assert all(d.dropped_uv.shape[0] == 0 for d in diag.values())
    assert diag[0].used_uv.shape[0] + diag[0].outlier_uv.shape[0] > 0


def test_matches_the_refinement_at_its_final_pose(renderer: Renderer) -> None:
    views, _ = _views(renderer)
    T0 = T_BAR.copy()
    T0[:3, :3] = rotation_exp(np.array([0.0, 0.03, 0.02])) @ T0[:3, :3]
    T0[:3, 3] += [2.0, -1.5, 3.0]
    ref = refine_contour(renderer, "bar", _info(), views, T0)
    diag = contour_diagnostics(renderer, "bar", _info(), views, ref.T_world_from_obj)
    for c, s in ref.views.items():
        n = diag[c].dropped_uv.shape[0]
        assert abs(n - s.n_dropped) <= max(2, 0.1 * s.n_dropped), (c, n, s.n_dropped)
        assert abs(diag[c].used_uv.shape[0] - s.n_points) <= max(3, 0.1 * s.n_points)
        if ref.stop_reason != "tolerance":  # same render -> the very same dropped points
            assert np.allclose(np.sort(diag[c].dropped_uv, 0), np.sort(s.dropped_uv, 0))


def test_bad_input_names_the_argument(renderer: Renderer) -> None:
    views, _ = _views(renderer)
    with pytest.raises(ValueError, match="T_world_from_obj"):
        contour_diagnostics(renderer, "bar", _info(), views, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="mesh_key"):
        contour_diagnostics(renderer, "nope", _info(), views, T_BAR)
