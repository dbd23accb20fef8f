"""Self-calibration on rendered masks: injected extrinsic errors recovered, a camera that sees
little left alone, bad input leaves the calibration unchanged."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from tests.calibration._placed import nudged, random_placement, seen_views
from tests.conftest import renderer_with
from toolsight.calibration.corrections import angle_deg, correction_errors
from toolsight.calibration.self_calibration import (
    CalibrationTarget,
    SelfCalibrationConfig,
    self_calibrate,
)
from toolsight.data.synth.rig import make_rig_camera
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import make_T, rotation_exp
from toolsight.instruments.bundled import bundled_instrument
from toolsight.render.base import Renderer

NAMES = ("drill", "screwdriver", "forceps", "retractor")


@pytest.fixture(scope="module")
def renderer() -> Iterator[Renderer]:
    with renderer_with({name: bundled_instrument(name).render_mesh for name in NAMES}) as r:
        yield r


def _true_cameras() -> dict[int, Camera]:
    return {c: make_rig_camera(c, 640, 480, None) for c in range(5)}


def _injected(rng: np.random.Generator, deg: float, mm: float) -> dict[int, np.ndarray]:
    out = {}
    for c in range(5):
        axis = rng.normal(size=3)
        direction = rng.normal(size=3)
        out[c] = make_T(
            rotation_exp(np.radians(deg) * axis / np.linalg.norm(axis)),
            mm * direction / np.linalg.norm(direction),
        )
    return out


def _scene(
    renderer: Renderer,
    rng: np.random.Generator,
    written: dict[int, Camera],
    true: dict[int, Camera],
    n_sets: int,
    pose_noise: bool = True,
) -> list[CalibrationTarget]:
    """Instruments spread over the site, masks rendered in the true cameras, views carrying
    the written cameras, initial poses off by ~1 mm / 0.3 deg (as a pose stage gives)."""
    targets = []
    for k in range(n_sets):
        for j, name in enumerate(NAMES):
            ins = bundled_instrument(name)
            T_wo = random_placement(rng)
            views = seen_views(renderer, name, T_wo, true, written)
            T0 = nudged(rng, T_wo) if pose_noise else T_wo
            targets.append(CalibrationTarget(k, j + 1, name, ins.info, T0, views))
    return targets


def test_injected_extrinsic_errors_are_recovered(renderer: Renderer) -> None:
    rng = np.random.default_rng(3)
    true = _true_cameras()
    D = _injected(rng, 0.15, 1.5)
    written = {
        c: Camera(cam.K, cam.width, cam.height, D[c] @ cam.T_cam_from_world)
        for c, cam in true.items()
    }
    targets = _scene(renderer, rng, written, true, n_sets=5)
    # exact models: the rig's scale is observable here, so it is not held fixed
    res = self_calibrate(renderer, targets, list(true), SelfCalibrationConfig(keep_scale=False))
    assert not res.warnings
    corrected = {c: res.corrected_camera(written[c], c).T_cam_from_world for c in true}
    errs = correction_errors({c: true[c].T_cam_from_world for c in true}, corrected, np.zeros(3))
    before = correction_errors(
        {c: true[c].T_cam_from_world for c in true},
        {c: written[c].T_cam_from_world for c in true},
        np.zeros(3),
    )
    for c, (deg, mm) in errs.items():
        assert deg <= 0.05 and mm <= 0.5, (c, deg, mm, before[c])
    for cal in res.cameras.values():
        assert cal.status == "corrected"
        assert cal.residual_px_after < cal.residual_px_before


def _written(true: dict[int, Camera], D: dict[int, np.ndarray]) -> dict[int, Camera]:
    return {
        c: Camera(cam.K, cam.width, cam.height, D[c] @ cam.T_cam_from_world)
        for c, cam in true.items()
    }


def test_a_camera_that_sees_little_is_left_alone(renderer: Renderer) -> None:
    rng = np.random.default_rng(4)
    true = _true_cameras()
    written = _written(true, _injected(rng, 0.15, 1.5))
    targets = _scene(renderer, rng, written, true, n_sets=1)
    # camera 4 sees one instrument once
    first = next(k for k, t in enumerate(targets) if any(v.cam_id == 4 for v in t.views))
    for k, t in enumerate(targets):
        if k != first:
            t.views = [v for v in t.views if v.cam_id != 4]
    res = self_calibrate(renderer, targets, list(true))
    assert res.cameras[4].status == "insufficient"
    assert np.array_equal(res.cameras[4].E, np.eye(4))
    assert all(res.cameras[c].status == "corrected" for c in range(4))


def test_bad_input_leaves_the_calibration_unchanged(renderer: Renderer) -> None:
    rng = np.random.default_rng(5)
    true = _true_cameras()
    empty = self_calibrate(renderer, [], list(true))
    assert empty.warnings and all(np.array_equal(c.E, np.eye(4)) for c in empty.cameras.values())
    # one camera: every target has one view, nothing relates the cameras
    one = {0: true[0]}
    targets = _scene(renderer, rng, one, one, n_sets=1)
    res = self_calibrate(renderer, targets, [0])
    assert res.warnings and np.array_equal(res.cameras[0].E, np.eye(4))
    with pytest.raises(ValueError, match="not in cameras"):
        self_calibrate(renderer, _scene(renderer, rng, true, true, n_sets=1), [0, 1])


def test_corrections_beyond_the_bound_warn(renderer: Renderer) -> None:
    rng = np.random.default_rng(6)
    true = _true_cameras()
    written = _written(true, _injected(rng, 0.15, 1.5))
    targets = _scene(renderer, rng, written, true, n_sets=1)
    res = self_calibrate(renderer, targets, list(true), SelfCalibrationConfig(bound_deg=0.01))
    assert any("exceeds the bound" in w for w in res.warnings)


def test_a_reference_camera_keeps_its_calibration(renderer: Renderer) -> None:
    rng = np.random.default_rng(7)
    true = _true_cameras()
    D = _injected(rng, 0.15, 1.5)
    D[0] = np.eye(4)  # the reference camera's written calibration is right
    written = _written(true, D)
    targets = _scene(renderer, rng, written, true, n_sets=2)
    cfg = SelfCalibrationConfig(gauge=0, keep_scale=False)
    res = self_calibrate(renderer, targets, list(true), cfg)
    assert res.cameras[0].status == "reference"
    assert np.array_equal(res.cameras[0].E, np.eye(4))
    # in the reference camera's gauge the corrections are absolute
    for c in range(1, 5):
        err = res.corrected_camera(written[c], c).T_cam_from_world @ np.linalg.inv(
            true[c].T_cam_from_world
        )
        before = written[c].T_cam_from_world @ np.linalg.inv(true[c].T_cam_from_world)
        assert angle_deg(err) < angle_deg(before)
    with pytest.raises(ValueError, match="gauge camera"):
        self_calibrate(renderer, targets, list(true), SelfCalibrationConfig(gauge=9))
