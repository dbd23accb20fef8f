from __future__ import annotations

import numpy as np
import pytest

from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at

K = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.05, 0.001, -0.0015, -0.01])


def _camera(dist: np.ndarray | None = None) -> Camera:
    T_world_from_cam = look_at(np.array([800.0, -300.0, 900.0]), np.zeros(3), np.array([0, 0, 1.0]))
    return Camera(K, 640, 480, inverse(T_world_from_cam), DIST if dist is None else dist)


def _points_in_view(cam: Camera, rng: np.random.Generator, n: int = 200) -> np.ndarray:
    X_cam = np.column_stack(
        [rng.uniform(-250, 250, n), rng.uniform(-180, 180, n), rng.uniform(900, 1400, n)]
    )
    return X_cam @ cam.T_world_from_cam[:3, :3].T + cam.T_world_from_cam[:3, 3]


@pytest.mark.parametrize("dist", [np.zeros(0), DIST])
def test_project_backproject_round_trip(dist: np.ndarray) -> None:
    cam = _camera(dist)
    X_world = _points_in_view(cam, np.random.default_rng(1))
    uv, z = cam.project(X_world)
    X_cam = cam.backproject(uv, z)
    X_back = X_cam @ cam.T_world_from_cam[:3, :3].T + cam.T_world_from_cam[:3, 3]
    np.testing.assert_allclose(X_back, X_world, atol=1e-6)


def test_undistort_points_inverts_distortion() -> None:
    cam = _camera()
    X_world = _points_in_view(cam, np.random.default_rng(2))
    uv_dist, _ = cam.project(X_world)
    uv_ideal, _ = cam.undistorted().project(X_world)
    assert np.abs(uv_dist - uv_ideal).max() > 1.0  # the distortion is not negligible
    np.testing.assert_allclose(cam.undistort_points(uv_dist), uv_ideal, atol=1e-6)


def test_undistort_image_moves_a_dot_to_its_ideal_pixel() -> None:
    cam = _camera()
    X_world = _points_in_view(cam, np.random.default_rng(3), n=50)
    uv_dist, _ = cam.project(X_world)
    uv_ideal, _ = cam.undistorted().project(X_world)
    ok = np.all((uv_dist > 20) & (uv_dist < [620, 460]), axis=1) & np.all(
        (uv_ideal > 20) & (uv_ideal < [620, 460]), axis=1
    )
    i = int(np.flatnonzero(ok)[0])
    img = np.zeros((480, 640), np.float32)
    u, v = np.round(uv_dist[i]).astype(int)
    img[v - 2 : v + 3, u - 2 : u + 3] = 1.0
    und = cam.undistort_image(img)
    vv, uu = np.nonzero(und > 0.5)
    centre = np.array([uu.mean(), vv.mean()])
    expected = cam.undistort_points(np.array([[u, v]], float))[0]
    assert np.linalg.norm(centre - expected) < 1.0


def test_rays_pass_through_the_points() -> None:
    cam = _camera()
    X_world = _points_in_view(cam, np.random.default_rng(4))
    uv, _ = cam.project(X_world)
    o, d = cam.rays_world(uv)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    v = X_world - o
    off_ray = v - np.sum(v * d, axis=1, keepdims=True) * d
    assert np.abs(off_ray).max() < 1e-6


def test_crop_camera_matches_image_window() -> None:
    cam = _camera(np.zeros(0))
    X_world = _points_in_view(cam, np.random.default_rng(5))
    uv, _ = cam.project(X_world)
    crop = cam.crop(100.0, 50.0, 200, 150)
    uv_crop, _ = crop.project(X_world)
    np.testing.assert_allclose(uv_crop, uv - [100.0, 50.0], atol=1e-9)
    # a scaled crop: pixel edges scale, pixel centres follow
    crop2 = cam.crop(100.0, 50.0, 400, 300, scale=2.0)
    uv2, _ = crop2.project(X_world)
    np.testing.assert_allclose(uv2 + 0.5, (uv + 0.5 - [100.0, 50.0]) * 2.0, atol=1e-9)


def test_invalid_camera_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="K must have shape"):
        Camera(np.eye(2), 10, 10)
    with pytest.raises(ValueError, match="dist"):
        Camera(K, 640, 480, dist=np.zeros(3))
    with pytest.raises(ValueError, match="T_cam_from_world"):
        Camera(K, 640, 480, np.eye(3))
    with pytest.raises(ValueError, match="image size"):
        Camera(K, 0, 480)
