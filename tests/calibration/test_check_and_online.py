"""Calibration check and online calibration on rendered masks: a camera bumped by 1 degree
mid-recording is flagged at once and corrected within a few frame sets; a clean rig flags
nothing; the flagged camera's weight drops in the fusion."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from tests.calibration._placed import nudged, random_placement, seen_views
from tests.conftest import renderer_with
from toolsight.calibration.check import (
    CalibrationCheckConfig,
    check_cameras,
    flagged_cameras,
    refuse_with_weights,
)
from toolsight.calibration.corrections import correction_errors
from toolsight.calibration.online import RigCalibration
from toolsight.calibration.self_calibration import CalibrationTarget
from toolsight.data.synth.rig import make_rig_camera
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import make_T, rotation_exp
from toolsight.instruments.bundled import bundled_instrument
from toolsight.pose.contour import refine_contour
from toolsight.pose.types import PoseResult, PoseStatus, PoseView
from toolsight.render.base import Renderer

NAMES = ("drill", "forceps", "retractor")
INSTRUMENTS = {k + 1: bundled_instrument(n) for k, n in enumerate(NAMES)}
KEYS = {k: n for k, n in zip(INSTRUMENTS, NAMES, strict=True)}


@pytest.fixture(scope="module")
def renderer() -> Iterator[Renderer]:
    with renderer_with({KEYS[o]: ins.render_mesh for o, ins in INSTRUMENTS.items()}) as r:
        yield r


def _bumped(cam: Camera, deg: float) -> Camera:
    """The camera turned by `deg` about an axis in its image plane (a knock on the mount)."""
    R = rotation_exp(np.radians(deg) * np.array([0.6, 0.8, 0.0]))
    return Camera(cam.K, cam.width, cam.height, make_T(R, np.zeros(3)) @ cam.T_cam_from_world)


def _frame_set(
    renderer: Renderer,
    rng: np.random.Generator,
    true: dict[int, Camera],
    used: dict[int, Camera],
    k: int,
) -> tuple[list[PoseResult], list[list[PoseView]]]:
    """Instruments at random places, masks rendered in the true cameras, fused (contour
    refinement over all views) in the cameras as the rig currently believes them."""
    poses, views = [], []
    for obj_id, ins in INSTRUMENTS.items():
        T_wo = random_placement(rng)
        vs = seen_views(renderer, KEYS[obj_id], T_wo, true, used)
        if not vs:
            continue
        ref = refine_contour(renderer, KEYS[obj_id], ins.info, vs, nudged(rng, T_wo))
        T_cam = {c: used[c].T_cam_from_world @ ref.T_world_from_obj for c in used}
        poses.append(
            PoseResult(
                obj_id,
                ref.T_world_from_obj,
                T_cam,
                0.0,
                0.0,
                0.0,
                ref.residual_px,
                len(vs),
                PoseStatus.OK,
            )
        )
        views.append(vs)
    return poses, views


def _targets(
    k: int, poses: list[PoseResult], views: list[list[PoseView]], written: dict[int, Camera]
) -> list[CalibrationTarget]:
    out = []
    for p, vs in zip(poses, views, strict=True):
        wv = [PoseView(v.cam_id, written[v.cam_id], v.mask) for v in vs]
        out.append(
            CalibrationTarget(
                k, p.obj_id, KEYS[p.obj_id], INSTRUMENTS[p.obj_id].info, p.T_world_from_obj, wv
            )
        )
    return out


@pytest.mark.slow
def test_a_bumped_camera_is_flagged_then_corrected(renderer: Renderer) -> None:
    rng = np.random.default_rng(11)
    written = {c: make_rig_camera(c, 640, 480, None) for c in range(5)}
    rig = RigCalibration(list(written))
    flags: list[list[int]] = []
    errors: list[float] = []
    bump_at = 3
    for k in range(9):
        true = dict(written)
        if k >= bump_at:
            true[2] = _bumped(written[2], 1.0)
        used = {c: rig.corrected_camera(cam, c) for c, cam in written.items()}
        poses, views = _frame_set(renderer, rng, true, used, k)
        checks = check_cameras(poses, list(written))
        flags.append(flagged_cameras(checks))
        rig.add(renderer, _targets(k, poses, views, written), checks)
        corrected = {c: rig.corrected_camera(cam, c).T_cam_from_world for c, cam in written.items()}
        # gauge-free: the instruments fix the cameras relative to each other only
        errs = correction_errors(
            {c: cam.T_cam_from_world for c, cam in true.items()}, corrected, np.zeros(3)
        )
        errors.append(errs[2][0])
    assert flags[:bump_at] == [[]] * bump_at  # a good rig flags nothing
    assert flags[bump_at] == [2]  # the bump is flagged in the first frame set after it
    assert rig.resets >= 1
    # corrected within a few frame sets: camera 2 within 0.05 deg of where it now is (relative
    # to the others), and the check is quiet again
    # frame sets without instruments change nothing
    before = {c: E.copy() for c, E in rig.E.items()}
    for _ in range(3):
        assert rig.add(renderer, [], None) is None
    assert all(np.array_equal(rig.E[c], before[c]) for c in before)
    assert errors[bump_at] > 0.7  # 1 deg, less its share of the common motion
    assert errors[-1] < 0.05, errors
    assert flags[-1] == [], flags


def test_the_flagged_camera_weighs_less_in_the_fusion(renderer: Renderer) -> None:
    rng = np.random.default_rng(12)
    written = {c: make_rig_camera(c, 640, 480, None) for c in range(5)}
    true = dict(written)
    true[2] = _bumped(written[2], 1.0)
    poses, views = _frame_set(renderer, rng, true, written, 0)
    checks = check_cameras(poses, list(written))
    assert flagged_cameras(checks) == [2]
    again = refuse_with_weights(
        renderer, poses, views, INSTRUMENTS, KEYS, {2: CalibrationCheckConfig().weight}
    )
    # the other cameras fit the re-fused poses better, camera 2 (wrong) worse
    for p, q in zip(poses, again, strict=True):
        others = [c for c in p.contour_residual_px if c != 2]
        assert np.median([q.contour_residual_px[c] for c in others]) < np.median(
            [p.contour_residual_px[c] for c in others]
        )
        if 2 in p.contour_residual_px:
            assert q.contour_residual_px[2] > p.contour_residual_px[2]


def test_a_one_camera_rig_is_left_unchanged(renderer: Renderer) -> None:
    rng = np.random.default_rng(13)
    cam = {0: make_rig_camera(0, 640, 480, None)}
    rig = RigCalibration([0])
    for k in range(4):
        poses, views = _frame_set(renderer, rng, cam, cam, k)
        rig.add(renderer, _targets(k, poses, views, cam), check_cameras(poses, [0]))
    assert np.array_equal(rig.E[0], np.eye(4))
    assert rig.result is not None and rig.result.warnings
