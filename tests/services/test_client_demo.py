"""services/client.py request encoding and the `toolsight demo --via-services` wiring."""

from __future__ import annotations

import io
import json
import socket
import subprocess
import sys
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest

from services.client import GatewayClient, estimate_parts, instrument_metadata, pose_matrix
from services.demo import print_result, results_to_detections, results_to_estimates
from services.gateway.schemas import EstimateRequest, InstrumentMetadata
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import SynthConfig, generate_dataset

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> BopMultiViewDataset:
    root = tmp_path_factory.mktemp("client") / "ds"
    config = SynthConfig(
        recordings=1, frames=1, width=160, height=120, seed=3, instruments=("scalpel", "awl")
    )
    generate_dataset(root, config)
    return BopMultiViewDataset(root, "test")


def test_estimate_parts_send_the_stored_files_and_valid_views(
    dataset: BopMultiViewDataset,
) -> None:
    (sample,) = dataset.multiview_samples()
    request, files = estimate_parts(dataset, sample, options={"refine": False}, job_id="j-1")
    parsed = EstimateRequest.model_validate(request)  # the gateway's own model accepts it
    assert [v.cam_id for v in parsed.views] == sample.cam_ids
    assert parsed.options.refine is False and parsed.options.use_depth is True
    assert parsed.job_id == "j-1"
    parts = dict(files)
    for cam_id, (scene_id, im_id) in sample.images.items():
        rgb, depth = dataset.rgb_path(scene_id, im_id), dataset.depth_path(scene_id, im_id)
        assert rgb is not None and depth is not None
        assert parts[f"rgb_{cam_id}"][1] == rgb.read_bytes()
        assert parts[f"depth_{cam_id}"][1] == depth.read_bytes()
        view = next(v for v in request["views"] if v["cam_id"] == cam_id)
        cam = dataset.camera(scene_id, im_id)
        np.testing.assert_array_equal(view["T_cam_from_world"], cam.T_cam_from_world)
        np.testing.assert_array_equal(view["K"], cam.K)
        assert view["depth_scale"] == dataset.image_info(scene_id, im_id).depth_scale
    rgb_only, files = estimate_parts(dataset, sample, use_depth=False)
    assert not [n for n, _ in files if n.startswith("depth_")]
    assert rgb_only["options"]["use_depth"] is False


def test_instrument_metadata_keeps_the_dataset_frame_and_symmetries(
    dataset: BopMultiViewDataset,
) -> None:
    for obj_id, info in dataset.models_info().items():
        meta = InstrumentMetadata.model_validate(instrument_metadata(obj_id, "x", info))
        assert meta.obj_id == obj_id and meta.units == "mm" and meta.center is False
        assert len(meta.symmetries_discrete) == len(info.symmetries_discrete)
        assert len(meta.symmetries_continuous) == len(info.symmetries_continuous)


def test_register_sends_the_mesh_with_its_texture(dataset: BopMultiViewDataset) -> None:
    seen: dict[str, object] = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["auth"] = request.headers.get("authorization")
        body = request.read()
        boundary = request.headers["content-type"].split("boundary=")[1].encode()
        for part in body.split(b"--" + boundary):
            if b'name="metadata"' in part:
                seen["metadata"] = json.loads(part.split(b"\r\n\r\n", 1)[1].rsplit(b"\r\n", 1)[0])
            if b'name="mesh"' in part:
                data = part.split(b"\r\n\r\n", 1)[1].rsplit(b"\r\n", 1)[0]
                seen["names"] = sorted(zipfile.ZipFile(io.BytesIO(data)).namelist())
        return httpx.Response(202, json={"id": "ins_1", "status": "pending"})

    key = "estimate-key-0123456789"
    client = GatewayClient("http://gw", api_key=key, transport=httpx.MockTransport(handler))
    obj_id = min(dataset.models_info())
    out = client.register_instrument(dataset.model_path(obj_id), {"name": "a", "units": "mm"})
    assert out["id"] == "ins_1"
    stem = f"obj_{obj_id:06d}"
    assert seen["names"] == [f"{stem}.ply", f"{stem}.png"]
    assert seen["metadata"] == {"name": "a", "units": "mm", "mesh_file": f"{stem}.ply"}
    assert seen["auth"] == f"Bearer {key}"


def test_results_become_bop_rows_per_image(dataset: BopMultiViewDataset) -> None:
    (sample,) = dataset.multiview_samples()
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 300.0]
    pose = {"matrix": T.tolist()}
    inst = {
        "obj_id": 3,
        "status": "ok",
        "score": 0.5,
        "T_world_from_obj": pose,
        "views": [{"cam_id": c, "T_cam_from_obj": pose} for c in sample.cam_ids[:2]],
    }
    rejected = {**inst, "status": "rejected"}
    verified = {**inst, "confidence": 0.75}
    result = {"instances": [inst, rejected, verified], "timings_s": {"total": 1.5}}
    rows = results_to_estimates([sample], [result])
    images = [sample.images[c] for c in sample.cam_ids[:2]]
    assert [(r.scene_id, r.im_id) for r in rows] == images * 2  # only the ok poses
    assert all(r.obj_id == 3 and r.time_s == 1.5 for r in rows)
    assert [r.score for r in rows] == [0.5, 0.5, 0.75, 0.75]  # the confidence, else the score
    np.testing.assert_array_equal(rows[0].T_cam_from_obj, T)
    assert np.isnan(pose_matrix(None)).all()


def _answer(name: str, status: str, instance_id: int | None, conf: float) -> dict[str, object]:
    return {
        "instrument_id": f"ins_{name}",
        "obj_id": len(name),
        "name": name,
        "status": status,
        "instance_id": instance_id,
        "confidence": conf,
        "reason": "" if status == "ok" else "why",
    }


def test_print_result_shows_only_the_ok_answers(capsys: pytest.CaptureFixture[str]) -> None:
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 300.0]
    view = {"cam_id": 0, "T_cam_from_obj": {"matrix": T.tolist()}}
    inst = {"name": "scalpel", "status": "ok", "T_world_from_obj": {"matrix": T.tolist()}}
    rejected = {**inst, "name": "awl", "status": "rejected"}
    result = {
        "job_id": "j",
        "timings_s": {"total": 1.0},
        "instances": [{**rejected, "views": [view]}, {**inst, "views": [view, view]}],
        "answers": [
            _answer("awl", "rejected", 0, 0.2),
            _answer("scalpel", "ok", 1, 0.93),
            _answer("forceps", "absent", None, 0.0),
        ],
    }
    print_result(result, "frame")
    lines = capsys.readouterr().out.strip().splitlines()
    assert "confidence" in lines[1]
    (row,) = [ln for ln in lines[2:] if not ln.strip().startswith("not in view")]
    # views 2, residual unknown, confidence 0.93 (the in-process demo's table)
    assert row.split()[:2] == ["scalpel", "ok"] and row.split()[-3:] == ["2", "n/a", "0.93"]
    assert lines[-1].strip() == "not in view: 2 (absent 1: forceps; rejected 1: awl)"


def test_detections_are_the_reported_masks_scored_with_the_confidence(
    dataset: BopMultiViewDataset,
) -> None:
    from toolsight.eval.coco_results import encode_rle

    (sample,) = dataset.multiview_samples()
    mask = np.zeros((120, 160), bool)
    mask[10:20, 30:50] = True
    rle = encode_rle(mask)
    v = {"cam_id": sample.cam_ids[0], "mask_rle": rle, "bbox_xywh": [30, 10, 20, 10]}
    inst = {"obj_id": 3, "detection_score": 0.9, "confidence": 0.5}
    result = {
        "instances": [
            {
                **inst,
                "status": "ok",
                "views": [{**v, "detection_score": 0.8}, {**v, "mask_rle": None}],
            },
            {**inst, "status": "rejected", "views": [v]},
            {**inst, "confidence": None, "views": [v]},  # tracked or unverified
        ]
    }
    a, b, c = results_to_detections([sample], [result])
    # verified masks rank first (0.5 + 0.5 x score x confidence), the others keep their order
    assert a.score == pytest.approx(0.5 + 0.5 * 0.8 * 0.5)
    assert b.score == pytest.approx(0.5 * 0.9) and c.score == pytest.approx(0.5 * 0.9)
    assert a.bbox_xywh == (30.0, 10.0, 19.0, 9.0)  # BOP convention, from the mask
    assert (a.scene_id, a.im_id) == sample.images[sample.cam_ids[0]]


def test_demo_via_services_reports_an_unreachable_gateway(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    proc = subprocess.run(
        [sys.executable, "-m", "toolsight.cli", "demo", "--via-services", "--out", str(tmp_path)]
        + ["--frames", "1", "--width", "160", "--height", "120"]
        + ["--gateway", f"http://127.0.0.1:{port}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert f"127.0.0.1:{port}" in proc.stderr and "toolsight demo: error" in proc.stderr


def _is_png(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG file that decodes; fails the test otherwise."""
    import cv2

    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, f"{path} does not decode"
    return int(img.shape[1]), int(img.shape[0])


def test_demo_via_services_writes_the_gateway_overlays_and_the_plots(
    tmp_path: Path, redis_server: object
) -> None:
    """The README demo end to end (`toolsight demo --via-services`, small and fast): the stack
    is started by the demo itself, each view's overlay comes from the gateway, plots are
    written as by the in-process demo."""
    import importlib.util
    import os

    out = tmp_path / "demo"
    env = {**os.environ, "TOOLSIGHT_TEMPLATE_VIEWS": "42"}
    # the 3D view where the rerun extra is installed (tests/test_rerun_view.py reads it back)
    view = out / "view.rrd" if importlib.util.find_spec("rerun") else None
    proc = subprocess.run(
        [sys.executable, "-m", "services.demo", "--out", str(out), "--frames", "1"]
        + ["--width", "160", "--height", "120", "--redis-url", redis_server.url]  # type: ignore[attr-defined]
        + (["--rerun", str(view)] if view is not None else []),
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = json.loads((out / "services_results.json").read_text())
    assert len(results) == 1 and results[0]["instances"]
    answers = results[0]["answers"]
    assert {a["status"] for a in answers} <= {"ok", "rejected", "absent"}
    ok = [a["name"] for a in answers if a["status"] == "ok"]
    for name in ok:  # the pose table lists exactly the ok answers
        assert any(ln.split()[:2] == [name, "ok"] for ln in proc.stdout.splitlines()), name
    gone = [a for a in answers if a["status"] != "ok"]
    assert ("not in view: " in proc.stdout) == bool(gone)
    dataset = BopMultiViewDataset(out / "dataset", "test")
    (sample,) = dataset.multiview_samples()
    overlays = out / "overlays"
    assert _is_png(overlays / "sample_000_000.png")[0] > 160  # the mosaic of the 5 views
    import cv2

    for cam_id in sample.cam_ids:
        path = overlays / f"sample_000_000_cam{cam_id}.png"
        assert _is_png(path) == (160, 120)
        rgb_path = dataset.rgb_path(*sample.images[cam_id])
        assert rgb_path is not None
        drawn = cv2.imread(str(path)).astype(int) - cv2.imread(str(rgb_path)).astype(int)
        assert (np.abs(drawn).max(axis=2) > 40).mean() > 0.002, f"cam {cam_id}: nothing drawn"
    for name in ("add_cdf.png", "per_instrument.png", "ap_vs_iou.png"):
        _is_png(out / "plots" / name)
    assert json.loads((out / "detections.json").read_text()), "COCO detections are written"
    assert "overlays:" in proc.stdout and "plots:" in proc.stdout
    if view is not None:
        from rerun.chunk import RrdReader

        entities = {str(c.entity_path) for c in RrdReader(view).stream()}
        assert {f"/world/cam{c}/image/rgb" for c in sample.cam_ids} <= entities, entities
        posed = [i for i in results[0]["instances"] if i["T_world_from_obj"] is not None]
        finals = {e for e in entities if e.endswith("/final/mesh")}
        assert len(finals) == len(posed), (finals, len(posed))
        assert f"3D view of 1 frame sets: {view}" in proc.stdout
