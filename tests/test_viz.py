"""Overlays (toolsight.viz): outlines, coarse pose, masklets, boxes, contour points, files."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from tests.conftest import renderer_with
from toolsight.data.frameset import FrameSet, View
from toolsight.detection.types import Instance3D, Masklet
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import make_T, rotation_exp
from toolsight.instruments import ModelInfo
from toolsight.pose.contour_diagnostics import ContourViewDiagnostics
from toolsight.pose.types import PoseResult, PoseStatus
from toolsight.render import Renderer, RenderItem
from toolsight.viz import (
    COARSE_COLOUR,
    DROPPED_COLOUR,
    USED_COLOUR,
    OverlayInstance,
    draw_view_overlay,
    encode_png,
    sample_overlays,
    tile_images,
    write_sample_overlays,
)

W, H, F = 320, 240, 300.0
K = np.array([[F, 0.0, W / 2 - 0.5], [0.0, F, H / 2 - 0.5], [0.0, 0.0, 1.0]])
CAM = Camera(K, W, H, np.eye(4))
BOX = trimesh.creation.box((120.0, 40.0, 20.0))
T = make_T(rotation_exp(np.array([0.3, 0.2, 0.4])), [0.0, 0.0, 450.0])
COLOUR = (10, 200, 30)
BG = (60, 60, 60)


@pytest.fixture(scope="module")
def renderer() -> Iterator[Renderer]:
    with renderer_with({"box": BOX}) as r:
        yield r


def _view(cam: Camera = CAM) -> View:
    return View(0, cam, np.full((cam.height, cam.width, 3), BG, np.uint8))


def _outline_pixels(renderer: Renderer, T_co: np.ndarray, cam: Camera = CAM) -> np.ndarray:
    """(N, 2) x, y of the rendered silhouette's outer boundary pixels."""
    m = renderer.render([RenderItem("box", T_co, 1)], cam, rgb=False).mask
    cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return np.vstack([c.reshape(-1, 2) for c in cs])


def _is(img: np.ndarray, pix: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    return np.all(img[pix[:, 1], pix[:, 0]] == np.array(colour, np.uint8), axis=1)


def test_final_outline_is_drawn_at_the_projected_outline(renderer: Renderer) -> None:
    img = draw_view_overlay(
        _view(), renderer, [OverlayInstance("", COLOUR, "box", T)], axis_mm=0.0, legend=False
    )
    pix = _outline_pixels(renderer, T)
    assert pix.shape[0] > 100
    assert np.mean(_is(img, pix, COLOUR)) >= 0.97
    # away from the outline the image is untouched
    far = np.ones((H, W), np.uint8)
    far[pix[:, 1], pix[:, 0]] = 0
    far_mask = cv2.distanceTransform(far, cv2.DIST_L2, 3) > 4
    assert np.all(img[far_mask] == np.array(BG, np.uint8))


def test_axes_and_coarse_outline(renderer: Renderer) -> None:
    T_coarse = T.copy()
    T_coarse[:3, 3] += [25.0, 0.0, 0.0]  # ~17 px to the right
    inst = OverlayInstance("box", COLOUR, "box", T, T_cam_from_obj_coarse=T_coarse)
    img = draw_view_overlay(_view(), renderer, [inst], axis_mm=40.0, legend=False)
    coarse_pix = _outline_pixels(renderer, T_coarse)
    final = np.zeros((H, W), np.uint8)
    p = _outline_pixels(renderer, T)
    final[p[:, 1], p[:, 0]] = 1
    apart = cv2.dilate(final, np.ones((7, 7), np.uint8))[coarse_pix[:, 1], coarse_pix[:, 0]] == 0
    assert apart.sum() > 50
    assert np.mean(_is(img, coarse_pix[apart], COARSE_COLOUR)) >= 0.95
    # without the coarse layer those pixels keep the background
    plain = draw_view_overlay(_view(), renderer, [inst], axis_mm=40.0, coarse=False, legend=False)
    assert np.mean(_is(plain, coarse_pix[apart], BG)) >= 0.95
    # the x axis runs from the projected origin towards the projected +x tip in red
    X = np.array([[0.0, 0.0, 0.0], [40.0, 0.0, 0.0]]) @ T[:3, :3].T + T[:3, 3]
    uv = CAM.project_cam(X)
    mid = np.rint(uv.mean(axis=0)).astype(int)
    r, g, b = (int(v) for v in plain[mid[1], mid[0]])
    assert r > 150 and g < 90 and b < 90


def test_masklet_box_label_and_contour_points(renderer: Renderer) -> None:
    mask = np.zeros((H, W), bool)
    mask[50:90, 40:120] = True
    used = np.array([[40.0, 60.0], [40.0, 70.0], [119.0, 80.0]])
    dropped = np.array([[200.0, 200.0], [250.0, 30.0]])
    e = np.zeros((0, 2))
    diag = ContourViewDiagnostics(0, used, dropped, e, e, e, 0.1)
    inst = OverlayInstance("thing 0.87 ok", COLOUR, mask=mask, contour=diag)
    img = draw_view_overlay(_view(), renderer, [inst], legend=False)
    # box edges in the instance colour, the interior tinted towards it
    top = np.array([[x, 50] for x in range(45, 115)])
    assert np.all(_is(img, top, COLOUR) | _is(img, top, USED_COLOUR))
    inner = img[60:80, 60:100].reshape(-1, 3).astype(int)
    assert np.all(inner[:, 1] > BG[1] + 40) and np.all(inner[:, 0] < BG[0])
    assert np.all(img[95:100, 200:220] == np.array(BG, np.uint8))  # outside: untouched
    # a label above the box: text pixels of the instance colour
    band = img[35:50, 40:160].reshape(-1, 3).astype(int)
    assert np.any(np.abs(band - np.array(COLOUR)).sum(axis=1) < 60)
    # used points are dots, dropped points x marks centred on them
    assert np.all(_is(img, used.astype(int), USED_COLOUR))
    assert np.all(_is(img, dropped.astype(int), DROPPED_COLOUR))
    corner = (dropped + [2, 2]).astype(int)
    assert np.all(_is(img, corner, DROPPED_COLOUR))
    off = draw_view_overlay(_view(), renderer, [inst], contour_points=False, legend=False)
    assert not np.any(_is(off, dropped.astype(int), DROPPED_COLOUR))


def test_distorted_view_is_drawn_on_the_ideal_image(renderer: Renderer) -> None:
    cam = Camera(K, W, H, np.eye(4), np.array([-0.35, 0.1, 0.0, 0.0, 0.0]))
    img = draw_view_overlay(
        _view(cam), renderer, [OverlayInstance("b", COLOUR, "box", T)], axis_mm=0.0, legend=False
    )
    pix = _outline_pixels(renderer, T, cam.undistorted())
    assert np.mean(_is(img, pix, COLOUR)) >= 0.97
    # a masklet on the distorted image grid is resampled to the ideal image: its box matches
    # the ideal render's box
    T_off = T.copy()
    T_off[:3, 3] += [-110.0, -75.0, 0.0]  # towards the corner, where distortion is strong
    ideal = renderer.render([RenderItem("box", T_off, 1)], cam.undistorted(), rgb=False).mask
    yy, xx = np.mgrid[0:H, 0:W]
    src = cam.undistort_points(np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float64))
    src = np.rint(src).astype(int)
    inside = (src[:, 0] >= 0) & (src[:, 0] < W) & (src[:, 1] >= 0) & (src[:, 1] < H)
    distorted = np.zeros(H * W, bool)
    distorted[inside] = ideal[src[inside, 1], src[inside, 0]]
    distorted = distorted.reshape(H, W)
    ys, xs = np.nonzero(ideal)
    ys_d, xs_d = np.nonzero(distorted)
    assert abs(int(xs_d.min()) - int(xs.min())) + abs(int(ys_d.min()) - int(ys.min())) > 4
    boxed = draw_view_overlay(
        _view(cam), renderer, [OverlayInstance("", COLOUR, mask=distorted)], legend=False
    )
    x0, y0 = int(xs.min()), int(ys.min())
    box = np.argwhere(np.all(boxed == np.array(COLOUR, np.uint8), axis=2))
    assert abs(int(box[:, 1].min()) - x0) <= 1 and abs(int(box[:, 0].min()) - y0) <= 1


def test_bad_mask_shape_names_the_instance(renderer: Renderer) -> None:
    with pytest.raises(ValueError, match="inst-x.*mask"):
        draw_view_overlay(
            _view(), renderer, [OverlayInstance("inst-x", COLOUR, mask=np.ones((3, 3), bool))]
        )


def test_sample_overlays_and_files(renderer: Renderer, tmp_path: Path) -> None:
    mask = renderer.render([RenderItem("box", T, 1)], CAM, rgb=False).mask
    inst = Instance3D(7, T[:3, 3].copy(), 0.9, {0: Masklet.from_mask(0, mask, 0.9)})
    inst.masklets[0].class_scores[7] = 0.66
    T_coarse = T.copy()
    T_coarse[:3, 3] += [20.0, 0.0, 0.0]
    pose = PoseResult(7, T, {0: T}, 0.5, 0.9, 0.1, {0: 0.2}, 1, PoseStatus.OK)
    pose.T_world_from_obj_coarse = T_coarse
    lo, hi = BOX.bounds
    infos = {7: ModelInfo(float(np.linalg.norm(hi - lo)), tuple(lo), tuple(hi - lo))}
    fs = FrameSet([_view()])
    out = sample_overlays(fs, renderer, [pose], [inst], {7: "box"}, infos, {7: "brick"})
    img = out[0]
    assert img.shape == (H, W, 3)
    # contour diagnostics at the true pose: the whole outline is "used"
    pix = _outline_pixels(renderer, T)
    hit = _is(img, pix, USED_COLOUR) | _is(img, pix, (255, 80, 80))  # PALETTE[0]
    assert np.mean(hit) >= 0.9
    assert np.any(_is(img, _outline_pixels(renderer, T_coarse), COARSE_COLOUR))
    paths = write_sample_overlays(tmp_path, "sample_000_001", out)
    assert [p.name for p in paths] == ["sample_000_001.png", "sample_000_001_cam0.png"]
    back = cv2.cvtColor(cv2.imread(str(paths[1])), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, img)
    assert encode_png(img) == paths[1].read_bytes()
    with pytest.raises(ValueError, match="rgb"):
        encode_png(img[..., 0])
    # a rejected pose draws its masklet but no outline
    pose.status = PoseStatus.REJECTED
    rej = sample_overlays(fs, renderer, [pose], [inst], {7: "box"}, infos)[0]
    assert not np.any(_is(rej, pix, USED_COLOUR))


def test_tile_images_pads_to_the_largest() -> None:
    a = np.full((10, 20, 3), 1, np.uint8)
    b = np.full((12, 8, 3), 2, np.uint8)
    m = tile_images([a, b, a], cols=2)
    assert m.shape == (24, 40, 3)
    assert m[0, 0, 0] == 1 and m[0, 20, 0] == 2 and m[0, 30, 0] == 0 and m[12, 0, 0] == 1
    with pytest.raises(ValueError, match="images"):
        tile_images([])
