"""The services' rig calibration state (services/common/rig_store.py, rig_calibration.py):

- persisted between frame sets (JSON in the model store, masks as RLE) it gives the same
  corrections as `RigCalibration` kept in memory, and recovers a camera's calibration error;
- frame sets without instruments leave it unchanged (no drift), reset forgets it;
- concurrent updates of one rig (several processes) are serialised: none is lost.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.common.rig_calibration import (
    add_frame_set,
    calibration_info,
    corrected_cameras,
    corrections,
)
from services.common.rig_store import RigStore, UnknownRigError
from tests.calibration.test_check_and_online import (
    INSTRUMENTS,
    KEYS,
    _bumped,
    _frame_set,
    _targets,
)
from tests.conftest import renderer_with
from toolsight.calibration.check import check_cameras
from toolsight.calibration.corrections import correction_errors
from toolsight.calibration.online import RigCalibration
from toolsight.calibration.self_calibration import CalibrationTarget
from toolsight.calibration.targets import calibration_targets
from toolsight.data.synth.rig import make_rig_camera
from toolsight.geometry.camera import Camera
from toolsight.render.base import Renderer


@pytest.fixture(scope="module")
def renderer() -> Iterator[Renderer]:
    meshes = {KEYS[o]: ins.render_mesh for o, ins in INSTRUMENTS.items()}
    meshes |= {
        ins.render_key: ins.render_mesh for ins in INSTRUMENTS.values()
    }  # stored targets' keys
    with renderer_with(meshes) as r:
        yield r


def _camera_dict(c: int, cam: Camera) -> dict[str, Any]:
    return {
        "cam_id": c,
        "width": cam.width,
        "height": cam.height,
        "K": cam.K.tolist(),
        "dist": cam.dist.tolist(),
        "T_cam_from_world": cam.T_cam_from_world.tolist(),
    }


@pytest.mark.slow
def test_persisted_state_matches_in_memory_and_recovers_the_error(
    renderer: Renderer, tmp_path: Path
) -> None:
    written = {c: make_rig_camera(c, 640, 480, None) for c in range(5)}
    true = dict(written)
    true[2] = _bumped(written[2], 0.4)  # camera 2's written extrinsics are off by 0.4 deg
    store = RigStore(tmp_path)
    rig_id = store.create("or-1", [_camera_dict(c, cam) for c, cam in written.items()])["id"]
    memory = RigCalibration(list(written))
    ids = {o: f"ins_{o:016x}" for o in INSTRUMENTS}
    rng_a, rng_b = np.random.default_rng(21), np.random.default_rng(21)
    for k in range(5):
        # in memory
        used = {c: memory.corrected_camera(cam, c) for c, cam in written.items()}
        poses, views = _frame_set(renderer, rng_a, true, used, k)
        memory.add(renderer, _targets(k, poses, views, written), check_cameras(poses, [*written]))
        # through the store: the cameras the gateway would hand out, then one update
        rec = store.get(rig_id)
        used_b = corrected_cameras(rec)
        for c in written:
            assert np.allclose(used_b[c].T_cam_from_world, used[c].T_cam_from_world, atol=1e-9)
        poses_b, views_b = _frame_set(renderer, rng_b, true, used_b, k)
        checks = check_cameras(poses_b, [*written])

        def targets(
            j: int, cams: dict[int, Camera], poses_b: Any = poses_b, views_b: Any = views_b
        ) -> list[CalibrationTarget]:
            wv = [[type(v)(v.cam_id, cams[v.cam_id], v.mask) for v in vs] for vs in views_b]
            keys = {o: ins.render_key for o, ins in INSTRUMENTS.items()}
            return calibration_targets(j, poses_b, wv, INSTRUMENTS, keys)

        def change(rec: dict[str, Any], targets: Any = targets, checks: Any = checks) -> Any:
            return add_frame_set(rec, renderer, INSTRUMENTS, ids, targets, checks)[0]

        store.update(rig_id, change)
    rec = store.get(rig_id)
    E = corrections(rec)
    for c in written:
        assert np.allclose(E[c], memory.E[c], atol=1e-6), c
    errs = correction_errors(
        {c: cam.T_cam_from_world for c, cam in true.items()},
        {c: cam.T_cam_from_world for c, cam in corrected_cameras(rec).items()},
        np.zeros(3),
    )
    assert errs[2][0] < 0.1, errs  # 0.4 deg written error, corrected
    info = calibration_info(rec)
    assert info["revision"] == 5 and info["frame_sets"] == 5 and info["solves"] == 3
    cam2 = next(c for c in info["cameras"] if c["cam_id"] == 2)
    assert cam2["status"] == "corrected" and cam2["correction_deg"] > 0.25
    assert cam2["residual_px"] is not None

    # a frame set with no instrument: nothing changes but the count
    def empty(rec: dict[str, Any]) -> Any:
        new, updated, why = add_frame_set(rec, renderer, INSTRUMENTS, ids, lambda j, c: [], {})
        assert not updated and "no instrument" in why
        return new

    store.update(rig_id, empty)
    after = store.get(rig_id)
    assert all(np.array_equal(corrections(after)[c], E[c]) for c in E)
    assert calibration_info(after)["frame_sets"] == 6

    reset = store.reset(rig_id)
    assert all(np.array_equal(m, np.eye(4)) for m in corrections(reset).values())
    info = calibration_info(reset)
    assert info["frame_sets"] == 0 and info["window"] == 0 and info["revision"] == 7
    store.delete(rig_id)
    with pytest.raises(UnknownRigError):
        store.get(rig_id)


def _bump(root: str, rig_id: str, n: int) -> None:
    store = RigStore(root)

    def change(rec: dict[str, Any]) -> dict[str, Any]:
        cal = rec["calibration"]
        cal["frame_sets"] = int(cal["frame_sets"]) + 1  # read-modify-write of one field
        return rec

    for _ in range(n):
        store.update(rig_id, change)


@pytest.mark.slow
def test_concurrent_updates_of_one_rig_are_not_lost(tmp_path: Path) -> None:
    store = RigStore(tmp_path)
    cam = make_rig_camera(0, 64, 48, None)
    rig_id = store.create("", [_camera_dict(0, cam)])["id"]
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_bump, args=(str(tmp_path), rig_id, 25)) for _ in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    rec = store.get(rig_id)
    assert rec["calibration"]["frame_sets"] == 100
    assert rec["revision"] == 100


def test_rig_ids_are_checked(tmp_path: Path) -> None:
    store = RigStore(tmp_path)
    for bad in ("../x", "rig_123", "rig_" + "g" * 16, ""):
        with pytest.raises(UnknownRigError):
            store.get(bad)
    with pytest.raises(UnknownRigError):
        store.reset("rig_" + "0" * 16)
