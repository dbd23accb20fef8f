"""MVPSP-style BOP reader/writer: round trips, multi-view grouping, foreign datasets, errors."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from toolsight.data.bop import (
    BopMultiViewDataset,
    BopMultiViewWriter,
    DatasetError,
    GtInfo,
    compute_gt_info,
    encode_depth,
    group_by_time,
    scene_id_of,
    split_scene_id,
)
from toolsight.geometry.camera import Camera
from toolsight.instruments.model_info import ContinuousSymmetry, ModelInfo

W, H = 64, 48
RECORDINGS = (1, 2)
CAMS = (0, 1, 2)
FRAMES = 2
PERIOD_US = 33_333
DEPTH_SCALE = 0.1
DROPPED = (2, 0, 1)  # (recording, camera, frame) not written: the reference camera lacks it


def _pose(rng: np.random.Generator, dist: float = 800.0) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.uniform(-100, 100, 3) + np.array([0, 0, dist])
    return T


def _rect(y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


@dataclass
class Written:
    root: Path
    cameras: dict[tuple[int, int], Camera]
    rgb: dict[tuple[int, int], np.ndarray]
    depth: dict[tuple[int, int], np.ndarray]
    times: dict[tuple[int, int], int]
    gt: dict[tuple[int, int], list[tuple[int, np.ndarray]]]
    masks: dict[tuple[int, int], tuple[list[np.ndarray], list[np.ndarray]]]


def _write_tiny(root: Path) -> Written:
    """2 recordings x 3 cameras x 2 frames, jittered timestamps, one dropped image."""
    rng = np.random.default_rng(7)
    out = Written(root, {}, {}, {}, {}, {}, {})
    writer = BopMultiViewWriter(root, "test", depth_scale=DEPTH_SCALE)
    models = [
        (1, ModelInfo(120.0, (-60.0, -5.0, -5.0), (120.0, 10.0, 10.0)), b"ply\nfake 1\n"),
        (
            2,
            ModelInfo(
                80.5,
                (-40.0, -4.0, -4.0),
                (80.0, 8.0, 8.0),
                symmetries_continuous=(ContinuousSymmetry((1.0, 0.0, 0.0)),),
            ),
            lambda p: p.write_text("ply\nfake 2\n"),
        ),
    ]
    writer.write_models(models)
    for rec in RECORDINGS:
        rig = {c: _pose(rng, 0.0) for c in CAMS}
        for cam in CAMS:
            sid = scene_id_of(rec, cam)
            K = np.array([[70.0 + cam, 0.0, 31.7], [0.0, 71.5, 23.2], [0.0, 0.0, 1.0]])
            dist = np.array([0.1, -0.02, 0.001, 0.0005, 0.003]) if cam == 2 else np.zeros(0)
            for f in range(FRAMES):
                if (rec, cam, f) == DROPPED:
                    continue
                im_id = f
                camera = Camera(K, W, H, rig[cam], dist)
                rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
                depth = rng.uniform(300.0, 2000.0, (H, W)).astype(np.float32)
                depth[:4] = 0.0  # missing rows
                depth[10:12, 30:40] = 0.0  # a hole inside object 1
                t = 1_000_000 * rec + f * PERIOD_US + int(rng.integers(-3000, 3001))
                gt = [(1, _pose(rng)), (2, _pose(rng))]
                amodal = [_rect(8, 20, 20, 44), _rect(15, 30, 10, 30)]
                visib = [amodal[0] & ~amodal[1], amodal[1].copy()]
                writer.add_image(sid, im_id, camera, rgb, depth, t, gt, amodal, visib)
                key = (sid, im_id)
                out.cameras[key] = camera
                out.rgb[key] = rgb
                out.depth[key] = depth
                out.times[key] = t
                out.gt[key] = gt
                out.masks[key] = (amodal, visib)
    writer.finish()
    return out


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Written:
    return _write_tiny(tmp_path_factory.mktemp("bop") / "ds")


@pytest.fixture(scope="module")
def ds(tiny: Written) -> BopMultiViewDataset:
    return BopMultiViewDataset(tiny.root, "test")


def _write_json(path: Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


# --- ids -------------------------------------------------------------------------------------


def test_scene_id_round_trip() -> None:
    assert scene_id_of(3, 7) == 3007
    assert split_scene_id(3007) == (3, 7)
    assert split_scene_id(scene_id_of(0, 999)) == (0, 999)
    with pytest.raises(ValueError, match="camera"):
        scene_id_of(1, 1000)
    with pytest.raises(ValueError, match="recording"):
        scene_id_of(-1, 0)


def test_ids(ds: BopMultiViewDataset) -> None:
    assert ds.recordings() == [1, 2]
    assert ds.cameras() == [0, 1, 2]
    assert ds.scene_ids() == [1000, 1001, 1002, 2000, 2001, 2002]
    assert ds.image_ids(1000) == [0, 1]
    assert ds.image_ids(2000) == [0]  # dropped frame 1
    assert ds.has_depth()


# --- round trips -----------------------------------------------------------------------------


def test_cameras_and_poses_round_trip(tiny: Written, ds: BopMultiViewDataset) -> None:
    for (sid, im_id), cam in tiny.cameras.items():
        info = ds.image_info(sid, im_id)
        got = ds.camera(sid, im_id)
        assert info.camera is got
        assert (got.width, got.height) == (W, H)
        np.testing.assert_allclose(got.K, cam.K, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.T_cam_from_world, cam.T_cam_from_world, atol=1e-12)
        assert got.has_distortion == cam.has_distortion
        np.testing.assert_allclose(got.dist, cam.dist, atol=1e-15)
        assert info.time_us == tiny.times[(sid, im_id)]
        assert info.depth_scale == DEPTH_SCALE
        assert (info.recording, info.cam_id) == split_scene_id(sid)
        gts = ds.gt(sid, im_id)
        assert [g.obj_id for g in gts] == [o for o, _ in tiny.gt[(sid, im_id)]]
        assert [g.gt_idx for g in gts] == [0, 1]
        for g, (_, T) in zip(gts, tiny.gt[(sid, im_id)], strict=True):
            np.testing.assert_allclose(g.T_cam_from_obj, T, atol=1e-12)


def test_rgb_and_depth_round_trip(tiny: Written, ds: BopMultiViewDataset) -> None:
    for key, rgb in tiny.rgb.items():
        np.testing.assert_array_equal(ds.load_rgb(*key), rgb)
        d = ds.load_depth(*key)
        assert d is not None and d.dtype == np.float32 and d.shape == (H, W)
        ref = tiny.depth[key]
        valid = ref > 0
        np.testing.assert_array_equal(d > 0, valid)
        assert np.abs(d[valid] - ref[valid]).max() <= DEPTH_SCALE / 2 + 1e-3


def test_encode_depth_range() -> None:
    d = np.array([[0.0, -5.0, np.nan, np.inf], [0.04, 0.06, 6553.5, 6553.6]])
    q = encode_depth(d, 0.1)
    assert q.dtype == np.uint16
    np.testing.assert_array_equal(q, [[0, 0, 0, 0], [0, 1, 65535, 0]])


def test_masks_and_gt_info(tiny: Written, ds: BopMultiViewDataset) -> None:
    key = (1001, 1)
    amodal, visib = tiny.masks[key]
    for k in range(2):
        np.testing.assert_array_equal(ds.load_mask(*key, k, visible=False), amodal[k])
        np.testing.assert_array_equal(ds.load_mask(*key, k), visib[k])
    assert ds.load_mask(*key, 5) is None
    info0, info1 = (g.info for g in ds.gt(*key))
    assert info0 is not None and info1 is not None
    # object 1: rows 8..19, cols 20..43 (288 px); object 2 (rows 15..29, cols 10..29) hides
    # rows 15..19 x cols 20..29 (50 px); depth is missing in rows 0..3 and at rows 10..11 x
    # cols 30..39 (20 px inside object 1).
    assert info0.bbox_obj == (20, 8, 23, 11)
    assert info0.px_count_all == 288
    assert info0.px_count_visib == 238
    assert info0.bbox_visib == (20, 8, 23, 11)
    assert info0.px_count_valid == 288 - 20
    assert info0.visib_fract == pytest.approx(238 / 288)
    assert info1 == GtInfo((10, 15, 19, 14), (10, 15, 19, 14), 300, 300, 300, 1.0)


def test_compute_gt_info_edge_cases() -> None:
    empty = np.zeros((H, W), bool)
    info = compute_gt_info(empty, empty, None)
    assert info == GtInfo((-1, -1, -1, -1), (-1, -1, -1, -1), 0, 0, 0, 0.0)
    one = empty.copy()
    one[3, 4] = True
    depth = np.zeros((H, W))
    depth[3, 4] = np.nan  # non-finite = missing
    info = compute_gt_info(one, empty, depth)
    assert info.bbox_obj == (4, 3, 0, 0)  # bop_toolkit calc_2d_bbox: w = x_max - x_min
    assert info.px_count_valid == 0 and info.visib_fract == 0.0
    with pytest.raises(ValueError, match="mask_visib"):
        compute_gt_info(one, one[:-1], None)


def test_targets_and_models(tiny: Written, ds: BopMultiViewDataset) -> None:
    targets = ds.targets()
    assert targets is not None
    assert len(targets) == 2 * len(tiny.gt)  # objects 1 and 2 in every image
    assert {"scene_id": 2001, "im_id": 1, "obj_id": 2, "inst_count": 1} in targets
    infos = ds.models_info()
    assert sorted(infos) == [1, 2]
    assert infos[1].diameter == 120.0 and infos[1].size_xyz == (120.0, 10.0, 10.0)
    assert infos[2].symmetries_continuous[0].axis == (1.0, 0.0, 0.0)
    assert ds.model_path(2).read_text() == "ply\nfake 2\n"
    assert ds.model_path(1).read_bytes() == b"ply\nfake 1\n"
    with pytest.raises(DatasetError, match="obj_000009.ply"):
        ds.model_path(9)
    cam_json = ds.camera_json()
    assert cam_json is not None and cam_json["width"] == W and cam_json["fx"] == 70.0


# --- multi-view grouping ---------------------------------------------------------------------


def test_multiview_samples_jitter_and_dropped_image(tiny: Written, ds: BopMultiViewDataset) -> None:
    # default: complete samples only; the 2-view one is left out and the grouping says so
    grouping = ds.multiview_grouping()
    assert [(s.recording, s.index) for s in grouping.samples] == [(1, 0), (1, 1), (2, 0)]
    assert [len(s) for s in grouping.samples] == [3, 3, 3]
    assert grouping.complete and grouping.n_left_out == 2 and grouping.n_images == 11
    assert "2 of 11 images left out" in grouping.summary()
    samples = ds.multiview_samples(min_views=1)
    assert [(s.recording, s.index) for s in samples] == [(1, 0), (1, 1), (2, 0), (2, 1)]
    for s in samples:
        ims = list(s.images.values())
        assert all(im_id == ims[0][1] for _, im_id in ims)  # grouped with its own frame
        times = [tiny.times[v] for v in ims]
        assert max(times) - min(times) <= 8000
        assert all(split_scene_id(sid) == (s.recording, c) for c, (sid, _) in s.images.items())
    assert [len(s) for s in samples] == [3, 3, 3, 2]
    assert samples[3].cam_ids == [1, 2]  # the reference camera lacks frame 1
    assert samples[3].images == {1: (2001, 1), 2: (2002, 1)}
    assert len(ds.multiview_samples(min_views=3)) == 3


def test_camera_subset(ds: BopMultiViewDataset) -> None:
    assert [s.cam_ids for s in ds.multiview_samples(cams=[2, 0])] == [[0, 2]] * 3
    samples = ds.multiview_samples(cams=[2, 0], min_views=1)
    assert [s.cam_ids for s in samples] == [[0, 2], [0, 2], [0, 2], [2]]
    assert [s.cam_ids for s in ds.multiview_samples(cams=[1])] == [[1]] * 4
    with pytest.raises(ValueError, match="min_views must be between 1 and the number"):
        ds.multiview_samples(cams=[2, 0], min_views=3)
    with pytest.raises(ValueError, match=r"cams: \[5\]"):
        ds.multiview_samples(cams=[1, 5])
    with pytest.raises(ValueError, match="tol_us"):
        ds.multiview_samples(tol_us=-1)


def test_group_by_time_tolerance() -> None:
    # camera 1 is 9 ms behind camera 0: split at 8 ms, joined at 10 ms
    images = [(0, 10, 0, 1000), (1, 11, 0, 10_000), (0, 10, 1, 34_000), (1, 11, 1, 42_000)]
    assert group_by_time(images, 8000) == [
        {0: (10, 0)},
        {1: (11, 0)},
        {0: (10, 1), 1: (11, 1)},
    ]
    assert group_by_time(images, 10_000) == [{0: (10, 0), 1: (11, 0)}, {0: (10, 1), 1: (11, 1)}]
    # the span rule: B at 0, A at 5, C at 12 -> {A, B}, {C} (C is 12 ms from B)
    assert group_by_time([(0, 1, 0, 5000), (1, 2, 0, 0), (2, 3, 0, 12_000)], 8000) == [
        {0: (1, 0), 1: (2, 0)},
        {2: (3, 0)},
    ]


def _camera_times(
    n_cams: int, max_time_us: int, max_size: int
) -> st.SearchStrategy[list[tuple[int, int]]]:
    """Lists of distinct (camera, time us) pairs: cameras 0..n_cams - 1."""
    pairs = st.tuples(st.integers(0, n_cams - 1), st.integers(0, max_time_us))
    return st.lists(pairs, min_size=0, max_size=max_size, unique=True)


def _timed_images(
    items: list[tuple[int, int]],
) -> tuple[list[tuple[int, int, int, int]], dict[tuple[int, int], int]]:
    """(cam_id, scene_id, im_id, time_us) rows of (camera, time) items, camera c in scene
    100 + c and item k as image k, and the time of each (scene_id, im_id)."""
    images = [(cam, 100 + cam, k, t) for k, (cam, t) in enumerate(items)]
    t_of = {(100 + cam, k): t for k, (cam, t) in enumerate(items)}
    return images, t_of


@settings(max_examples=60, deadline=None)
@given(_camera_times(4, 200_000, 25), st.integers(0, 20_000))
def test_group_by_time_partition(items: list[tuple[int, int]], tol: int) -> None:
    images, t_of = _timed_images(items)
    samples = group_by_time(images, tol)
    seen = [v for s in samples for v in s.values()]
    assert sorted(seen) == sorted(t_of)  # every image exactly once
    starts = []
    for s in samples:
        assert s and all(sid == 100 + c for c, (sid, _) in s.items())
        ts = [t_of[v] for v in s.values()]
        assert max(ts) - min(ts) <= tol
        starts.append(min(ts))
    assert starts == sorted(starts)


def test_group_complete_reference_rule() -> None:
    from toolsight.data.bop_reader import group_complete

    # A at 0 and 7 ms, B at 6 ms: {A0, B6} spans 6 ms, but {A7, B6} is tighter and wins
    images = [(0, 10, 0, 0), (0, 10, 1, 7000), (1, 11, 0, 6000)]
    assert group_complete(images, [0, 1], 8000) == [{0: (10, 1), 1: (11, 0)}]
    # a camera 12 ms late: no complete sample at that frame, the next frame is one
    images = [(0, 10, 0, 2000), (1, 11, 0, 14_000), (0, 10, 1, 35_333), (1, 11, 1, 36_333)]
    assert group_complete(images, [0, 1], 8000) == [{0: (10, 1), 1: (11, 1)}]
    # a camera without images: nothing
    assert group_complete(images, [0, 1, 2], 8000) == []


@settings(max_examples=80, deadline=None)
@given(_camera_times(3, 150_000, 30), st.integers(0, 20_000))
def test_group_complete_properties(items: list[tuple[int, int]], tol: int) -> None:
    """Every sample has one image of every camera within tol; no image is used twice; each
    camera's images are used in time order."""
    from toolsight.data.bop_reader import group_complete

    images, t_of = _timed_images(items)
    samples = group_complete(images, [0, 1, 2], tol)
    used = [v for s in samples for v in s.values()]
    assert len(used) == len(set(used))
    last = dict.fromkeys(range(3), -1)
    for s in samples:
        assert sorted(s) == [0, 1, 2]
        ts = [t_of[v] for v in s.values()]
        assert max(ts) - min(ts) <= tol
        for c, v in s.items():
            assert t_of[v] > last[c]
            last[c] = t_of[v]
    # a group of every camera within tol exists whenever the images allow one at all
    cams_of = {c: sorted(t for cc, t in items if cc == c) for c in range(3)}
    possible = any(
        all(any(t0 <= t <= t0 + tol for t in cams_of[c]) for c in range(3))
        for c0 in range(3)
        for t0 in cams_of[c0]
    )
    assert bool(samples) == possible


def test_dataset_tolerance_and_no_time(tmp_path: Path) -> None:
    K = np.array([[50.0, 0, 8], [0, 50.0, 6], [0, 0, 1]])
    w = BopMultiViewWriter(tmp_path / "ds")
    rgb = np.zeros((12, 16, 3), np.uint8)
    w.add_image(scene_id_of(0, 0), 0, Camera(K, 16, 12), rgb, None, 5_000_000)
    w.add_image(scene_id_of(0, 1), 0, Camera(K, 16, 12), rgb, None, 5_009_000)
    w.finish()
    ds = BopMultiViewDataset(tmp_path / "ds")
    assert ds.multiview_samples() == []  # 9 ms apart: no complete sample
    assert ds.multiview_grouping().n_left_out == 2
    assert [len(s) for s in ds.multiview_samples(min_views=1)] == [1, 1]
    assert [len(s) for s in ds.multiview_samples(tol_us=9000)] == [2]
    assert not ds.has_depth()
    assert ds.load_depth(0, 0) is None
    fs = ds.load_frameset(ds.multiview_samples(tol_us=9000)[0])
    assert fs.cam_ids == [0, 1] and not fs.has_depth


def test_load_frameset(tiny: Written, ds: BopMultiViewDataset) -> None:
    sample = ds.multiview_samples(min_views=1)[3]
    fs = ds.load_frameset(sample)
    assert fs.cam_ids == [1, 2]
    for v in fs.views:
        assert v.image_ref == sample.images[v.cam_id]
        np.testing.assert_array_equal(v.rgb, tiny.rgb[v.image_ref])
        assert v.depth is not None and v.timestamp_us == tiny.times[v.image_ref]
        np.testing.assert_allclose(
            v.camera.T_cam_from_world, tiny.cameras[v.image_ref].T_cam_from_world, atol=1e-12
        )
    assert fs.has_depth
    assert not ds.load_frameset(sample, depth=False).has_depth


# --- foreign (hand-written) datasets ---------------------------------------------------------


def _minimal_bop(root: Path, with_time: bool = False) -> None:
    """What another BOP tool might write: jpg, no depth, no gt_info, no masks, no models,
    no width/height, no depth_scale, no time_us."""
    R = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    rng = np.random.default_rng(0)
    for cam in (3, 5):
        d = root / "val" / f"{scene_id_of(4, cam):06d}"
        cams = {}
        for im_id in (0, 7):
            e: dict[str, object] = {
                "cam_K": [60.0, 0, 15.5, 0, 61.0, 11.5, 0, 0, 1],
                "cam_R_w2c": R,
                "cam_t_w2c": [10.0 * cam, 0, 0],
            }
            if with_time:
                e["time_us"] = 1000 * im_id + cam
            if cam == 5:
                e["dist_coeffs"] = [0.05, 0.0, 0.0, 0.0]
            cams[str(im_id)] = e
            (d / "rgb").mkdir(parents=True, exist_ok=True)
            img = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
            assert cv2.imwrite(str(d / "rgb" / f"{im_id:06d}.jpg"), img)
        _write_json(d / "scene_camera.json", cams)
        gt = {"0": [{"obj_id": 4, "cam_R_m2c": R, "cam_t_m2c": [0, 0, 500.0]}], "7": []}
        _write_json(d / "scene_gt.json", gt)


def test_read_minimal_foreign_dataset(tmp_path: Path) -> None:
    _minimal_bop(tmp_path)
    ds = BopMultiViewDataset(tmp_path, "val")
    assert ds.scene_ids() == [4003, 4005]
    cam = ds.camera(4005, 7)
    assert (cam.width, cam.height) == (32, 24)  # from the jpg header
    assert cam.has_distortion and cam.dist.size == 4
    assert cam.T_cam_from_world[0, 3] == 50.0
    info = ds.image_info(4003, 0)
    assert info.depth_scale == 1.0 and info.time_us is None
    rgb = ds.load_rgb(4003, 7)
    assert rgb.shape == (24, 32, 3) and rgb.dtype == np.uint8
    assert not ds.has_depth() and ds.load_depth(4003, 0) is None
    (g,) = ds.gt(4003, 0)
    assert g.obj_id == 4 and g.info is None and g.T_cam_from_obj[2, 3] == 500.0
    assert ds.gt(4003, 7) == []
    assert ds.load_mask(4003, 0, 0) is None
    assert ds.targets() is None and ds.camera_json() is None
    # no time_us: images with the same im_id across cameras form a sample
    samples = ds.multiview_samples()
    assert [s.images for s in samples] == [
        {3: (4003, 0), 5: (4005, 0)},
        {3: (4003, 7), 5: (4005, 7)},
    ]
    fs = ds.load_frameset(samples[1])
    assert fs.cam_ids == [3, 5] and not fs.has_depth
    with pytest.raises(DatasetError, match="models"):
        ds.models_info()


def test_foreign_scene_without_gt_file(tmp_path: Path) -> None:
    _minimal_bop(tmp_path, with_time=True)
    (tmp_path / "val" / "004003" / "scene_gt.json").unlink()
    ds = BopMultiViewDataset(tmp_path, "val")
    assert ds.gt(4003, 0) == []
    assert [len(s) for s in ds.multiview_samples()] == [2, 2]
    assert ds.image_info(4005, 7).time_us == 7005


# --- errors ----------------------------------------------------------------------------------


def test_missing_root_and_split(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="nope"):
        BopMultiViewDataset(tmp_path / "nope")
    _minimal_bop(tmp_path)
    with pytest.raises(DatasetError, match=r"split 'test' not found.*val/"):
        BopMultiViewDataset(tmp_path, "test")
    with pytest.raises(DatasetError, match="no scene 17"):
        BopMultiViewDataset(tmp_path, "val").image_ids(17)


def test_malformed_json_names_file(tmp_path: Path) -> None:
    _minimal_bop(tmp_path)
    path = tmp_path / "val" / "004003" / "scene_camera.json"
    path.write_text('{"0": {"cam_K": [1, 2,')
    ds = BopMultiViewDataset(tmp_path, "val")
    with pytest.raises(DatasetError, match=r"004003/scene_camera\.json: malformed JSON at line 1"):
        ds.camera(4003, 0)


@pytest.mark.parametrize(
    ("field", "value", "pattern"),
    [
        ("cam_K", [1.0, 0, 0, 0, 1.0, 0], r"field 'cam_K' needs 9 numbers, got 6"),
        ("cam_K", "abc", r"field 'cam_K' must be a list of numbers"),
        ("cam_t_w2c", [0.0, 0.0], r"field 'cam_t_w2c' needs 3 numbers, got 2"),
        ("depth_scale", -1.0, r"field 'depth_scale' must be > 0"),
        ("cam_dist", [0.1, 0.2, 0.3], r"field 'cam_dist' needs 4, 5, 8, 12 or 14"),
    ],
)
def test_bad_scene_camera_fields(tmp_path: Path, field: str, value: object, pattern: str) -> None:
    _minimal_bop(tmp_path)
    path = tmp_path / "val" / "004005" / "scene_camera.json"
    data = json.loads(path.read_text())
    data["7"][field] = value
    path.write_text(json.dumps(data))
    ds = BopMultiViewDataset(tmp_path, "val")
    with pytest.raises(DatasetError, match=r"004005/scene_camera\.json image '7': " + pattern):
        ds.image_info(4005, 0)


def test_bad_gt_files(tmp_path: Path) -> None:
    _minimal_bop(tmp_path)
    d = tmp_path / "val" / "004003"
    _write_json(d / "scene_gt.json", {"0": [{"obj_id": 4, "cam_R_m2c": [1, 0], "cam_t_m2c": [0]}]})
    _write_json(d / "scene_gt_info.json", {"0": [{"bbox_obj": [1, 2, 3, 4]}] * 2})
    ds = BopMultiViewDataset(tmp_path, "val")
    with pytest.raises(DatasetError, match=r"scene_gt\.json image '0' gt 0: field 'cam_R_m2c'"):
        ds.gt(4003, 0)
    R = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    _write_json(d / "scene_gt.json", {"0": [{"obj_id": 4, "cam_R_m2c": R, "cam_t_m2c": [0, 0, 1]}]})
    ds = BopMultiViewDataset(tmp_path, "val")
    with pytest.raises(DatasetError, match=r"scene_gt_info\.json image '0': 2 entries"):
        ds.gt(4003, 0)


def test_mixed_time_us_is_an_error(tmp_path: Path) -> None:
    _minimal_bop(tmp_path, with_time=True)
    path = tmp_path / "val" / "004005" / "scene_camera.json"
    data = json.loads(path.read_text())
    del data["7"]["time_us"]
    path.write_text(json.dumps(data))
    with pytest.raises(DatasetError, match=r"004005/scene_camera\.json image '7': no 'time_us'"):
        BopMultiViewDataset(tmp_path, "val").multiview_samples()


def test_bad_models_info_and_targets(tmp_path: Path) -> None:
    _minimal_bop(tmp_path)
    _write_json(tmp_path / "models" / "models_info.json", {"4": {"size_x": 3.0}})
    _write_json(tmp_path / "test_targets_bop19.json", [{"scene_id": 4003, "im_id": 0}])
    ds = BopMultiViewDataset(tmp_path, "val")
    with pytest.raises(DatasetError, match=r"models_info\.json object '4'.*diameter"):
        ds.models_info()
    with pytest.raises(DatasetError, match=r"test_targets_bop19\.json entry 0: field 'obj_id'"):
        ds.targets()


def test_writer_validation(tmp_path: Path) -> None:
    K = np.array([[50.0, 0, 8], [0, 50.0, 6], [0, 0, 1]])
    cam = Camera(K, 16, 12)
    rgb = np.zeros((12, 16, 3), np.uint8)
    w = BopMultiViewWriter(tmp_path / "ds")
    with pytest.raises(ValueError, match="rgb must be uint8"):
        w.add_image(0, 0, cam, rgb[:, :8], None, 0)
    with pytest.raises(ValueError, match="depth must have shape"):
        w.add_image(0, 0, cam, rgb, np.zeros((3, 3)), 0)
    with pytest.raises(ValueError, match="masks: need one mask per gt instance"):
        w.add_image(0, 0, cam, rgb, None, 0, [(1, np.eye(4))], [np.zeros((12, 16), bool)] * 2)
    with pytest.raises(ValueError, match="depth_scale"):
        BopMultiViewWriter(tmp_path / "x", depth_scale=0.0)
    w.add_image(0, 0, cam, rgb, None, 0)
    with pytest.raises(ValueError, match="already added"):
        w.add_image(0, 0, cam, rgb, None, 0)
    w.finish()
    with pytest.raises(DatasetError, match="overwrite=True"):
        BopMultiViewWriter(tmp_path / "ds").add_image(0, 1, cam, rgb, None, 0)
    w2 = BopMultiViewWriter(tmp_path / "ds", overwrite=True, image_ext=".jpg")
    w2.add_image(0, 1, cam, rgb, None, 0, [(3, np.eye(4))])
    w2.finish()
    ds = BopMultiViewDataset(tmp_path / "ds")
    assert ds.image_ids(0) == [1]
    path = ds.rgb_path(0, 1)
    assert path is not None and path.suffix == ".jpg"
    assert ds.gt(0, 1)[0].info is None  # no masks, no infos
    assert ds.targets() == [{"scene_id": 0, "im_id": 1, "obj_id": 3, "inst_count": 1}]


def test_background_write_errors_surface(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import toolsight.data.bop_writer as bw

    def fail(path: Path, data: bytes) -> None:
        raise OSError(f"disk full: {path.name}")

    K = np.array([[50.0, 0, 8], [0, 50.0, 6], [0, 0, 1]])
    rgb = np.zeros((12, 16, 3), np.uint8)
    with BopMultiViewWriter(tmp_path / "a", workers=0) as w0:  # synchronous and threaded agree
        w0.add_image(0, 0, Camera(K, 16, 12), rgb + 9, np.full((12, 16), 500.0), 0)
    with BopMultiViewWriter(tmp_path / "b", workers=2) as w2:
        w2.add_image(0, 0, Camera(K, 16, 12), rgb + 9, np.full((12, 16), 500.0), 0)
    for name in ("rgb/000000.png", "depth/000000.png"):
        a = (tmp_path / "a" / "test" / "000000" / name).read_bytes()
        assert a == (tmp_path / "b" / "test" / "000000" / name).read_bytes()
    monkeypatch.setattr(bw, "write_bytes_atomic", fail)
    w = BopMultiViewWriter(tmp_path / "c", workers=2)
    w.add_image(0, 0, Camera(K, 16, 12), rgb, None, 0)
    with pytest.raises(OSError, match=r"disk full: 000000\.png"):
        w.finish()
