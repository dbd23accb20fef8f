"""Synthetic benchmark generator: determinism, BOP read-back, multi-view grouping and ground-truth
self-consistency (poses, amodal / modal masks), hard mode."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from tests.data._configs import small_config
from tests.data._synth_stats import instrument_stats
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import SynthConfig, generate_dataset
from toolsight.data.synth.config import HELD_OUT_SEEDS, TUNING_SEEDS
from toolsight.geometry.se3 import inverse, transform_points

# three registered instruments (the other bundled ones become distractors): fewer PLYs to write
SMALL = small_config(
    (320, 240),
    frames=2,
    seed=3,
    instruments=("drill", "screwdriver", "forceps"),
    instruments_per_frame=(3, 3),
)


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def normal_ds(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    root = tmp_path_factory.mktemp("synth") / "ds"
    calls: list[tuple[int, int]] = []
    summary = generate_dataset(
        root, SynthConfig(**SMALL), progress=lambda d, t: calls.append((d, t))
    )
    assert calls[-1] == (10, 10) and len(calls) == 10
    return root, summary


@pytest.fixture(scope="module")
def hard_ds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth_hard") / "ds"
    cfg = {
        **SMALL,
        "hard": True,
        "instruments": ("drill", "forceps"),
        "instruments_per_frame": (2, 2),
    }
    generate_dataset(root, SynthConfig(**cfg))
    return root


def test_summary_and_models(normal_ds: tuple[Path, object]) -> None:
    root, summary = normal_ds
    assert summary.n_images == 10  # type: ignore[attr-defined]
    assert summary.instruments == ((1, "drill"), (2, "screwdriver"), (4, "forceps"))  # type: ignore[attr-defined]
    ds = BopMultiViewDataset(root)
    info = ds.models_info()
    assert sorted(info) == [1, 2, 4]  # only registered instruments are models
    assert info[2].symmetries_continuous  # the screwdriver is a surface of revolution
    for obj_id in info:
        assert ds.model_path(obj_id).is_file()
    # the texture written beside each PLY is the one its header names
    header = ds.model_path(1).read_bytes()[:2000].decode("ascii", "replace")
    assert "comment TextureFile obj_000001.png" in header
    assert (root / "models" / "obj_000001.png").is_file()
    assert sum(len(ds.gt(s, i)) for s in ds.scene_ids() for i in ds.image_ids(s)) == (
        summary.n_instances  # type: ignore[attr-defined]
    )


TINY = dict(
    recordings=1, frames=1, width=160, height=120, instruments=("awl",), drape_texture_px=256
)


@pytest.mark.slow
def test_deterministic_and_seeded(tmp_path: Path) -> None:
    # hard mode draws the most random numbers (exposure, motion blur, depth blobs, grip colours)
    cfg = SynthConfig(
        **{**TINY, "frames": 2, "recordings": 2},
        seed=11,
        hard=True,
        cameras=(0, 4),
    )
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    generate_dataset(a, cfg)
    generate_dataset(b, cfg)
    da, db = _tree_digest(a), _tree_digest(b)
    assert len(da) > 20
    assert da == db
    other = SynthConfig(**TINY, seed=12, hard=True, cameras=(4,))
    generate_dataset(c, other)
    name = "test/000004/rgb/000000.png"
    assert (a / name).read_bytes() != (c / name).read_bytes()


def test_multiview_grouping(normal_ds: tuple[Path, object]) -> None:
    ds = BopMultiViewDataset(normal_ds[0])
    assert ds.scene_ids() == [0, 1, 2, 3, 4]  # recording 0, cameras 0..4
    samples = ds.multiview_samples()
    assert len(samples) == 2
    for k, s in enumerate(samples):
        assert s.cam_ids == [0, 1, 2, 3, 4]
        assert all(im_id == k for _, im_id in s.images.values())
        times = [ds.image_info(sid, im).time_us for sid, im in s.images.values()]
        assert all(t is not None for t in times)
        assert max(times) - min(times) < 3000  # type: ignore[type-var,operator]
    fs = ds.load_frameset(samples[0])
    assert fs.has_depth and len(fs.views) == 5
    assert len(ds.multiview_samples(cams=[1, 2])) == 2


def test_rig_geometry(normal_ds: tuple[Path, object]) -> None:
    ds = BopMultiViewDataset(normal_ds[0])
    centres = {}
    for sid in ds.scene_ids():
        cam = ds.camera(sid, 0)
        c = cam.center_world
        centres[sid] = c
        assert 800.0 <= np.linalg.norm(c) <= 1500.0
        assert 300.0 <= cam.K[0, 0] <= 325.0  # fx ~ 600-650 at 640 px, here 320 px
        # the site (world origin) is seen near the image centre
        uv, z = cam.project(np.zeros((1, 3)))
        assert z[0] > 0
        assert np.all(np.abs(uv[0] - [160, 120]) < 60)
    assert centres[0][0] < -500 and centres[3][0] > 500  # left / right
    assert centres[1][1] > 500 and centres[2][1] > 500  # opposite the surgeon (-y side)
    assert centres[1][0] < centres[2][0]
    elev = {s: np.degrees(np.arctan2(c[2], np.hypot(c[0], c[1]))) for s, c in centres.items()}
    assert all(30.0 <= elev[s] <= 60.0 for s in (0, 1, 2, 3))
    assert elev[4] > 65.0  # ceiling


def _model_vertices(ds: BopMultiViewDataset, obj_id: int) -> np.ndarray:
    mesh = trimesh.load(ds.model_path(obj_id), force="mesh", process=False)
    return np.asarray(mesh.vertices, dtype=np.float64)


def test_gt_self_consistency(normal_ds: tuple[Path, object]) -> None:
    ds = BopMultiViewDataset(normal_ds[0])
    verts = {o: _model_vertices(ds, o) for o in ds.models_info()}
    kernel = np.ones((3, 3), np.uint8)
    world: dict[tuple[int, int], list[np.ndarray]] = {}
    n_checked = 0
    for sid in ds.scene_ids():
        for im in ds.image_ids(sid):
            cam = ds.camera(sid, im)
            gts = ds.gt(sid, im)
            ids = [g.obj_id for g in gts]
            assert len(ids) == len(set(ids)), "one instance per obj_id and image"
            for g in gts:
                amodal = ds.load_mask(sid, im, g.gt_idx, visible=False)
                modal = ds.load_mask(sid, im, g.gt_idx, visible=True)
                assert amodal is not None and modal is not None
                assert amodal.any()
                assert not (modal & ~amodal).any(), "modal mask must lie inside the amodal one"
                assert g.info is not None and 0.0 <= g.info.visib_fract <= 1.0
                assert g.info.px_count_all == int(amodal.sum())
                # model vertices projected with the GT pose fall inside the amodal mask
                X = transform_points(g.T_cam_from_obj, verts[g.obj_id])
                uv = np.rint(cam.project_cam(X)).astype(int)
                inside = (
                    (X[:, 2] > 0)
                    & (uv[:, 0] >= 0)
                    & (uv[:, 0] < cam.width)
                    & (uv[:, 1] >= 0)
                    & (uv[:, 1] < cam.height)
                )
                if inside.sum() < 20:
                    continue
                dil = cv2.dilate(amodal.astype(np.uint8), kernel).astype(bool)
                hit = dil[uv[inside, 1], uv[inside, 0]]
                assert hit.mean() >= 0.99, (sid, im, g.obj_id, hit.mean())
                n_checked += 1
                T_wo = inverse(cam.T_cam_from_world) @ g.T_cam_from_obj
                world.setdefault((im, g.obj_id), []).append(T_wo)
    assert n_checked >= 10
    # every camera's GT maps to the same world pose (< 0.01 mm on the model points)
    for (_, obj_id), Ts in world.items():
        ref = transform_points(Ts[0], verts[obj_id])
        for T in Ts[1:]:
            assert np.abs(transform_points(T, verts[obj_id]) - ref).max() < 0.01
    # objects move a little between frames: a few mm, not metres
    for obj_id in {o for _, o in world}:
        if (0, obj_id) in world and (1, obj_id) in world:
            d = np.linalg.norm(world[(0, obj_id)][0][:3, 3] - world[(1, obj_id)][0][:3, 3])
            assert d < 30.0


def test_visibility_and_depth(normal_ds: tuple[Path, object]) -> None:
    ds = BopMultiViewDataset(normal_ds[0])
    visib = []
    for sid in ds.scene_ids():
        for im in ds.image_ids(sid):
            depth = ds.load_depth(sid, im)
            rgb = ds.load_rgb(sid, im)
            assert depth is not None
            assert rgb.shape == (240, 320, 3)
            valid = depth > 0
            assert 0.75 < valid.mean() < 0.995  # realistic holes, mostly valid
            d = depth[valid]
            assert 400.0 < np.median(d) < 2500.0
            visib += [g.info.visib_fract for g in ds.gt(sid, im) if g.info is not None]
    assert visib and np.mean(visib) > 0.5  # instruments are mostly visible, some occluded


def test_hard_mode(normal_ds: tuple[Path, object], hard_ds: Path) -> None:
    sat_n, miss_n = instrument_stats(normal_ds[0])
    sat_h, miss_h = instrument_stats(hard_ds)
    assert sat_h < 0.2, "hard-mode instruments are grey steel"
    assert sat_h < sat_n
    assert miss_h > miss_n + 0.05, "hard mode loses more depth on metal"
    # models are the steel style: grey texture
    tex = cv2.imread(str(hard_ds / "models" / "obj_000001.png"))
    hsv = cv2.cvtColor(tex, cv2.COLOR_BGR2HSV)
    assert np.percentile(hsv[..., 1], 95) < 60


def test_camera_subset_renders_the_same_images(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    generate_dataset(a, SynthConfig(**TINY, seed=5, cameras=(1, 2)))
    generate_dataset(b, SynthConfig(**TINY, seed=5, cameras=(2,)))
    name = "test/000002/rgb/000000.png"
    assert (a / name).read_bytes() == (b / name).read_bytes()
    assert not (b / "test/000001").exists()


def test_distortion_ground_truth(tmp_path: Path) -> None:
    root = tmp_path / "dist"
    cfg = SynthConfig(
        **small_config((320, 240), frames=1, seed=7),
        distortion=1.0,
        instruments=("forceps",),
        instruments_per_frame=(1, 1),
        cameras=(0, 4),
        drape_texture_px=256,
    )
    generate_dataset(root, cfg)
    ds = BopMultiViewDataset(root)
    n = 0
    for sid in ds.scene_ids():
        cam = ds.camera(sid, 0)
        assert cam.has_distortion
        for g in ds.gt(sid, 0):
            amodal = ds.load_mask(sid, 0, g.gt_idx, visible=False)
            assert amodal is not None
            verts = _model_vertices(ds, g.obj_id)
            X = transform_points(g.T_cam_from_obj, verts)
            uv = np.rint(cam.project_cam(X)).astype(int)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 240)
            dil = cv2.dilate(amodal.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            assert dil[uv[ok, 1], uv[ok, 0]].mean() >= 0.98
            n += 1
    assert n == 2


def test_split_seed_ranges() -> None:
    assert min(TUNING_SEEDS) == 1 and max(TUNING_SEEDS) == 99
    assert min(HELD_OUT_SEEDS) >= 1000
    assert not set(TUNING_SEEDS) & set(HELD_OUT_SEEDS)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"recordings": 0}, "recordings"),
        ({"frames": 0}, "frames"),
        ({"cameras": (0, 5)}, "cameras"),
        ({"cameras": (1, 1)}, "cameras"),
        ({"instruments_per_frame": (0, 2)}, "instruments_per_frame"),
        ({"distractors": (3, 1)}, "distractors"),
        ({"air_prob": 1.5}, "air_prob"),
        ({"time_jitter_us": 9000}, "time_jitter_us"),
        ({"width": 8}, "width"),
    ],
)
def test_config_validation(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SynthConfig(**kwargs)  # type: ignore[arg-type]


def test_unknown_instrument(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="instruments"):
        generate_dataset(tmp_path / "x", SynthConfig(instruments=("laser_sword",)))


def test_refuses_to_overwrite(normal_ds: tuple[Path, object]) -> None:
    with pytest.raises(ValueError, match="out_dir"):
        generate_dataset(normal_ds[0], SynthConfig(**SMALL))
