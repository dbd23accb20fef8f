"""The published MVPSP tree: a tiny fixture laid out like it (split test_wetlab, JPEG images,
models_eval/ only, real-clock time_us, camera offsets of 2-7 ms, one camera 12 ms late in one
frame, a moving head-mounted camera 5 of another resolution, the split's test_targets.json) and
an OR-X-style split with cameras 0, 1, 2, 3, 7. Written with `toolsight synth`, then reshaped."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from toolsight.cli import main
from toolsight.data.bop import BopMultiViewDataset, BopMultiViewWriter, scene_id_of
from toolsight.eval.bop_results import PoseEstimate, write_bop_csv
from toolsight.geometry.camera import Camera

SPLIT = "test_wetlab"
T0_US = 1_734_000_000_000_000  # a real clock: microseconds since 1970
PERIOD_US = 33_333
OFFSET_US = {0: 2000, 1: 3000, 2: 4500, 3: 5500, 4: 7000, 5: 2500}
LATE = (1, 3)  # (frame, camera): 12 ms after camera 0 of that frame
K5 = np.array([[210.0, 0.0, 127.5], [0.0, 210.0, 95.5], [0.0, 0.0, 1.0]])


def _R_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _add_moving_camera(root: Path) -> None:
    """Camera 5 (256x192): camera 4's views turned by 2 degrees more per frame about its centre
    (a head turning), resampled exactly for a pure rotation (rgb, depth, masks, GT)."""
    ds = BopMultiViewDataset(root, SPLIT)
    sid4, sid5 = scene_id_of(0, 4), scene_id_of(0, 5)
    w = BopMultiViewWriter(root, SPLIT, image_ext=".jpg", workers=0)
    for im_id in ds.image_ids(sid4):
        cam4 = ds.camera(sid4, im_id)
        R = _R_y(2.0 * im_id + 1.0)
        T_rot = np.eye(4)
        T_rot[:3, :3] = R
        cam5 = Camera(K5, 256, 192, T_rot @ cam4.T_cam_from_world)
        H = cam4.K @ R.T @ np.linalg.inv(K5)  # cam5 pixel -> cam4 pixel
        size = (cam5.width, cam5.height)
        flags = cv2.WARP_INVERSE_MAP
        rgb = cv2.warpPerspective(ds.load_rgb(sid4, im_id), H, size, flags=flags | cv2.INTER_LINEAR)
        depth4 = ds.load_depth(sid4, im_id)
        assert depth4 is not None
        z4 = cv2.warpPerspective(depth4, H, size, flags=flags | cv2.INTER_NEAREST)
        u, v = np.meshgrid(np.arange(256.0), np.arange(192.0))
        d5 = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K5).T
        d4 = d5 @ R  # R^T d5, row vectors
        depth5 = (z4 / d4[..., 2]).astype(np.float32)  # the point on the ray at cam4 depth z4
        gts = ds.gt(sid4, im_id)
        masks, visib = [], []
        for g in gts:
            for lst, vis in ((masks, False), (visib, True)):
                m = ds.load_mask(sid4, im_id, g.gt_idx, visible=vis)
                assert m is not None
                warped = cv2.warpPerspective(
                    m.astype(np.uint8), H, size, flags=flags | cv2.INTER_NEAREST
                )
                lst.append(warped > 0)
        gt5 = [(g.obj_id, T_rot @ g.T_cam_from_obj) for g in gts]
        w.add_image(sid5, im_id, cam5, rgb, depth5, 0, gt5, masks, visib)
    camera_json = json.loads((root / "camera.json").read_text())
    w.finish(camera_json=camera_json, targets=False)


def _retime(root: Path, split: str) -> None:
    for scene in sorted((root / split).iterdir()):
        cam = int(scene.name) % 1000
        path = scene / "scene_camera.json"
        entries = json.loads(path.read_text())
        for im_id, e in entries.items():
            off = OFFSET_US.get(cam, 2000)
            if (int(im_id), cam) == LATE:
                off = OFFSET_US[0] + 12_000
            e["time_us"] = T0_US + int(im_id) * PERIOD_US + off
        path.write_text(json.dumps(entries))


@pytest.fixture(scope="module")
def mvpsp(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("mvpsp") / "mvpsp"
    argv = ["synth", "--out", str(root), "--recordings", "1", "--frames", "3", "--width", "320"]
    argv += ["--height", "240", "--seed", "5", "--instruments", "scalpel,retractor"]
    assert main([*argv, "--split", SPLIT, "--image-ext", ".jpg", "--quiet"]) == 0
    # (e) synth writes models_eval/ beside models/ and JPEG images in the named split
    models = sorted(p.name for p in (root / "models").iterdir())
    assert models == sorted(p.name for p in (root / "models_eval").iterdir())
    assert sorted((root / SPLIT).glob("*/rgb/*.jpg")) and not list(root.glob("*/*/rgb/*.png"))
    _add_moving_camera(root)
    # the OR-X test split: cameras 0, 1, 2, 3 and the far camera 7 (no 4, 5, 6)
    orx = root / "test_orx"
    orx.mkdir()
    for cam in (0, 1, 2, 3, 4):
        dst = scene_id_of(0, 7 if cam == 4 else cam)
        shutil.copytree(root / SPLIT / f"{scene_id_of(0, cam):06d}", orx / f"{dst:06d}")
    for split in (SPLIT, "test_orx"):
        _retime(root, split)
    shutil.rmtree(root / "models")  # the published tree has models_eval/ only
    # the split's targets as the reference loader's script writes them: every image with the
    # first instrument, inst_count 1
    ds = BopMultiViewDataset(root, SPLIT)
    obj = min(ds.models_info())
    targets = [
        {"scene_id": sid, "im_id": im, "obj_id": obj, "inst_count": 1}
        for sid in ds.scene_ids()
        for im in ds.image_ids(sid)
        if any(g.obj_id == obj for g in ds.gt(sid, im))
    ]
    (root / SPLIT / "test_targets.json").write_text(json.dumps(targets))
    (root / "test_targets_bop19.json").unlink()
    return root


def test_layout_is_read(mvpsp: Path) -> None:
    ds = BopMultiViewDataset(mvpsp, SPLIT)
    assert ds.cameras() == [0, 1, 2, 3, 4, 5]
    assert ds.models_dir() == mvpsp / "models_eval"  # (a) no models/
    assert ds.model_path(min(ds.models_info())).parent.name == "models_eval"
    cam5 = ds.camera(scene_id_of(0, 5), 2)
    assert (cam5.width, cam5.height) == (256, 192)
    assert ds.rgb_path(scene_id_of(0, 5), 2).suffix == ".jpg"  # type: ignore[union-attr]
    info = ds.image_info(scene_id_of(0, 3), 1)
    assert info.time_us == T0_US + PERIOD_US + 14_000
    # the moving camera's extrinsics differ per frame
    T_a = ds.camera(scene_id_of(0, 5), 0).T_cam_from_world
    T_b = ds.camera(scene_id_of(0, 5), 2).T_cam_from_world
    assert not np.allclose(T_a[:3, :3], T_b[:3, :3])


def test_grouping_forms_complete_samples_and_counts_the_rest(mvpsp: Path) -> None:
    ds = BopMultiViewDataset(mvpsp, SPLIT)
    g = ds.multiview_grouping()
    # (c) frame 1 has camera 3 12 ms late: no complete sample there; all 6 images left out
    assert [sorted(s.images.values())[0][1] for s in g.samples] == [0, 2]
    assert all(s.cam_ids == [0, 1, 2, 3, 4, 5] for s in g.samples)
    assert (g.n_images, g.n_left_out) == (18, 6)
    assert "6 of 18 images left out" in g.summary() and "--min-views" in g.summary()
    # partial samples on request: the greedy rule makes the late image a 1-view sample
    sizes = [len(s) for s in ds.multiview_samples(min_views=1)]
    assert sizes == [6, 5, 1, 6]
    assert [len(s) for s in ds.multiview_samples(min_views=2)] == [6, 5, 6]
    assert ds.multiview_grouping(min_views=2).n_left_out == 1


def _gt_results(ds: BopMultiViewDataset, path: Path) -> Path:
    """Perfect estimates: every GT pose of every image, score 1."""
    rows = [
        PoseEstimate(sid, im, g.obj_id, 1.0, g.T_cam_from_obj, 0.1)
        for sid in ds.scene_ids()
        for im in ds.image_ids(sid)
        for g in ds.gt(sid, im)
    ]
    write_bop_csv(path, rows)
    return path


def test_eval_uses_the_splits_targets_and_obj_ids(mvpsp: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    ds = BopMultiViewDataset(mvpsp, SPLIT)
    csv = _gt_results(ds, tmp_path / "gt.csv")
    obj = min(ds.models_info())
    targets = json.loads((mvpsp / SPLIT / "test_targets.json").read_text())
    used = {ref for s in ds.multiview_samples() for ref in s.images.values()}
    visible = {
        (sid, im)
        for sid, im in used
        for g in ds.gt(sid, im)
        if g.obj_id == obj and g.info is not None and g.info.visib_fract >= 0.1
    }
    expected = sum((t["scene_id"], t["im_id"]) in visible for t in targets)
    assert 0 < expected < len(targets)
    report = tmp_path / "eval.json"
    rc = main(
        ["eval", "--dataset", str(mvpsp), "--split", SPLIT, "--results", str(csv)]
        + ["--json", str(report), "--quiet"]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "test_targets.json" in out and "6 of 18 images left out" in out
    poses = json.loads(report.read_text())["poses"]
    assert poses["overall"]["n_targets"] == expected
    # the other instrument has estimates but no targets
    assert {k: v["n_targets"] for k, v in poses["per_object"].items()} == {
        str(obj): expected,
        str(max(ds.models_info())): 0,
    }
    assert f"target objects {obj}" in out
    assert poses["overall"]["recall_add"] == 1.0
    # without the targets file every visible GT of both instruments is scored
    rc = main(
        ["eval", "--dataset", str(mvpsp), "--split", SPLIT, "--results", str(csv)]
        + ["--json", str(report), "--no-targets", "--quiet"]
    )
    assert rc == 0
    per = json.loads(report.read_text())["poses"]["per_object"]
    assert len(per) == 2 and all(v["n_targets"] > 0 for v in per.values())
    # --obj-ids: an object the targets do not list leaves nothing to score
    other = max(ds.models_info())
    rc = main(
        ["eval", "--dataset", str(mvpsp), "--split", SPLIT, "--results", str(csv)]
        + ["--json", str(report), "--obj-ids", str(other), "--quiet"]
    )
    assert rc == 0
    assert json.loads(report.read_text())["poses"]["overall"]["n_targets"] == 0


def test_orx_camera_ids_work_by_default(mvpsp: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    ds = BopMultiViewDataset(mvpsp, "test_orx")
    assert ds.cameras() == [0, 1, 2, 3, 7]
    csv = _gt_results(ds, tmp_path / "gt.csv")
    rc = main(
        ["eval", "--dataset", str(mvpsp), "--split", "test_orx", "--results", str(csv)]
        + ["--quiet"]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "cameras 0,1,2,3,7 (complete)" in out
    rc = main(
        ["eval", "--dataset", str(mvpsp), "--split", "test_orx", "--results", str(csv)]
        + ["--cams", "0,1,2,3,4"]
    )
    assert rc == 2
    assert "cams: [4] not in the dataset (cameras: [0, 1, 2, 3, 7])" in capsys.readouterr().err


def test_predict_uses_every_camera_and_says_what_it_left_out(
    mvpsp: Path, tmp_path: Path, capsys
) -> None:  # type: ignore[no-untyped-def]
    csv = tmp_path / "res.csv"
    rc = main(
        ["predict", "--dataset", str(mvpsp), "--split", SPLIT, "--masks", "gt"]
        + ["--limit", "1", "--no-verify", "--out", str(csv), "--quiet"]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "2 multi-view samples of cameras 0,1,2,3,4,5 (complete); 6 of 18 images left out" in out
    scenes = {int(line.split(",")[0]) for line in csv.read_text().splitlines()[1:]}
    assert scene_id_of(0, 5) in scenes  # (b) the head-mounted camera is used, not skipped


def test_help_shows_the_camera_default(capsys) -> None:  # type: ignore[no-untyped-def]
    for cmd in ("predict", "eval", "track"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "default: every camera of the dataset's split" in text
        assert "--min-views" in text


def test_predict_with_a_rig_file_on_orx(mvpsp: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """A rig file (the static OR-X cameras, as `toolsight rig import` writes it) in place of
    scene_camera.json: predict runs on it and its poses match the GT as with the dataset's."""
    from toolsight.eval.evaluate import evaluate_poses
    from toolsight.rig import Rig, write_rig

    ds = BopMultiViewDataset(mvpsp, "test_orx")
    rig = write_rig(
        tmp_path / "rig.json",
        Rig({c: ds.camera(scene_id_of(0, c), 0) for c in ds.cameras()}),
    )
    csv = tmp_path / "res.csv"
    rc = main(
        ["predict", "--dataset", str(mvpsp), "--split", "test_orx", "--rig", str(rig)]
        + ["--masks", "gt", "--limit", "1", "--no-verify", "--out", str(csv), "--quiet"]
    )
    assert rc == 0
    assert "cameras 0,1,2,3,7 (complete)" in capsys.readouterr().out
    report = evaluate_poses(BopMultiViewDataset(mvpsp, "test_orx"), csv)
    assert report.overall.n_estimates > 0 and report.overall.add_s_mm.median < 5.0
