"""Parts of the synthetic benchmark: rig geometry, sensor models, scene meshes and placement."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from toolsight.data.synth import scene as sc
from toolsight.data.synth.rig import MVPSP_RIG, camera_elevation_deg, make_rig_camera
from toolsight.data.synth.sensor import (
    DepthNoise,
    HardEffects,
    RgbNoise,
    apply_depth_sensor,
    apply_rgb_sensor,
    motion_blur_kernel,
    smooth_field,
)
from toolsight.geometry.se3 import make_T, transform_points


def test_nominal_rig() -> None:
    assert len(MVPSP_RIG) == 5
    cams = [make_rig_camera(c, 640, 480, None) for c in range(5)]
    for c, cam in enumerate(cams):
        d = np.linalg.norm(cam.center_world)
        assert 800.0 <= d <= 1500.0
        assert 600.0 <= cam.K[0, 0] <= 650.0
        assert not cam.has_distortion
        uv, z = cam.project(np.zeros((1, 3)))
        assert z[0] > 0 and np.allclose(uv[0], [cam.K[0, 2], cam.K[1, 2]], atol=1e-6)
        el = camera_elevation_deg(cam)
        assert (30.0 <= el <= 60.0) if c < 4 else el > 70.0
        # image "up" points roughly to world +z for the side cameras (no upside-down views)
        if c < 4:
            up_world = cam.T_world_from_cam[:3, :3] @ np.array([0.0, -1.0, 0.0])
            assert up_world[2] > 0.5
    x = [cam.center_world for cam in cams]
    assert x[0][0] < 0 < x[3][0]  # left, right
    assert x[1][1] > 0 and x[2][1] > 0 and x[1][0] < x[2][0]  # opposite the surgeon (-y)


def test_rig_jitter_and_scaling() -> None:
    nominal = make_rig_camera(1, 640, 480, None)
    a = make_rig_camera(1, 640, 480, np.random.default_rng(0))
    b = make_rig_camera(1, 640, 480, np.random.default_rng(0))
    assert np.array_equal(a.T_cam_from_world, b.T_cam_from_world)
    shift = np.linalg.norm(a.center_world - nominal.center_world)
    assert 1.0 < shift < 120.0  # a few cm
    half = make_rig_camera(1, 320, 240, None)
    assert half.K[0, 0] == pytest.approx(nominal.K[0, 0] / 2)
    dist = make_rig_camera(0, 640, 480, np.random.default_rng(1), distortion=1.0)
    assert dist.has_distortion and abs(dist.dist[0]) < 0.2
    with pytest.raises(ValueError, match="cam_id"):
        make_rig_camera(5, 640, 480, None)


def test_depth_noise_grows_with_distance() -> None:
    rng = np.random.default_rng(0)
    noise = DepthNoise(dropout=0.0, edge_dropout=0.0, metal_dropout=0.0)
    no_metal = np.zeros((200, 200), bool)
    stds = []
    for z in (1000.0, 2000.0):
        d = np.full((200, 200), z, np.float32)
        out = apply_depth_sensor(d, no_metal, rng, noise)
        assert (out > 0).all()
        stds.append(float((out - z).std()))
    assert stds[0] == pytest.approx(1.0, rel=0.1)  # 1 mm at 1 m
    assert stds[1] / stds[0] == pytest.approx(4.0, rel=0.15)  # quadratic in z


def test_depth_dropouts() -> None:
    rng = np.random.default_rng(1)
    d = np.full((240, 320), 1000.0, np.float32)
    d[:, 160:] = 1300.0  # a depth edge at column 160
    d[:20] = 0.0  # nothing rendered
    d[20:40] = 5000.0  # beyond the range
    metal = np.zeros_like(d, dtype=bool)
    metal[100:200, 20:120] = True
    out = apply_depth_sensor(d, metal, rng, DepthNoise())
    assert (out[:40] == 0).all()
    edge = out[40:, 159:161]
    assert (edge == 0).mean() > 0.4
    flat = out[40:100, 20:140]
    assert (flat == 0).mean() < 0.02
    normal_metal_loss = (out[metal] == 0).mean()
    assert 0.04 < normal_metal_loss < 0.15
    hard = apply_depth_sensor(d, metal, np.random.default_rng(1), DepthNoise(), HardEffects())
    assert (hard[metal] == 0).mean() > normal_metal_loss + 0.2  # clustered holes on metal
    # multipath: metal reads farther (several mm), elsewhere unbiased
    bias = float(np.median(hard[metal][hard[metal] > 0]) - 1000.0)
    assert 2.0 < bias < 12.0
    assert abs(float(np.median(out[40:100, 20:140][flat > 0])) - 1000.0) < 0.5


def test_rgb_sensor() -> None:
    rgb = np.full((120, 160, 3), 128, np.uint8)
    out = apply_rgb_sensor(rgb, np.random.default_rng(0), RgbNoise())
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert 0.5 < float(out[40:80, 60:100].astype(float).std()) < 8.0
    again = apply_rgb_sensor(rgb, np.random.default_rng(0), RgbNoise())
    assert np.array_equal(out, again)
    always_dark = HardEffects(dark_prob=1.0, bright_prob=0.0, motion_blur_prob=0.0)
    dark = apply_rgb_sensor(rgb, np.random.default_rng(0), RgbNoise(), always_dark)
    assert dark.mean() < 0.55 * 128
    always_bright = HardEffects(dark_prob=0.0, bright_prob=1.0)
    bright = apply_rgb_sensor(rgb, np.random.default_rng(0), RgbNoise(), always_bright)
    assert bright.mean() > 1.4 * 128
    with pytest.raises(ValueError, match="rgb"):
        apply_rgb_sensor(rgb[..., 0], np.random.default_rng(0), RgbNoise())


def test_motion_blur_kernel_and_field() -> None:
    k = motion_blur_kernel(9.0, 0.0)
    assert k.sum() == pytest.approx(1.0, abs=1e-5)
    assert k[k.shape[0] // 2].sum() > 0.9  # horizontal line
    f = smooth_field(np.random.default_rng(0), 60, 80, 8.0)
    assert f.shape == (60, 80)
    assert abs(np.corrcoef(f[:, :-1].ravel(), f[:, 1:].ravel())[0, 1]) > 0.8  # smooth


def test_drape_flat_at_site_and_hanging() -> None:
    rng = np.random.default_rng(0)
    surf = sc.sample_drape_surface(rng, fold_mm=10.0)
    h_site = surf.height(rng.uniform(-150, 150, (200, 2)))
    h_edge = surf.height(np.array([[800.0, 0.0], [-800.0, 300.0], [0.0, 480.0]]))
    assert np.ptp(h_site) < 4.0
    assert np.all(h_site >= 0) and np.all(h_edge >= 0)
    tex = sc.cloth_texture(rng, sc.DRAPE_COLORS[0], 128, 96)
    mesh = sc.drape_mesh(surf, tex, step_mm=50.0)
    lo, hi = mesh.bounds
    assert lo[0] < -900 and hi[0] > 900 and lo[2] < -300  # covers and hangs over the table
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)


@pytest.mark.parametrize("make", [sc.gauze_mesh, sc.sponge_mesh, sc.tube_mesh, sc.clamp_mesh])
def test_distractor_meshes(make: object) -> None:
    mesh = make(np.random.default_rng(3))  # type: ignore[operator]
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 10
    assert mesh.visual.kind == "vertex"
    assert 10.0 < float(np.ptp(mesh.vertices, axis=0).max()) < 450.0


def test_glove_and_pole() -> None:
    glove = sc.glove_mesh(sc.GLOVE_COLORS[0], np.random.default_rng(0))
    ext = np.ptp(glove.vertices, axis=0)
    assert 150.0 < ext[0] < 450.0  # hand + forearm
    pole = sc.pole_mesh(30.0, 1500.0, (40, 40, 40))
    assert np.ptp(pole.vertices[:, 2]) == pytest.approx(1500.0)
    assert np.ptp(pole.vertices[:, 0]) < 40.0


def test_lying_and_air_poses_touch_or_clear_the_drape() -> None:
    rng = np.random.default_rng(0)
    box = trimesh.creation.box(extents=[200.0, 20.0, 10.0])
    shape = sc.rest_shape(box)
    assert abs(shape.long_axis[0]) > 0.99
    surf = sc.sample_drape_surface(rng)
    for _ in range(10):
        yaw = rng.uniform(0, 2 * np.pi)
        R = sc.lying_rotation(shape, rng, yaw)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        assert abs((R @ shape.long_axis)[2]) < 0.26  # long axis roughly horizontal
        xy = rng.uniform(-100, 100, 2)
        z = sc.settle_height(shape, R, xy, surf)
        pts = transform_points(make_T(R, np.array([xy[0], xy[1], z])), np.asarray(box.vertices))
        gap = pts[:, 2] - surf.height(pts[:, :2])
        assert gap.min() == pytest.approx(0.0, abs=1e-6)  # lowest point touches the drape
        Ra = sc.air_rotation(shape, rng, yaw, (10.0, 55.0))
        tilt = np.degrees(np.arcsin(-(Ra @ shape.long_axis)[2]))
        assert 9.9 <= tilt <= 55.1
        za = sc.settle_height(shape, Ra, xy, surf, 50.0)
        pa = transform_points(make_T(Ra, np.array([xy[0], xy[1], za])), np.asarray(box.vertices))
        assert (pa[:, 2] - surf.height(pa[:, :2])).min() == pytest.approx(50.0, abs=1e-6)


def test_instrument_selection_by_name_or_id() -> None:
    from toolsight.data.synth.dataset import _select_instruments

    reg, others = _select_instruments((2, "drill"), hard=False)
    assert [i.obj_id for i in reg] == [1, 2]
    assert [i.name for i in reg] == ["drill", "screwdriver"]
    assert len(others) == 6  # factories of the unregistered bundled instruments
    with pytest.raises(ValueError, match="twice"):
        _select_instruments(("drill", 1), hard=False)
    with pytest.raises(ValueError, match="unknown"):
        _select_instruments((99,), hard=False)
