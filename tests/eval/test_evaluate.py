"""Dataset-level evaluation on a tiny dataset written with `BopMultiViewWriter`.

Acceptance checks: a CSV made from GT gives ADD = 0 and recall 1.0; GT perturbed by 2° and 3 mm
gives Δt = 3 mm and ΔR = 2°; GT masks submitted as detections give AP = 1.0.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh

from tests.eval._tiny import (
    BOX,
    CYL,
    TWO_BOXES,
    box_and_cylinder,
    keep_a_few,
    two_boxes,
    write_box_and_cylinder,
)
from toolsight.data.bop import BopMultiViewDataset, scene_id_of
from toolsight.eval.bop_results import PoseEstimate, write_bop_csv
from toolsight.eval.coco_results import Detection, bbox_from_mask, write_coco_json
from toolsight.eval.evaluate import (
    DetectionReport,
    EvalDataset,
    PoseEvalConfig,
    PoseReport,
    evaluate_detections,
    evaluate_poses,
    format_report,
    load_model_points,
    report_to_dict,
    report_to_json,
)
from toolsight.geometry.se3 import make_T, rotation_exp

REC = 3
N_INSTANTS = 2
LOW_VIS = (2, 1)  # (camera, instant) where the cylinder is almost fully occluded


def _hide(t: int, c: int, visib: list[np.ndarray]) -> None:
    if t == 0:  # an occluder hides the right half of the box
        xs = np.nonzero(visib[0].any(axis=0))[0]
        visib[0][:, (xs[0] + xs[-1]) // 2 :] = False
    if (c, t) == LOW_VIS:  # keep ~5% of the cylinder visible
        visib[1] = keep_a_few(visib[1])


@dataclass
class Tiny:
    root: Path
    gt: dict[tuple[int, int], list[tuple[int, np.ndarray]]]  # (scene, im) -> (obj, T_cam_from_obj)
    masks_visib: dict[tuple[int, int], list[np.ndarray]]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Tiny:
    root = tmp_path_factory.mktemp("tiny_bop")
    written = write_box_and_cylinder(root, REC, N_INSTANTS, box_and_cylinder(), _hide)
    gt = {k: poses for k, (poses, _) in written.items()}
    return Tiny(root, gt, {k: visib for k, (_, visib) in written.items()})


def _gt_estimates(tiny: Tiny, score: float = 1.0) -> list[PoseEstimate]:
    return [
        PoseEstimate(s, i, o, score, T, 0.5) for (s, i), poses in tiny.gt.items() for o, T in poses
    ]


N_TARGETS = 3 * N_INSTANTS * 2 - 1  # 3 cameras, 2 objects, one GT below visib_fract 0.1


def test_dataset_satisfies_protocol(tiny: Tiny) -> None:
    ds: EvalDataset = BopMultiViewDataset(tiny.root)
    assert len(ds.multiview_samples(None)) == N_INSTANTS
    info = BopMultiViewDataset(tiny.root).gt(scene_id_of(REC, LOW_VIS[0]), LOW_VIS[1])[1].info
    assert info is not None and info.visib_fract < 0.1


def test_gt_as_estimates_gives_zero_error_and_full_recall(tiny: Tiny, tmp_path: Path) -> None:
    csv = tmp_path / "gt.csv"
    write_bop_csv(csv, _gt_estimates(tiny))
    r = evaluate_poses(BopMultiViewDataset(tiny.root), csv)
    assert r.n_images == 3 * N_INSTANTS
    o = r.overall
    assert (o.n_targets, o.n_missing, o.n_estimates) == (N_TARGETS, 0, 3 * N_INSTANTS * 2)
    assert o.add_s_mm.mean == pytest.approx(0.0, abs=1e-9)
    assert o.dt_mm.mean == pytest.approx(0.0, abs=1e-9)
    assert o.dr_deg.mean == pytest.approx(0.0, abs=1e-4)
    assert o.recall_add == 1.0 and o.recall_mm_deg == 1.0
    assert set(r.per_object) == {BOX, CYL}
    assert r.per_object[CYL].n_targets == 3 * N_INSTANTS - 1
    assert all(not t.missing for t in r.targets)
    # The low-visibility GT is a target when the threshold allows it.
    r0 = evaluate_poses(
        BopMultiViewDataset(tiny.root), csv, config=PoseEvalConfig(visib_fract_min=0.0)
    )
    assert r0.overall.n_targets == N_TARGETS + 1


def test_perturbed_gt_gives_the_perturbation(tiny: Tiny) -> None:
    # Object-frame rotation of 2 deg about x (perpendicular to the cylinder's symmetry axis, so
    # the symmetry cannot absorb it) and 3 mm along a camera-frame direction.
    dR = make_T(rotation_exp(np.radians([2.0, 0.0, 0.0])), np.zeros(3))
    d = np.array([1.0, -2.0, 2.0]) / 3.0 * 3.0
    ests = []
    for e in _gt_estimates(tiny):
        T = e.T_cam_from_obj @ dR
        T[:3, 3] += d
        ests.append(PoseEstimate(e.scene_id, e.im_id, e.obj_id, e.score, T))
    r = evaluate_poses(BopMultiViewDataset(tiny.root), ests)
    for s in [r.overall, *r.per_object.values()]:
        assert s.dt_mm.mean == pytest.approx(3.0, abs=1e-9)
        assert s.dt_mm.median == pytest.approx(3.0, abs=1e-9)
        assert s.dt_mm.std == pytest.approx(0.0, abs=1e-9)
        assert s.dr_deg.mean == pytest.approx(2.0, abs=1e-6)
        assert s.dr_deg.median == pytest.approx(2.0, abs=1e-6)
        assert s.recall_mm_deg == 1.0
        assert s.add_s_mm.mean > 0.0
    assert r.per_object[BOX].add_s_mm.mean > 3.0  # ADD of a rotated + translated box
    # 6 mm and 2 deg fails the 5 mm / 5 deg test everywhere.
    far = [
        PoseEstimate(
            e.scene_id,
            e.im_id,
            e.obj_id,
            1.0,
            make_T(e.T_cam_from_obj[:3, :3], e.T_cam_from_obj[:3, 3] + 2 * d),
        )
        for e in ests
    ]
    assert evaluate_poses(BopMultiViewDataset(tiny.root), far).overall.recall_mm_deg == 0.0


def test_symmetric_object_uses_adds_and_symmetric_rotation(tiny: Tiny) -> None:
    spin = make_T(rotation_exp(np.radians([0.0, 0.0, 90.0])), np.zeros(3))
    ests = [
        PoseEstimate(
            e.scene_id,
            e.im_id,
            e.obj_id,
            1.0,
            e.T_cam_from_obj @ spin if e.obj_id == CYL else e.T_cam_from_obj,
        )
        for e in _gt_estimates(tiny)
    ]
    r = evaluate_poses(BopMultiViewDataset(tiny.root), ests)
    cyl = r.per_object[CYL]
    assert cyl.dr_deg.mean < 0.6  # symmetry discretisation step / 2
    assert cyl.add_s_mm.mean < 0.01  # 90 deg maps the 48-gon's vertices onto vertices
    assert cyl.recall_add == 1.0 and cyl.recall_mm_deg == 1.0


def test_missing_and_duplicate_estimates(tiny: Tiny) -> None:
    ests = _gt_estimates(tiny, score=0.8)
    dropped = next(e for e in ests if e.obj_id == BOX)
    ests.remove(dropped)
    wrong = make_T(np.eye(3), [0.0, 0.0, 500.0])
    # A lower-scored wrong duplicate is ignored; a wrong estimate on a non-evaluated image too.
    ests.append(PoseEstimate(ests[0].scene_id, ests[0].im_id, ests[0].obj_id, 0.1, wrong))
    ests.append(PoseEstimate(scene_id_of(REC + 1, 0), 0, BOX, 1.0, wrong))
    r = evaluate_poses(BopMultiViewDataset(tiny.root), ests)
    box = r.per_object[BOX]
    n_box = 3 * N_INSTANTS
    assert (box.n_targets, box.n_missing) == (n_box, 1)
    assert box.recall_add == pytest.approx((n_box - 1) / n_box)
    assert box.add_s_mm.n == n_box - 1 and box.add_s_mm.mean == pytest.approx(0.0, abs=1e-9)
    assert r.n_estimates_outside == 1
    assert r.overall.recall_mm_deg == pytest.approx((N_TARGETS - 1) / N_TARGETS)
    (t,) = [t for t in r.targets if t.missing]
    assert (t.scene_id, t.im_id, t.obj_id) == (dropped.scene_id, dropped.im_id, BOX)
    assert math.isinf(t.add_s_mm)
    # The same wrong duplicate with the higher score wins and fails.
    ests[-2] = PoseEstimate(ests[0].scene_id, ests[0].im_id, ests[0].obj_id, 0.9, wrong)
    r2 = evaluate_poses(BopMultiViewDataset(tiny.root), ests)
    assert r2.overall.recall_add == pytest.approx((N_TARGETS - 2) / N_TARGETS)


def test_cams_select_the_images(tiny: Tiny) -> None:
    r = evaluate_poses(BopMultiViewDataset(tiny.root), _gt_estimates(tiny), cams=[0, 1])
    assert r.n_images == 2 * N_INSTANTS and r.cams == (0, 1)
    assert r.overall.n_targets == 2 * N_INSTANTS * 2
    assert r.n_estimates_outside == N_INSTANTS * 2  # camera 2's estimates


def test_gt_masks_as_detections_give_ap_one(tiny: Tiny, tmp_path: Path) -> None:
    ds = BopMultiViewDataset(tiny.root)
    dets = []
    for (s, i), poses in tiny.gt.items():
        for k, (o, _) in enumerate(poses):
            if (s, i) == (scene_id_of(REC, LOW_VIS[0]), LOW_VIS[1]) and o == CYL:
                continue  # the ignored GT stays undetected
            amodal = ds.load_mask(s, i, k, visible=False)
            assert amodal is not None
            dets.append(
                Detection(s, i, o, 0.9, bbox_from_mask(amodal), tiny.masks_visib[(s, i)][k])
            )
    path = tmp_path / "dets.json"
    write_coco_json(path, dets)
    r = evaluate_detections(ds, path)
    assert r.mask is not None
    for ap in (r.mask, r.bbox):
        assert ap.ap == pytest.approx(1.0) and ap.ar == pytest.approx(1.0)
        assert (ap.n_gt, ap.n_ignored) == (N_TARGETS, 1)
        assert ap.per_class_ap == pytest.approx({BOX: 1.0, CYL: 1.0})
    # Boxes of the modal masks are wrong for the occluded box: bbox AP drops, mask AP does not.
    modal = [
        Detection(d.scene_id, d.im_id, d.obj_id, d.score, bbox_from_mask(m), m)
        for d, m in ((d, d.mask_array()) for d in dets)
        if m is not None
    ]
    assert len(modal) == len(dets)
    r2 = evaluate_detections(ds, modal)
    assert r2.mask is not None and r2.mask.ap == pytest.approx(1.0)
    assert r2.bbox.ap < 1.0
    # No detections at all.
    r3 = evaluate_detections(ds, [], cams=[0])
    assert r3.bbox.ap == 0.0 and r3.n_images == N_INSTANTS
    # bbox-only detections: mask AP is not computed, and the report says so.
    r4 = evaluate_detections(
        ds, [Detection(d.scene_id, d.im_id, d.obj_id, d.score, d.bbox_xywh) for d in dets]
    )
    assert r4.mask is None and r4.bbox.ap == pytest.approx(1.0)
    assert any("no segmentation" in n for n in r4.notes)
    assert "n/a" in format_report(r4)


def test_reports_format_and_json(tiny: Tiny) -> None:
    ds = BopMultiViewDataset(tiny.root)
    ests = _gt_estimates(tiny)[1:]
    r = evaluate_poses(ds, ests)
    text = format_report(r)
    lines = text.splitlines()
    assert lines[0].startswith(f"Pose evaluation: {3 * N_INSTANTS} images (cams all)")
    assert "ADD(-S) mm" in lines[1] and "5mm/5deg" in lines[1]
    row_all = next(line for line in lines if line.split()[0] == "all")
    assert row_all.split()[1:4] == [str(N_TARGETS), str(len(ests)), "1"]
    assert f"{(N_TARGETS - 1) / N_TARGETS:.3f}" in row_all
    d = json.loads(report_to_json(r, include_targets=True))
    assert d["kind"] == "pose"
    assert d["overall"]["n_targets"] == N_TARGETS and d["overall"]["n_missing"] == 1
    assert d["overall"]["recall_add"] == pytest.approx(r.overall.recall_add)
    assert d["per_object"][str(BOX)]["dt_mm"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert d["per_object"][str(BOX)]["add_threshold_mm"] == pytest.approx(
        0.1 * math.sqrt(40**2 + 20**2 + 10**2)
    )
    assert sum(t["missing"] for t in d["targets"]) == 1
    assert next(t for t in d["targets"] if t["missing"])["add_s_mm"] is None  # inf -> null
    assert d["overall"]["add_threshold_mm"] is None  # NaN -> null
    assert "targets" not in report_to_dict(r)

    dr = evaluate_detections(ds, [])
    assert isinstance(dr, DetectionReport) and isinstance(r, PoseReport)
    dtext = format_report(dr)
    assert dtext.startswith(f"Detection evaluation: {3 * N_INSTANTS} images")
    assert "mask" in dtext and "bbox" in dtext
    dd = json.loads(report_to_json(dr))
    assert dd["kind"] == "detection" and dd["mask"]["ap"] == 0.0 and dd["bbox"]["n_ignored"] == 1
    with pytest.raises(ValueError, match="PoseReport, DetectionReport or AnswerReport"):
        format_report("x")  # type: ignore[arg-type]


def test_load_model_points(tmp_path: Path) -> None:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    path = tmp_path / "m.ply"
    mesh.export(path)
    pts = load_model_points(path, max_points=100)
    assert pts.shape == (100, 3)
    np.testing.assert_array_equal(pts, load_model_points(path, max_points=100))
    assert np.allclose(np.linalg.norm(pts, axis=1), 10.0)
    assert load_model_points(path, max_points=10**6).shape == (len(mesh.vertices), 3)
    with pytest.raises(ValueError, match="max_points"):
        load_model_points(path, max_points=0)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="visib_fract_min"):
        PoseEvalConfig(visib_fract_min=-0.1)
    with pytest.raises(ValueError, match="max_model_points"):
        PoseEvalConfig(max_model_points=0)


def test_dataset_without_gt_info(tiny: Tiny, tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "no_info"
    shutil.copytree(tiny.root, root)
    for f in root.glob("test/*/scene_gt_info.json"):
        f.unlink()
    ds = BopMultiViewDataset(root)
    r = evaluate_poses(ds, _gt_estimates(tiny))
    assert r.overall.n_targets == N_TARGETS + 1  # without visib_fract every GT is a target
    assert all(t.visib_fract is None for t in r.targets)
    dets = [
        Detection(s, i, o, 0.9, bbox_from_mask(ds.load_mask(s, i, k, visible=False)), m)  # type: ignore[arg-type]
        for (s, i), poses in tiny.gt.items()
        for k, ((o, _), m) in enumerate(zip(poses, tiny.masks_visib[(s, i)], strict=True))
    ]
    dr = evaluate_detections(ds, dets)
    assert dr.mask is not None and dr.mask.ap == pytest.approx(1.0)
    assert dr.bbox.ap == pytest.approx(1.0) and dr.bbox.n_ignored == 0
    assert any("never ignored" in n for n in dr.notes)
    for f in root.glob("test/*/mask/*.png"):
        f.unlink()
    with pytest.raises(ValueError, match="no amodal mask"):
        evaluate_detections(ds, dets)


def test_several_instances_of_one_object_are_matched_greedily_by_error() -> None:
    T_a, T_b = TWO_BOXES
    ds = two_boxes((1000,))
    pts = {BOX: np.asarray(box_and_cylinder()[BOX].vertices)}
    ests = [
        PoseEstimate(1000, 0, BOX, 0.9, T_b),  # best score, matches the second instance
        PoseEstimate(1000, 0, BOX, 0.8, make_T(np.eye(3), [-49.0, 0.0, 400.0])),
        PoseEstimate(1000, 0, BOX, 0.1, T_a),  # beyond the 2 best: not used
    ]
    r = evaluate_poses(ds, ests, model_points=pts)
    by_idx = {t.gt_idx: t for t in r.targets}
    assert by_idx[1].add_s_mm == pytest.approx(0.0) and by_idx[1].score == 0.9
    assert by_idx[0].dt_mm == pytest.approx(1.0) and by_idx[0].score == 0.8
    assert (r.overall.n_targets, r.overall.n_estimates, r.overall.n_missing) == (2, 3, 0)
    # One estimate for two instances: one target is missing.
    r1 = evaluate_poses(ds, ests[1:2], model_points=pts)
    assert r1.overall.n_missing == 1 and r1.overall.recall_add == pytest.approx(0.5)
    assert [t.gt_idx for t in r1.targets if not t.missing] == [0]
    # No estimates at all: no model is needed.
    assert evaluate_poses(ds, []).overall.n_missing == 2
