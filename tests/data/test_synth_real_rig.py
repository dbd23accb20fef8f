"""Real-rig mode of the generator: written extrinsics off by the injected error while the ground
truth stays in the true camera frames, a registered model that differs from the imaged one,
per-camera capture offsets with moving instruments, motion blur."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.data._configs import small_config
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import SynthConfig, generate_dataset
from toolsight.data.synth.real_rig import (
    RealRig,
    extrinsic_error,
    interpolate_pose,
    read_real_rig,
    registered_model,
)
from toolsight.geometry.se3 import inverse, make_T, rotation_exp, rotation_log
from toolsight.instruments.bundled import bundled_instrument

SMALL = small_config(
    (320, 240),
    frames=2,
    seed=5,
    cameras=(0, 2, 4),
    instruments=("drill", "forceps"),
    instruments_per_frame=(2, 2),
    air_prob=1.0,
)


def _world_poses(ds: BopMultiViewDataset, T_true: dict[int, np.ndarray] | None) -> dict:
    """(frame, obj_id) -> cam_id -> T_world_from_obj from GT, through the true cameras (when
    `T_true` maps cam_id -> T_written_from_true) or the written ones."""
    out: dict[tuple[int, int], dict[int, np.ndarray]] = {}
    for s in ds.multiview_samples():
        for cam_id, (scene_id, im_id) in s.images.items():
            T_cw = ds.camera(scene_id, im_id).T_cam_from_world
            if T_true is not None:
                T_cw = inverse(T_true[cam_id]) @ T_cw
            for g in ds.gt(scene_id, im_id):
                out.setdefault((s.index, g.obj_id), {})[cam_id] = inverse(T_cw) @ g.T_cam_from_obj
    return out


def _spread_mm(poses: dict[int, np.ndarray]) -> float:
    t = np.array([T[:3, 3] for T in poses.values()])
    return float(np.max(np.linalg.norm(t - t.mean(axis=0), axis=1)))


@pytest.fixture(scope="module")
def synced(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Real rig without time offsets (so the views see the same poses)."""
    root = tmp_path_factory.mktemp("rr") / "synced"
    generate_dataset(
        root, SynthConfig(**SMALL, time_jitter_us=0, real_rig=RealRig(sync_offset_us=0))
    )
    return root


def test_written_extrinsics_carry_the_injected_error(synced: Path) -> None:
    ds = BopMultiViewDataset(synced)
    injected = read_real_rig(synced)
    assert injected is not None and sorted(injected[0]) == [0, 2, 4]
    for D in injected[0].values():
        assert np.degrees(np.linalg.norm(rotation_log(D[:3, :3]))) == pytest.approx(0.15, abs=1e-6)
        assert np.linalg.norm(D[:3, 3]) == pytest.approx(1.5, abs=1e-6)
    true_world = _world_poses(ds, injected[0])
    written_world = _world_poses(ds, None)
    for key, per_cam in true_world.items():
        if len(per_cam) < 2:
            continue
        # GT is in the true camera frames: through the true cameras the views agree exactly
        assert _spread_mm(per_cam) < 1e-3
        # through the written calibration they disagree by millimetres
        assert _spread_mm(written_world[key]) > 0.5


def test_registered_model_differs_from_the_imaged_one() -> None:
    inst = bundled_instrument("forceps")
    rr = RealRig(model_scale=0.005, surface_mm=0.4, missing_tip_mm=2.0)
    reg = registered_model(inst, 5, rr)
    v, w = inst.vertices, reg.vertices
    axis = int(np.argmax(inst.info.size_xyz))
    other = [a for a in range(3) if a != axis]
    # scale plus a bounded smooth deviation, except where the tip was cut
    dev = np.linalg.norm((w - 1.005 * v)[:, other], axis=1)
    assert dev.max() <= 0.4 + 1e-9 and dev.mean() > 0.05
    assert reg.info.size_xyz[axis] == pytest.approx(1.005 * inst.info.size_xyz[axis] - 2.0, abs=0.5)
    assert reg.obj_id == inst.obj_id and reg.mesh_hash != inst.mesh_hash
    same = registered_model(inst, 5, rr)
    assert np.array_equal(same.vertices, w)  # deterministic per seed


def test_time_offsets_give_views_slightly_different_poses(tmp_path: Path) -> None:
    root = tmp_path / "offsets"
    generate_dataset(root, SynthConfig(**SMALL, real_rig=RealRig(exposure_us=4000)))
    ds = BopMultiViewDataset(root)
    samples = ds.multiview_samples(tol_us=8000)
    assert len(samples) == 2 and all(len(s) == 3 for s in samples)  # still one group per frame
    injected = read_real_rig(root)
    assert injected is not None
    spreads = [_spread_mm(p) for p in _world_poses(ds, injected[0]).values() if len(p) > 1]
    assert max(spreads) > 0.02  # held instruments move between the views' capture times
    assert max(spreads) < 5.0  # ... by a fraction of a frame's motion


def test_extrinsic_error_is_fixed_per_recording_and_camera() -> None:
    rr = RealRig()
    a, b = extrinsic_error(1, 0, 2, rr), extrinsic_error(1, 0, 2, rr)
    assert np.array_equal(a, b)
    assert not np.allclose(a, extrinsic_error(1, 1, 2, rr))


def test_interpolate_pose_end_points() -> None:
    Ta = make_T(rotation_exp(np.array([0.1, 0.0, 0.2])), np.array([1.0, 2.0, 3.0]))
    Tb = make_T(rotation_exp(np.array([0.0, 0.3, 0.2])), np.array([4.0, 2.0, 0.0]))
    assert np.allclose(interpolate_pose(Ta, Tb, 0.0), Ta)
    assert np.allclose(interpolate_pose(Ta, Tb, 1.0), Tb)


def test_bad_real_rig_settings_name_the_field() -> None:
    with pytest.raises(ValueError, match="sync_offset_us"):
        SynthConfig(real_rig=RealRig(sync_offset_us=6000), time_jitter_us=2500)
    with pytest.raises(ValueError, match="extrinsic_deg"):
        RealRig(extrinsic_deg=-1.0)
