"""Exports: poses as 4x4 / R|t / quaternion + metres (toolsight.export), and the BOP19 CSV and
BOP22 COCO JSON files checked the way the BOP toolkit reads them.

bop_toolkit is not installable here; `_bop_load_bop_results`, `_bop_check_bop_results` and
`_bop_check_coco_results` restate the checks of `bop_toolkit_lib.inout.load_bop_results`,
`check_bop_results` and `check_coco_results` (version "bop19" / "bop22", ann_type "segm").
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pycocotools import mask as mask_utils
from scipy.spatial.transform import Rotation

from toolsight.data.bop import MultiViewSample
from toolsight.eval.bop_results import PoseEstimate, write_bop_csv
from toolsight.eval.coco_results import Detection, bbox_from_mask, write_coco_json
from toolsight.export import (
    QUATERNION_ORDER,
    R_from_quaternion_xyzw,
    T_from_quaternion_xyzw_m,
    pose_record,
    poses_document,
    quaternion_xyzw_from_R,
    write_poses_json,
)
from toolsight.geometry.se3 import make_T, random_rotation, rotation_exp
from toolsight.pose.types import PoseResult, PoseStatus
from toolsight.predict import PredictionRun, SampleResult, poses_to_estimates
from toolsight.versions import library_versions

# --- BOP toolkit loaders, restated --------------------------------------------------------------


def _bop_load_bop_results(path: Path) -> list[dict]:  # type: ignore[type-arg]
    header = "scene_id,im_id,obj_id,score,R,t,time"
    results = []
    with open(path) as f:
        for line_id, line in enumerate(f, start=1):
            if line_id == 1 and header in line:
                continue
            elems = line.split(",")
            if len(elems) != 7:
                raise ValueError(f"A line does not have 7 comma-sep. elements: {line}")
            results.append(
                {
                    "scene_id": int(elems[0]),
                    "im_id": int(elems[1]),
                    "obj_id": int(elems[2]),
                    "score": float(elems[3]),
                    "R": np.array(list(map(float, elems[4].split())), np.float64).reshape((3, 3)),
                    "t": np.array(list(map(float, elems[5].split())), np.float64).reshape((3, 1)),
                    "time": float(elems[6]),
                }
            )
    return results


def _bop_check_bop_results(path: Path) -> tuple[bool, str]:
    try:
        results = _bop_load_bop_results(path)
    except Exception as e:  # noqa: BLE001 - as the toolkit
        return False, f"Error when loading BOP results: {e}"
    times: dict[str, float] = {}
    for r in results:
        key = f"{r['scene_id']:06d}_{r['im_id']:06d}"
        if key in times and abs(times[key] - r["time"]) > 0.001:
            return False, f"running time differs within scene {r['scene_id']} image {r['im_id']}"
        times.setdefault(key, r["time"])
    return True, "OK"


def _bop_check_coco_results(path: Path) -> tuple[bool, str]:
    def keys_to_int(x: dict) -> dict:  # type: ignore[type-arg]
        return {int(k) if k.lstrip("-").isdigit() else k: v for k, v in x.items()}

    with open(path) as f:
        results = json.load(f, object_hook=keys_to_int)
    try:
        for r in results:
            for k in ("scene_id", "image_id", "category_id", "score"):
                assert k in r, f"{k} key missing"
            assert isinstance(r["scene_id"], int)
            assert isinstance(r["image_id"], int)
            assert isinstance(r["category_id"], int)
            assert isinstance(r["score"], float)
            if "bbox" in r:
                assert isinstance(r["bbox"], list)
            if "segmentation" in r:
                assert isinstance(r["segmentation"], dict), "Segmentation not in RLE format!"
                assert "counts" in r["segmentation"], "Incorrect RLE format!"
                assert "size" in r["segmentation"], "Incorrect RLE format!"
            if "time" in r:
                assert isinstance(r["time"], float | int)
    except AssertionError as msg:
        return False, f"Error when checking keys and types: {msg}"
    return True, "OK"


# --- fixtures ------------------------------------------------------------------------------------


def _run() -> PredictionRun:
    rng = np.random.default_rng(3)
    sample = MultiViewSample(2, 0, {0: (2000, 5), 1: (2001, 5)})
    T_cw = {0: np.eye(4), 1: make_T(rotation_exp(np.array([0.0, 0.5, 0.0])), [100.0, 0, 0])}
    poses = []
    for obj_id, status in ((3, PoseStatus.OK), (5, PoseStatus.NOT_CONVERGED)):
        T = make_T(random_rotation(rng), rng.uniform(-50, 50, 3) + [0, 0, 600])
        poses.append(
            PoseResult(obj_id, T, {c: T_cw[c] @ T for c in T_cw}, 0.5, 0.8, 0.1, {}, 2, status)
        )
    poses[0] = replace(
        poses[0],
        confidence=0.6,
        verification={"image_confidence": 0.9},
        contour_residual_px={0: 0.4, 1: 2.5},
        expected_error_mm=1.8,
    )
    nan = np.full((4, 4), np.nan)
    poses.append(
        PoseResult(7, nan, {0: nan, 1: nan}, np.nan, np.nan, np.nan, {}, 0, PoseStatus.REJECTED)
    )
    run = PredictionRun()
    run.samples.append(SampleResult(sample, poses, 1.25))
    run.estimates = poses_to_estimates(sample, poses, 1.25)
    return run


# --- quaternions ---------------------------------------------------------------------------


def test_quaternion_round_trip_and_order() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        R = random_rotation(rng)
        q = quaternion_xyzw_from_R(R)
        assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        assert np.allclose(R_from_quaternion_xyzw(q), R, atol=1e-12)
        assert np.allclose(R_from_quaternion_xyzw(-3.0 * q), R, atol=1e-12)  # sign, scale
    # 90 deg about z: (x, y, z, w) = (0, 0, sin 45, cos 45), scalar last as in ROS
    Rz = rotation_exp(np.array([0.0, 0.0, np.pi / 2]))
    assert np.allclose(quaternion_xyzw_from_R(Rz), [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    assert np.allclose(quaternion_xyzw_from_R(np.eye(3)), [0, 0, 0, 1])
    # Hamilton product convention: q(a) q(b) is the quaternion of R(a) R(b)
    Ra, Rb = random_rotation(rng), random_rotation(rng)
    qa, qb = quaternion_xyzw_from_R(Ra), quaternion_xyzw_from_R(Rb)
    x1, y1, z1, w1 = qa
    x2, y2, z2, w2 = qb
    prod = np.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )
    assert np.allclose(R_from_quaternion_xyzw(prod), Ra @ Rb, atol=1e-12)
    assert "x,y,z,w" in QUATERNION_ORDER


def test_pose_record_units_and_ros_fields() -> None:
    T = make_T(rotation_exp(np.array([0.1, -0.2, 0.3])), [12.5, -40.0, 750.0])
    rec = pose_record(T)
    assert np.allclose(rec["matrix_4x4_mm"], T)
    assert np.allclose(rec["R"], T[:3, :3]) and np.allclose(rec["t_mm"], T[:3, 3])
    assert np.allclose(rec["t_m"], [0.0125, -0.04, 0.75])
    ros = rec["ros_pose"]
    assert [ros["position"][k] for k in "xyz"] == pytest.approx([0.0125, -0.04, 0.75])
    q = [ros["orientation"][k] for k in "xyzw"]
    assert q == pytest.approx(rec["quaternion_xyzw"])
    assert np.allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3])  # scipy: x, y, z, w too
    assert np.allclose(T_from_quaternion_xyzw_m(q, rec["t_m"]), T)
    json.dumps(rec, allow_nan=False)


def test_bad_poses_name_the_argument() -> None:
    with pytest.raises(ValueError, match="T_mm"):
        pose_record(np.eye(3))
    bad = np.eye(4)
    bad[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="rotation"):
        pose_record(bad)
    with pytest.raises(ValueError, match="q must"):
        R_from_quaternion_xyzw([0, 0, 0, 0])
    with pytest.raises(ValueError, match="t_m"):
        T_from_quaternion_xyzw_m([0, 0, 0, 1], [1, 2])


def test_poses_json_document(tmp_path: Path) -> None:
    run = _run()
    path = tmp_path / "poses.json"
    write_poses_json(path, run, {3: "scalpel"})
    doc = json.loads(path.read_text())
    assert doc["format"] == "toolsight-poses/1" and "x,y,z,w" in doc["quaternion_order"]
    assert doc["versions"] == library_versions()  # the writer's numpy, opencv, ... versions
    (s,) = doc["samples"]
    assert (s["recording"], s["index"], s["images"]) == (2, 0, {"0": [2000, 5], "1": [2001, 5]})
    ok, nc, rej = s["instances"]
    assert (ok["name"], ok["status"], nc["status"], rej["status"]) == (
        "scalpel",
        "ok",
        "not_converged",
        "rejected",
    )
    assert rej["T_world_from_obj"] is None and rej["score"] is None
    # the residuals behind the reported confidence; null where there are none
    assert (ok["confidence"], ok["image_confidence"], ok["expected_error_mm"]) == (0.6, 0.9, 1.8)
    assert ok["residual_px"] == {"0": 0.4, "1": 2.5}
    assert (rej["expected_error_mm"], rej["image_confidence"], rej["residual_px"]) == (
        None,
        None,
        {},
    )
    p = run.samples[0].poses[0]
    assert np.allclose(ok["T_world_from_obj"]["matrix_4x4_mm"], p.T_world_from_obj)
    for c in (0, 1):
        rec = ok["T_cam_from_obj"][str(c)]
        T = T_from_quaternion_xyzw_m(rec["quaternion_xyzw"], rec["t_m"])
        assert np.allclose(T, p.T_cam_from_obj[c], atol=1e-9)
    assert poses_document(PredictionRun())["samples"] == []


# --- BOP formats ----------------------------------------------------------------------------


def test_bop19_csv_is_accepted_by_the_toolkit_loader(tmp_path: Path) -> None:
    run = _run()
    path = tmp_path / "toolsight_mvpsp-test.csv"
    write_bop_csv(path, run.estimates)
    assert _bop_check_bop_results(path) == (True, "OK")
    loaded = _bop_load_bop_results(path)
    assert len(loaded) == len(run.estimates) == 4  # 2 poses x 2 images, rejected left out
    for r, e in zip(loaded, run.estimates, strict=True):
        assert (r["scene_id"], r["im_id"], r["obj_id"]) == (e.scene_id, e.im_id, e.obj_id)
        assert np.allclose(r["R"], e.T_cam_from_obj[:3, :3], atol=0)  # repr: exact floats
        assert np.allclose(r["t"].ravel(), e.T_cam_from_obj[:3, 3], atol=0)
        assert r["time"] == pytest.approx(1.25)
    # the checks can fail: differing times within an image, a short line
    bad = [PoseEstimate(1, 0, 1, 1.0, np.eye(4), 1.0), PoseEstimate(1, 0, 2, 1.0, np.eye(4), 2.0)]
    write_bop_csv(path, bad)
    assert not _bop_check_bop_results(path)[0]
    path.write_text(path.read_text() + "1,2,3\n")
    assert "7 comma-sep" in _bop_check_bop_results(path)[1]


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools decode under NumPy 2
def test_bop22_coco_json_is_accepted_by_the_toolkit_checker(tmp_path: Path) -> None:
    mask = np.zeros((30, 40), bool)
    mask[5:20, 8:30] = True
    dets = [
        Detection(2000, 5, 3, 1.0, bbox_from_mask(mask), mask, 0.5),  # score 1.0: still a float
        Detection(2001, 5, 5, 0.25, (1.0, 2.0, 3.0, 4.0), None, -1.0),
    ]
    path = tmp_path / "toolsight_mvpsp-test.json"
    write_coco_json(path, dets)
    assert _bop_check_coco_results(path) == (True, "OK")
    loaded = json.loads(path.read_text())
    seg = loaded[0]["segmentation"]
    back = mask_utils.decode({"size": seg["size"], "counts": seg["counts"].encode()})
    assert np.array_equal(back.astype(bool), mask)
    assert loaded[0]["bbox"] == [8.0, 5.0, 21.0, 14.0]
    # the checker rejects what it should: an int score
    loaded[1]["score"] = 1
    path.write_text(json.dumps(loaded))
    assert not _bop_check_coco_results(path)[0]
