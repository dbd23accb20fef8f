"""End to end through real processes: a private redis-server, every service as a uvicorn
process (two proposals replicas), the templates worker and two pipeline workers.

Registers the two instruments of a synthetic 5-view scene over HTTP, waits for ready, posts
the frame set and checks the result equals the in-process `toolsight.estimator.Estimator`'s
(detection, same template settings, same template cache, same options): the poses to 1e-6,
the verified statuses, confidences to 1e-6, the answers and the rendered masks of the `ok`
poses; that a frame set showing nothing answers absent or rejected for every instrument; that
both proposals replicas received work; that every job is processed exactly once (also when
retried with the same job id); and that bad input gets a 4xx naming the field (also a bad
`/v1/verify` payload).
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest

from tests.conftest import uncluttered
from tests.services.conftest import frameset_parts, model_zip
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import generate_dataset
from toolsight.eval.coco_results import decode_rle
from toolsight.render.base import Renderer
from toolsight.versions import library_versions

if TYPE_CHECKING:
    from services.common.codec import InstancePayload
    from tests.services.conftest import Processes, RedisServer, RunStack
    from toolsight.estimator import FrameSetEstimate
    from toolsight.pose.pipeline import PipelineConfig


TEMPLATE_VIEWS = 42


@dataclass
class Stack:
    gateway: str
    proposals: list[str]
    refinement: str
    procs: Processes
    namespace: str
    model_store: Path
    dataset: BopMultiViewDataset
    redis: RedisServer


def _make_dataset(out: Path) -> BopMultiViewDataset:
    """A 5-view synthetic scene with two registered instruments (scalpel, forceps)."""
    generate_dataset(out, uncluttered(("scalpel", "forceps"), seed=3))
    return BopMultiViewDataset(out)


@pytest.fixture(scope="module")
def stack(
    redis_server: RedisServer, tmp_path_factory: pytest.TempPathFactory, run_stack: RunStack
) -> Iterator[Stack]:
    env = {"TOOLSIGHT_TEMPLATE_VIEWS": str(TEMPLATE_VIEWS), "TOOLSIGHT_LOG_LEVEL": "INFO"}
    with run_stack("e2e", env, replicas={"proposals": 2}, pipeline_workers=2) as live:
        dataset = _make_dataset(tmp_path_factory.mktemp("scene"))  # while the processes start
        live.wait_ready()
        prop_urls = live.urls.by_app["proposals"]
        (refine_url,) = live.urls.by_app["refinement"]
        yield Stack(
            live.gateway,
            prop_urls,
            refine_url,
            live.procs,
            live.namespace,
            live.model_store,
            dataset,
            redis_server,
        )


def _register_all(stack: Stack) -> dict[int, str]:
    """Register every model of the dataset (idempotent per module); obj_id -> instrument id."""
    c = httpx.Client(base_url=stack.gateway, timeout=30)
    have = {m["obj_id"]: m["id"] for m in c.get("/v1/instruments").json()}
    for obj_id, info in sorted(stack.dataset.models_info().items()):
        if obj_id in have:
            continue
        bop = info.to_bop_dict()
        meta = {
            "name": f"obj_{obj_id:06d}",
            "units": "mm",
            "obj_id": obj_id,
            "center": False,  # keep the dataset's frame, like predict_dataset does
            "symmetries_discrete": bop.get("symmetries_discrete", []),
            "symmetries_continuous": bop.get("symmetries_continuous", []),
        }
        r = c.post(
            "/v1/instruments",
            files={"mesh": (f"obj_{obj_id:06d}.zip", model_zip(stack.dataset, obj_id))},
            data={"metadata": json.dumps(meta)},
        )
        assert r.status_code == 202, r.text
        acc = r.json()
        assert acc["obj_id"] == obj_id and acc["status"] == "pending"
        have[obj_id] = acc["id"]
    deadline = time.monotonic() + 180
    for iid in have.values():
        while True:
            info_ = c.get(f"/v1/instruments/{iid}").json()
            if info_["status"] in ("ready", "failed"):
                break
            assert time.monotonic() < deadline, f"{iid} stuck: {info_}\n{stack.procs.logs()}"
            time.sleep(0.2)
        assert info_["status"] == "ready", info_
        assert info_["progress"] == 1.0 and info_["models_info"]["diameter"] > 0
    return have


def _request_parts(
    dataset: BopMultiViewDataset, extra: dict[str, Any] | None = None
) -> tuple[dict[str, Any], dict[str, tuple[str, bytes]]]:
    views, files = frameset_parts(dataset)
    return {"views": views, **(extra or {})}, files


def _post(
    stack: Stack,
    path: str,
    req: dict[str, Any],
    files: dict[str, tuple[str, bytes]],
    timeout: float = 120,
) -> httpx.Response:
    return httpx.post(
        stack.gateway + path, data={"request": json.dumps(req)}, files=files, timeout=timeout
    )


@pytest.mark.slow
def test_estimate_through_services_equals_in_process(stack: Stack, renderer: Renderer) -> None:
    ids = _register_all(stack)
    order = [ids[o] for o in sorted(ids, reverse=True)]  # not the registry's order
    req, files = _request_parts(stack.dataset, {"options": {"instrument_ids": order}})
    r = _post(stack, "/v1/estimate", req, files)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["status"] == "done" and out["job_id"]
    for k in ("proposals", "association", "pose", "verification", "total"):
        assert out["timings_s"][k] >= 0
    assert 0 < out["timings_s"]["verification_compute"] <= out["timings_s"]["verification"]
    prov = out["provenance"]  # the worker process runs this venv: the same versions
    assert prov["libraries"] == library_versions() and prov["libraries"]["moderngl"]
    assert prov["gl_renderer"] and isinstance(prov["gl_renderer"], str)
    assert "VerifiedAcceptance(" in prov["config"]["acceptance"]
    expected = _in_process(stack, renderer)
    _assert_same_answers(out, expected, order)
    for g in out["instances"]:
        assert g["instrument_id"] == ids[g["obj_id"]]
        q = np.asarray(g["T_world_from_obj"]["quaternion_xyzw"])
        assert abs(np.linalg.norm(q) - 1) < 1e-9
        assert any(v["mask_rle"] is not None for v in g["views"])
        assert g["diagnostics"]["verification"]["n_seeing"] is not None


def _in_process(
    stack: Stack,
    renderer: Renderer,
    cams: list[int] | None = None,
    config: PipelineConfig | None = None,
) -> FrameSetEstimate:
    """`Estimator.estimate` of the scene's frame set with the services' settings (with
    `config.use_depth` False the frame set is loaded without depth, as the stages drop it)."""
    from toolsight.detection.pipeline import DetectionConfig
    from toolsight.detection.templates import TemplateConfig
    from toolsight.estimator import Estimator, EstimatorConfig
    from toolsight.pose.pipeline import PipelineConfig
    from toolsight.predict import load_dataset_instruments

    config = config or PipelineConfig()
    (sample,) = stack.dataset.multiview_samples(cams)
    with Estimator(
        load_dataset_instruments(stack.dataset),
        renderer,
        EstimatorConfig(pipeline=config),
        detection=DetectionConfig(templates=TemplateConfig(n_views=TEMPLATE_VIEWS)),
        cache_dir=stack.model_store / "templates",
    ) as est:
        found = est.estimate(stack.dataset.load_frameset(sample, depth=config.use_depth))
    assert found.poses, "the in-process pipeline found nothing: the comparison would be empty"
    return found


def _assert_same_answers(out: dict[str, Any], expected: FrameSetEstimate, order: list[str]) -> None:
    """The result equals the in-process estimate: the poses (1e-6), their verified status and
    confidence, the rendered masks of the ok poses, and the answers (in the request's order)."""
    got = out["instances"]
    assert [g["obj_id"] for g in got] == [p.obj_id for p in expected.poses]
    index = {id(inst): k for k, inst in enumerate(expected.instances)}
    for g, p, inst in zip(got, expected.poses, expected.posed, strict=True):
        assert g["status"] == p.status.value, (g["message"], p.message)
        assert g["message"] == p.message
        assert g["confidence"] == pytest.approx(p.confidence, abs=1e-6)
        assert g["score"] == pytest.approx(p.final_score, abs=1e-9)
        if p.status.value == "rejected" and g["T_world_from_obj"] is None:
            assert not np.all(np.isfinite(p.T_world_from_obj))
            continue
        np.testing.assert_allclose(
            g["T_world_from_obj"]["matrix"], p.T_world_from_obj, atol=1e-6, rtol=0
        )
        t_mm = g["T_world_from_obj"]["t_mm"]
        np.testing.assert_allclose(t_mm, p.T_world_from_obj[:3, 3], atol=1e-6, rtol=0)
        for v in g["views"]:
            np.testing.assert_allclose(
                v["T_cam_from_obj"]["matrix"], p.T_cam_from_obj[v["cam_id"]], atol=1e-6, rtol=0
            )
        # the 2D detections: rendered visible masks of an ok pose, else the proposals'
        k = index[id(inst)]
        masks = {d.cam_id: d.mask for d in expected.detections if d.instance == k}
        shown = {v["cam_id"]: v for v in g["views"] if v["mask_rle"] is not None}
        assert set(shown) == set(masks)
        for cam, v in shown.items():
            np.testing.assert_array_equal(decode_rle(v["mask_rle"]), masks[cam])
            assert v["detection_score"] == pytest.approx(inst.detection_score(cam), abs=1e-12)
            if p.status.value == "ok":  # the box of the rendered mask
                ys, xs = np.nonzero(masks[cam])
                x, y = int(xs.min()), int(ys.min())
                assert v["bbox_xywh"] == [x, y, int(xs.max()) - x + 1, int(ys.max()) - y + 1]
    by_obj = {a.obj_id: a for a in expected.answers}
    assert [a["instrument_id"] for a in out["answers"]] == order
    for a in out["answers"]:
        e = by_obj[a["obj_id"]]
        assert (a["status"], a["instance_id"], a["reason"]) == (e.status.value, e.pose, e.reason)
        assert a["confidence"] == pytest.approx(e.confidence, abs=1e-6)
        if a["status"] == "ok":
            assert got[a["instance_id"]]["obj_id"] == a["obj_id"]
            assert got[a["instance_id"]]["status"] == "ok"


def test_options_views_and_refine_off_match_in_process_and_use_both_replicas(
    stack: Stack, renderer: Renderer
) -> None:
    from toolsight.pose.pipeline import PipelineConfig

    ids = _register_all(stack)
    options = {"views": [0, 1, 3], "refine": False, "use_depth": False}
    req, files = _request_parts(stack.dataset, {"options": options})
    r = _post(stack, "/v1/estimate", req, files)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["diagnostics"]["cam_ids"] == [0, 1, 3]
    expected = _in_process(
        stack, renderer, cams=[0, 1, 3], config=PipelineConfig(refine=False, use_depth=False)
    )
    _assert_same_answers(out, expected, [a["instrument_id"] for a in out["answers"]])
    assert sorted(a["instrument_id"] for a in out["answers"]) == sorted(ids.values())
    served = set(out["diagnostics"]["proposals_served_by"].values())
    assert len(served) == 2, served
    for url in stack.proposals:
        text = httpx.get(url + "/metrics").text
        line = next(
            ln
            for ln in text.splitlines()
            if ln.startswith("toolsight_stage_items_total") and 'outcome="ok"' in ln
        )
        assert float(line.split()[-1]) >= 1


def test_a_frame_set_showing_nothing_answers_absent_or_rejected(stack: Stack) -> None:
    """Black images, no depth: no instrument is there, so none is ok, and the job is done."""
    import cv2

    ids = _register_all(stack)
    order = sorted(ids.values())
    req, files = _request_parts(stack.dataset, {"options": {"instrument_ids": order}})
    h, w = cv2.imdecode(np.frombuffer(files["rgb_0"][1], np.uint8), cv2.IMREAD_COLOR).shape[:2]
    black = cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))[1].tobytes()
    files = {n: (f[0], black) for n, f in files.items() if n.startswith("rgb_")}
    r = _post(stack, "/v1/estimate", req, files)
    assert r.status_code == 200, r.text
    out = r.json()
    assert [a["instrument_id"] for a in out["answers"]] == order
    for a in out["answers"]:
        assert a["status"] in ("absent", "rejected"), a
        assert a["reason"], a
        if a["status"] == "absent":
            assert a["instance_id"] is None and a["confidence"] == 0.0
        else:
            assert out["instances"][a["instance_id"]]["obj_id"] == a["obj_id"]
    assert all(g["status"] == "rejected" for g in out["instances"])


def _one_instance(obj_id: int) -> InstancePayload:
    """The payload of one instance of `obj_id` seen in camera 0 (a 20 x 10 px mask)."""
    from services.common.codec import instance_to_payload
    from toolsight.detection.types import Instance3D, Masklet

    mask = np.zeros((48, 64), bool)
    mask[10:20, 10:30] = True
    inst = Instance3D(obj_id, np.zeros(3), 0.5, {0: Masklet.from_mask(0, mask)})
    return instance_to_payload(inst)


def _stage_request(ids: dict[int, str], **fields: Any) -> dict[str, Any]:
    """The fields of a well-formed request of a refinement stage route for
    `_one_instance(min(ids))`, of a frame set never stored; `fields`: the route's own (its
    poses)."""
    instances = [_one_instance(min(ids))]
    return {
        "frameset_key": uuid.uuid4().hex,
        "instrument_ids": list(ids.values()),
        "instances": instances,
        **fields,
    }


def _assert_poses_must_align(
    post: Callable[[dict[str, Any]], httpx.Response], body: dict[str, Any], key: str, noun: str
) -> None:
    """422 naming the problem for: no `key`, none of them, or one of another obj_id."""
    obj = body["instances"][0]["obj_id"]
    r = post({k: v for k, v in body.items() if k != key})  # a missing field
    assert r.status_code == 422 and key in r.text, r.text
    r = post({**body, key: []})  # not aligned with the instances
    assert r.status_code == 422 and f"1 instances but 0 {noun}" in r.text, r.text
    r = post({**body, key: [{**body[key][0], "obj_id": obj + 100}]})
    assert r.status_code == 422 and f"instances[0].obj_id {obj} != {key}[0].obj_id" in r.text


def _refinement_post(stack: Stack, route: str) -> Callable[[dict[str, Any]], httpx.Response]:
    def post(body: dict[str, Any]) -> httpx.Response:
        return httpx.post(f"{stack.refinement}/v1/{route}", json=body, timeout=30)

    return post


def test_verify_refuses_a_bad_payload_with_422(stack: Stack) -> None:
    from services.common.codec import PosePayload, encode_array
    from services.common.stage_api import VerifyRequest

    ids = _register_all(stack)
    pose = PosePayload(
        obj_id=min(ids),
        T_world_from_obj=encode_array(np.eye(4)),
        T_cam_from_obj=[],
        coarse_score=0.5,
        final_score=0.5,
        score_margin=0.1,
        contour_residual_px=[],
        n_views=1,
        status="ok",
    )
    good = VerifyRequest(**_stage_request(ids, poses=[pose]))
    post = _refinement_post(stack, "verify")
    body = json.loads(good.model_dump_json())
    _assert_poses_must_align(post, body, "poses", "poses")
    r = post({**body, "poses": [{**body["poses"][0], "status": "fine"}]})
    assert r.status_code == 422, r.text
    r = post({**body, "frameset_key": "../x"})
    assert r.status_code == 422 and "frameset_key" in r.text, r.text
    r = post(body)  # well formed, but its frame set is not stored
    assert r.status_code == 410, r.text


def test_instruments_not_ready_are_left_out_with_the_reason(stack: Stack) -> None:
    from services.common.model_store import ModelStore

    ids = _register_all(stack)
    store = ModelStore(stack.model_store)
    victim = ids[max(ids)]
    store.update(victim, status="building")
    try:
        req, files = _request_parts(stack.dataset)  # no instrument_ids: every ready one
        r = _post(stack, "/v1/estimate", req, files)
        assert r.status_code == 200, r.text
        out = r.json()
        assert [x["instrument_id"] for x in out["left_out"]] == [victim]
        assert out["left_out"][0]["reason"] == "registration building"
        assert victim not in [a["instrument_id"] for a in out["answers"]]
        assert len(out["answers"]) == len(ids) - 1
        # naming it explicitly is an error that says so, not a silent omission
        req, files = _request_parts(stack.dataset, {"options": {"instrument_ids": [victim]}})
        r = _post(stack, "/v1/estimate", req, files)
        assert r.status_code == 409 and "building" in r.text, r.text
    finally:
        store.update(victim, status="ready")


def test_gate_rejects_bad_payloads_with_422(stack: Stack) -> None:
    from services.common.codec import coarse_to_payload
    from services.common.stage_api import GateRequest
    from toolsight.pose.types import CoarseEstimate

    ids = _register_all(stack)
    coarse = CoarseEstimate(
        obj_id=min(ids),
        T_world_from_obj=np.eye(4),
        score=0.5,
        runner_up_margin=0.1,
        candidates_T_world_from_obj=np.eye(4)[None],
        candidate_scores=np.array([0.5]),
        cam_ids=np.array([0]),
        n_views=1,
        seconds=0.01,
    )
    good = GateRequest(**_stage_request(ids, coarse=[coarse_to_payload(coarse)]))
    post = _refinement_post(stack, "gate")
    body = json.loads(good.model_dump_json())
    _assert_poses_must_align(post, body, "coarse", "coarse poses")
    r = post(body)  # well formed, but its frame set is not stored
    assert r.status_code == 410, r.text


@pytest.mark.slow
def test_jobs_are_processed_exactly_once(stack: Stack) -> None:
    _register_all(stack)
    job_ids = [f"once-{uuid.uuid4().hex[:8]}-{i}" for i in range(3)]
    for jid in job_ids:
        req, files = _request_parts(stack.dataset, {"job_id": jid})
        r = _post(stack, "/v1/jobs/estimate", req, files)
        assert r.status_code == 202, r.text
        assert r.json()["job_id"] == jid
    # a retry with the same idempotency key is the same job, not a new one
    req, files = _request_parts(stack.dataset, {"job_id": job_ids[0]})
    assert _post(stack, "/v1/jobs/estimate", req, files).status_code == 202
    deadline = time.monotonic() + 120
    recs = {}
    for jid in job_ids:
        while True:
            rec = httpx.get(f"{stack.gateway}/v1/jobs/{jid}").json()
            if rec["status"] in ("done", "failed"):
                break
            assert time.monotonic() < deadline, rec
            time.sleep(0.1)
        assert rec["status"] == "done", rec
        recs[jid] = rec
    r = stack.redis.client()
    for jid in job_ids:
        processed_by = json.loads(r.hget(f"{stack.namespace}:job:{jid}", "processed_by"))
        assert len(processed_by) == 1, (jid, processed_by)
        assert recs[jid]["attempts"] == 1
    # the same frame set gives the same poses in every job (whichever worker ran it)
    first = recs[job_ids[0]]["result"]["instances"]
    for jid in job_ids[1:]:
        other = recs[jid]["result"]["instances"]
        assert [a["obj_id"] for a in first] == [b["obj_id"] for b in other]
        for a, b in zip(first, other, strict=True):
            np.testing.assert_allclose(
                a["T_world_from_obj"]["matrix"], b["T_world_from_obj"]["matrix"], atol=1e-6
            )
    assert r.xpending(f"{stack.namespace}:stream:estimate", "pipeline")["pending"] == 0
    # a sync retry of a finished job returns its stored result at once
    req, files = _request_parts(stack.dataset, {"job_id": job_ids[1]})
    again = _post(stack, "/v1/estimate", req, files)
    assert again.status_code == 200 and again.json()["job_id"] == job_ids[1]
    processed_by = json.loads(r.hget(f"{stack.namespace}:job:{job_ids[1]}", "processed_by"))
    assert len(processed_by) == 1


def _detail(r: httpx.Response) -> dict[str, Any]:
    d = r.json()["detail"]
    assert isinstance(d, dict), d
    return d


def test_bad_estimate_input_gets_4xx_naming_the_field(stack: Stack) -> None:
    _register_all(stack)
    req, files = _request_parts(stack.dataset)

    bad = json.loads(json.dumps(req))
    bad["views"][1]["K"] = [[0, 0, 1], [0, 500, 240], [0, 0, 1]]
    r = _post(stack, "/v1/estimate", bad, files)
    assert r.status_code == 422 and _detail(r)["field"] == "views[1].K"

    bad = json.loads(json.dumps(req))
    bad["views"][2]["cam_R_w2c"] = [1, 0, 0, 0, 2, 0, 0, 0, 1]
    r = _post(stack, "/v1/estimate", bad, files)
    assert r.status_code == 422 and _detail(r)["field"] == "views[2].cam_R_w2c"
    assert "not a rotation" in _detail(r)["message"]

    short = dict(files)
    del short["rgb_3"]
    r = _post(stack, "/v1/estimate", req, short)
    assert r.status_code == 422 and _detail(r)["field"] == "views[3].rgb"

    extra = {**files, "rgb_9": ("x.png", files["rgb_0"][1])}
    r = _post(stack, "/v1/estimate", req, extra)
    assert r.status_code == 422 and _detail(r)["field"] == "files"

    broken = {**files, "rgb_0": ("x.png", b"not an image")}
    r = _post(stack, "/v1/estimate", req, broken)
    assert r.status_code == 422 and _detail(r)["field"] == "rgb_0"

    rgb_as_depth = {**files, "depth_0": files["rgb_0"]}
    r = _post(stack, "/v1/estimate", req, rgb_as_depth)
    assert r.status_code == 422 and _detail(r)["field"] == "depth_0"

    r = _post(
        stack,
        "/v1/estimate",
        {**req, "options": {"instrument_ids": ["ins_0000000000000000"]}},
        files,
    )
    assert r.status_code == 404 and _detail(r)["field"] == "options.instrument_ids"

    r = _post(stack, "/v1/estimate", {**req, "options": {"backends": {"proposer": "magic"}}}, files)
    assert r.status_code == 422 and _detail(r)["field"] == "options.backends.proposer"

    r = _post(stack, "/v1/estimate", {"views": []}, files)
    assert r.status_code == 422 and _detail(r)["field"].startswith("request.views")

    r = httpx.post(stack.gateway + "/v1/estimate", json=req)
    assert r.status_code == 415


def test_instrument_registry_lifecycle(stack: Stack) -> None:
    c = httpx.Client(base_url=stack.gateway, timeout=30)
    r = c.post(
        "/v1/instruments",
        files={"mesh": ("broken.obj", b"this is not a mesh")},
        data={"metadata": json.dumps({"name": "broken", "units": "mm"})},
    )
    assert r.status_code == 422 and r.json()["detail"]["field"] == "mesh", r.text  # at upload
    box = b"v 0 0 0\nv 100 0 0\nv 0 30 0\nv 0 0 10\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"
    r = c.post(
        "/v1/instruments",
        files={"mesh": ("box.obj", box)},
        data={"metadata": json.dumps({"name": "box", "units": "mm"})},
    )
    assert r.status_code == 202, r.text
    iid = r.json()["id"]
    assert iid in [m["id"] for m in c.get("/v1/instruments").json()]
    r = c.post(
        "/v1/instruments",
        files={"mesh": ("m.exe", b"x")},
        data={"metadata": json.dumps({"name": "x", "units": "mm"})},
    )
    assert r.status_code == 422 and r.json()["detail"]["field"] == "mesh"
    r = c.post(
        "/v1/instruments",
        files={"mesh": ("m.obj", b"x")},
        data={"metadata": json.dumps({"name": "x", "units": "inch"})},
    )
    assert r.status_code == 422 and r.json()["detail"]["field"] == "metadata.units"
    assert c.delete(f"/v1/instruments/{iid}").status_code == 204
    assert c.get(f"/v1/instruments/{iid}").status_code == 404
    assert c.delete(f"/v1/instruments/{iid}").status_code == 404
    assert c.get("/v1/instruments/..%2F..%2Fetc").status_code == 404


def test_sync_deadline_gives_504_and_the_job_still_finishes(stack: Stack) -> None:
    _register_all(stack)
    jid = f"deadline-{uuid.uuid4().hex[:8]}"
    req, files = _request_parts(stack.dataset, {"job_id": jid, "timeout_s": 0.01})
    r = _post(stack, "/v1/estimate", req, files)
    assert r.status_code == 504, r.text
    d = _detail(r)
    assert d["job_id"] == jid and d["status_url"] == f"/v1/jobs/{jid}"
    deadline = time.monotonic() + 120
    while (rec := httpx.get(f"{stack.gateway}/v1/jobs/{jid}").json())["status"] != "done":
        assert rec["status"] != "failed", rec
        assert time.monotonic() < deadline, rec
        time.sleep(0.1)
    assert rec["result"]["job_id"] == jid and rec["result"]["instances"]
    assert httpx.get(f"{stack.gateway}/v1/jobs/nope").status_code == 404
