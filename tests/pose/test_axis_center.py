"""Axis-line centre of a thin instrument from two partially occluded masks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from toolsight.data.frameset import FrameSet, View
from toolsight.detection.types import Masklet
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at, make_T, rotation_exp
from toolsight.pose.axis_center import AxisCenterConfig, axis_line, axis_line_center
from toolsight.pose.coarse import _triangulate_mask_centroids
from toolsight.pose.pipeline import triangulate_center
from toolsight.pose.types import PoseView

LENGTH, RADIUS = 150.0, 3.0  # mm: a scalpel-like rod along the object x axis


def _rod_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) mm surface points of the rod, centroid at the origin."""
    s = rng.uniform(-LENGTH / 2, LENGTH / 2, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    return np.stack([s, RADIUS * np.cos(phi), RADIUS * np.sin(phi)], axis=1)


def _camera(az_deg: float, el_deg: float) -> Camera:
    K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    az, el = np.radians(az_deg), np.radians(el_deg)
    eye = 800.0 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Camera(K, 640, 480, inverse(look_at(eye, np.zeros(3), np.array([0, 0, 1.0]))))


def _mask(cam: Camera, T: np.ndarray, pts: np.ndarray, hidden: tuple[float, float]) -> np.ndarray:
    """(H, W) bool mask of the rod points outside the hidden interval of object x (mm)."""
    return _mask_depth(cam, T, pts, hidden)[0]


def _mask_depth(
    cam: Camera, T: np.ndarray, pts: np.ndarray, hidden: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """((H, W) bool mask, (H, W) float32 depth mm, 0 = none) of the rod points outside the
    hidden interval of object x (mm); nearest point per pixel."""
    keep = (pts[:, 0] < hidden[0]) | (pts[:, 0] > hidden[1])
    Xw = pts[keep] @ T[:3, :3].T + T[:3, 3]
    uv, z = cam.project(Xw)
    ij = np.round(uv).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < cam.width) & (ij[:, 1] >= 0) & (ij[:, 1] < cam.height)
    depth = np.full((cam.height, cam.width), np.inf)
    np.minimum.at(depth, (ij[ok, 1], ij[ok, 0]), z[ok])
    hit = np.isfinite(depth)
    m = cv2.dilate(hit.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return m, np.where(hit, depth, 0.0).astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_axis_center_beats_bbox_and_centroid_rays_when_half_occluded(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pts = _rod_points(40000, rng)
    axis = rng.normal(size=3)
    T = make_T(
        rotation_exp((0.6 + 0.2 * seed) * axis / np.linalg.norm(axis)), rng.uniform(-20, 20, 3)
    )
    cams = [_camera(10.0, 40.0), _camera(85.0, 55.0)]
    # each view loses a different ~45 % of the rod (visib_fract ~ 0.55)
    hidden = [(-10.0, 80.0), (-80.0, 5.0)]
    masks = [_mask(c, T, pts, h) for c, h in zip(cams, hidden, strict=True)]
    views = [PoseView(i, c, m) for i, (c, m) in enumerate(zip(cams, masks, strict=True))]
    truth = T[:3, 3]  # the rod's centroid
    fs = FrameSet([View(i, c, np.zeros((480, 640, 3), np.uint8)) for i, c in enumerate(cams)])
    bbox_c, _ = triangulate_center(
        [Masklet.from_mask(i, m) for i, m in enumerate(masks)], fs, LENGTH
    )
    centroid_c = _triangulate_mask_centroids(views, bbox_c, use_depth=False)
    assert centroid_c is not None
    model = _rod_points(2000, np.random.default_rng(9))
    got = axis_line_center(views, model, centroid_c)
    assert got is not None
    err_bbox = np.linalg.norm(bbox_c - truth)
    err_centroid = np.linalg.norm(centroid_c - truth)
    err_axis = np.linalg.norm(got - truth)
    assert err_axis < 4.0, (err_axis, err_bbox, err_centroid)
    assert min(err_bbox, err_centroid) > 3 * err_axis, (err_axis, err_bbox, err_centroid)
    # the 3D axis line itself: through the centroid, along the rod
    line = axis_line(views, truth)
    assert line is not None
    p0, a, lo, hi = line
    assert np.linalg.norm(p0 - truth) < 1.5
    assert abs(a @ T[:3, 0]) > np.cos(np.radians(1.0))
    # the two views together see the whole rod
    assert hi - lo > 0.9 * LENGTH


def test_depth_line_when_the_axis_lies_in_the_epipolar_plane() -> None:
    """Both mask-axis planes are the epipolar plane: no line from the masks; the pooled
    masked depth of the two half-occluded views still gives the centre."""
    rng = np.random.default_rng(4)
    pts = _rod_points(60000, rng)
    cams = [_camera(10.0, 40.0), _camera(85.0, 55.0)]
    c1, c2 = (c.center_world for c in cams)
    x = (c1 - c2) / np.linalg.norm(c1 - c2)  # the rod axis, in the plane of c1, c2, origin
    y = np.cross(np.cross(c1, c2), x)
    y /= np.linalg.norm(y)
    T = make_T(np.stack([x, y, np.cross(x, y)], axis=1), np.zeros(3))
    hidden = [(-10.0, 80.0), (-80.0, 5.0)]
    md = [_mask_depth(c, T, pts, h) for c, h in zip(cams, hidden, strict=True)]
    views = [PoseView(i, c, m, None, d) for i, (c, (m, d)) in enumerate(zip(cams, md, strict=True))]
    centroid_c = _triangulate_mask_centroids(views, np.zeros(3), use_depth=True)
    assert centroid_c is not None
    model = _rod_points(2000, np.random.default_rng(9))
    assert axis_line(views, centroid_c) is None  # degenerate planes
    assert axis_line_center(views, model, centroid_c, use_depth=False) is None  # declined
    got = axis_line_center(views, model, centroid_c)  # default: the masked depth
    assert got is not None
    err_axis = np.linalg.norm(got)
    err_centroid = np.linalg.norm(centroid_c)
    # the depth points lie on the visible surface, up to RADIUS in front of the axis
    assert err_axis < RADIUS + 3.0, (err_axis, err_centroid)
    assert err_centroid > 3 * err_axis, (err_axis, err_centroid)
    # without depth in the views the depth line is not available
    bare = [PoseView(v.cam_id, v.camera, v.mask) for v in views]
    assert axis_line_center(bare, model, centroid_c, use_depth=True) is None


def test_axis_center_declines_compact_objects_and_parallel_planes() -> None:
    rng = np.random.default_rng(3)
    cams = [_camera(10.0, 40.0), _camera(85.0, 55.0)]
    T = make_T(np.eye(3), np.zeros(3))
    rod = _rod_points(20000, rng)
    views = [PoseView(i, c, _mask(c, T, rod, (1e9, 1e9))) for i, c in enumerate(cams)]
    blob = rng.normal(size=(2000, 3)) * 20.0  # not elongated: no estimate
    assert axis_line_center(views, blob, np.zeros(3)) is None
    # one view only: no line
    assert axis_line(views[:1], np.zeros(3)) is None
    # the same camera twice: the planes coincide
    assert axis_line([views[0], PoseView(1, cams[0], views[0].mask)], np.zeros(3)) is None
    # a mask that is not elongated
    round_mask = np.zeros((480, 640), bool)
    round_mask[200:260, 300:360] = True
    assert axis_line([views[0], PoseView(1, cams[1], round_mask)], np.zeros(3)) is None
    with pytest.raises(ValueError, match="min_plane_angle_deg"):
        AxisCenterConfig(min_plane_angle_deg=-1.0)
