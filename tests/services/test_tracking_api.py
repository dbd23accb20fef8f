"""Tracking mode through real processes (`POST /v1/estimate` with a `track_id`): a private
redis-server, every service as a uvicorn process (two refinement replicas), the templates
worker and two pipeline workers.

A 3-frame synthetic sequence (two instruments moving like hand-held tools, 5 views): the first
frame set of a track id runs the full path for every instrument, the next is tracked (poses
within a few mm of the ground truth, no worse than the per-frame full estimate); an instrument whose
stored pose is far off (it "jumped") is lost by the tracker and found again by the full path,
and the result says so; an unknown or expired track id starts afresh; the state lives in Redis
(with its TTL) so frames of one track are served by different replicas; a malformed track id
is a 422 naming `track_id`.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest

from services.client import GatewayClient, estimate_parts, pose_matrix
from services.common.codec import decode_array, encode_array
from services.common.tracks import TrackStateRecord
from toolsight.data.bop import BopMultiViewDataset, MultiViewSample
from toolsight.eval.pose_errors import adds
from toolsight.predict import load_dataset_instruments

if TYPE_CHECKING:
    from tests.conftest import TwoToolSequence
    from tests.services.conftest import Processes, RedisServer, RunStack

TEMPLATE_VIEWS = 42
TRACK_TTL_S = 120


@dataclass
class Stack:
    gateway: str
    refinement: list[str]
    procs: Processes
    namespace: str
    redis: RedisServer
    dataset: BopMultiViewDataset
    samples: list[MultiViewSample]
    ids: dict[int, str]


@pytest.fixture(scope="module")
def stack(
    redis_server: RedisServer,
    tmp_path_factory: pytest.TempPathFactory,
    run_stack: RunStack,
    two_tool_sequence: TwoToolSequence,
) -> Iterator[Stack]:
    env = {
        "TOOLSIGHT_TEMPLATE_VIEWS": str(TEMPLATE_VIEWS),
        "TOOLSIGHT_TRACK_TTL_S": str(TRACK_TTL_S),
        "TOOLSIGHT_LOG_LEVEL": "WARNING",
    }
    with run_stack("trk", env, replicas={"refinement": 2}, pipeline_workers=2) as live:
        out: Path = tmp_path_factory.mktemp("seq") / "ds"
        dataset = two_tool_sequence(out, frames=3, seed=23, clutter=False)
        samples = dataset.multiview_samples()
        assert len(samples) == 3
        live.wait_ready()
        with GatewayClient(live.gateway, timeout_s=60) as c:
            ids = c.register_dataset_instruments(dataset)
            c.wait_instruments_ready(ids.values(), timeout_s=240)
        refinement = live.urls.by_app["refinement"]
        yield Stack(
            live.gateway,
            refinement,
            live.procs,
            live.namespace,
            redis_server,
            dataset,
            samples,
            ids,
        )


def _estimate(stack: Stack, k: int, track_id: str | None) -> dict[str, Any]:
    with GatewayClient(stack.gateway, timeout_s=120) as c:
        call = c.estimate_sample(
            stack.dataset,
            stack.samples[k],
            options={"instrument_ids": sorted(stack.ids.values())},
            track_id=track_id,
        )
    return call.result


def _gt(stack: Stack, k: int) -> dict[int, np.ndarray]:
    sid, im = stack.samples[k].images[0]
    W = np.linalg.inv(stack.dataset.camera(sid, im).T_cam_from_world)
    return {g.obj_id: W @ g.T_cam_from_obj for g in stack.dataset.gt(sid, im)}


def _points(stack: Stack) -> dict[int, np.ndarray]:
    return {
        i.obj_id: np.asarray(i.mesh.vertices)[::10] for i in load_dataset_instruments(stack.dataset)
    }


def _poses(out: dict[str, Any]) -> dict[int, np.ndarray]:
    return {g["obj_id"]: pose_matrix(g["T_world_from_obj"]) for g in out["instances"]}


def _post_stage(url: str, body: Any) -> httpx.Response:
    return httpx.post(
        url,
        content=body.model_dump_json(),
        headers={"content-type": "application/json"},
        timeout=60,
    )


def _state_key(stack: Stack, track_id: str) -> str:
    return f"{stack.namespace}:track:{track_id}"


@pytest.mark.slow
def test_first_frame_full_then_tracked_close_to_gt_and_to_full(stack: Stack) -> None:
    tid = f"rig-{uuid.uuid4().hex[:6]}"
    pts = _points(stack)
    first = _estimate(stack, 0, tid)
    t = first["tracking"]
    assert t["track_id"] == tid and t["state"] == "started" and t["frames"] == 1
    assert [g["path"] for g in first["instances"]] == ["full", "full"]
    assert t["paths"] == {"tracked": 0, "full": 2, "lost": 0} and t["tracks"] == 2
    assert all(0 <= g["confidence"] <= 1 for g in first["instances"])
    assert "track_start" in first["timings_s"] and "proposals" in first["timings_s"]
    r = stack.redis.client()
    assert 0 < r.ttl(_state_key(stack, tid)) <= TRACK_TTL_S

    second = _estimate(stack, 1, tid)
    t = second["tracking"]
    assert t["state"] == "continued" and t["frames"] == 2, t
    assert t["paths"] == {"tracked": 2, "full": 0, "lost": 0}, t
    assert sorted(g["obj_id"] for g in second["instances"]) == sorted(stack.ids)
    # no detection ran: no proposals, association or coarse pose
    assert "proposals" not in second["timings_s"] and "pose" not in second["timings_s"]
    assert "track" in second["timings_s"] and second["diagnostics"]["instances_found"] == 0
    gt = _gt(stack, 1)
    full = _poses(_estimate(stack, 1, None))  # the same frame set, per-frame full estimate
    for g in second["instances"]:
        assert g["path"] == "tracked" and g["status"] == "ok", g
        assert 0.5 < g["confidence"] <= 1 and g["score"] == g["confidence"]
        T = pose_matrix(g["T_world_from_obj"])
        o = g["obj_id"]
        assert adds(T, gt[o], pts[o]) < 3.0, (o, adds(T, gt[o], pts[o]))
        # no worse than the per-frame full estimate (which may flip a near-symmetric tool)
        assert adds(T, gt[o], pts[o]) <= adds(full[o], gt[o], pts[o]) + 1.0
        assert len(g["views"]) == 5 and all(v["mask_rle"] is None for v in g["views"])
        sid, im = stack.samples[1].images[g["views"][0]["cam_id"]]
        E = stack.dataset.camera(sid, im).T_cam_from_world
        np.testing.assert_allclose(pose_matrix(g["views"][0]["T_cam_from_obj"]), E @ T, atol=1e-6)
    third = _estimate(stack, 2, tid)
    assert third["tracking"]["paths"]["tracked"] == 2 and third["tracking"]["frames"] == 3
    gt = _gt(stack, 2)
    for g in third["instances"]:
        T, o = pose_matrix(g["T_world_from_obj"]), g["obj_id"]
        assert adds(T, gt[o], pts[o]) < 3.0, (o, adds(T, gt[o], pts[o]))


def test_state_moves_between_refinement_replicas(stack: Stack) -> None:
    """The track stage keeps nothing: tracks started on one replica are updated on the other
    from the state in the request, as the worker does with the state it stored in Redis."""
    from services.common.frames import FrameStore
    from services.common.stage_api import TrackRequest, TrackResponse
    from services.common.tracks import TrackStart

    frames = FrameStore(stack.redis.client(), stack.namespace, 300)
    keys = [frames.put(stack.dataset.load_frameset(s)) for s in stack.samples[:2]]
    ids = sorted(stack.ids.values())
    gt0, gt1 = _gt(stack, 0), _gt(stack, 1)
    start = TrackRequest(
        frameset_key=keys[0],
        instrument_ids=ids,
        update=False,
        start=[TrackStart(obj_id=o, T_world_from_obj=encode_array(T)) for o, T in gt0.items()],
    )
    a, b = stack.refinement
    r0 = TrackResponse.model_validate(_post_stage(a + "/v1/track", start).json())
    assert r0.updates == [] and len(r0.tracks) == 2
    upd = TrackRequest(frameset_key=keys[1], instrument_ids=ids, tracks=r0.tracks)
    r1 = TrackResponse.model_validate(_post_stage(b + "/v1/track", upd).json())
    assert r1.replica != r0.replica
    pts = _points(stack)
    for u in r1.updates:
        assert u.path == "tracked", u.message
        T = decode_array(u.T_world_from_obj)
        assert adds(T, gt1[u.obj_id], pts[u.obj_id]) < 3.0
    wrong = [r0.tracks[0].model_copy(update={"obj_id": 999}), r0.tracks[1]]
    bad = upd.model_copy(update={"tracks": wrong})
    resp = _post_stage(b + "/v1/track", bad)
    assert resp.status_code == 422 and "obj_id 999" in resp.text, resp.text


@pytest.mark.slow
def test_lost_instrument_falls_back_to_full_and_says_so(stack: Stack) -> None:
    tid = f"jump-{uuid.uuid4().hex[:6]}"
    _estimate(stack, 0, tid)
    r = stack.redis.client()
    key = _state_key(stack, tid)
    rec = TrackStateRecord.model_validate_json(r.get(key))
    jumped = rec.tracks[0].obj_id
    # the stored pose of one instrument is 150 mm off: the tracker looks in the wrong place
    for tr in rec.tracks[:1]:
        T = decode_array(tr.T_world_from_obj)
        T[:3, 3] += [150.0, -120.0, 0.0]
        tr.T_world_from_obj = encode_array(T)
    r.set(key, rec.model_dump_json(), ex=60)
    # the same frame set again: the full path finds (and verifies) both instruments there, so
    # the fallback's outcome is known (on frame 1 the detection poses the scalpel ~100 mm off,
    # which the verification rightly rejects)
    out = _estimate(stack, 0, tid)
    t = out["tracking"]
    why = [(g["obj_id"], g["status"], g["message"]) for g in out["instances"]]
    assert t["paths"] == {"tracked": 1, "full": 1, "lost": 0}, (t, why)
    by_obj = {g["obj_id"]: g for g in out["instances"]}
    assert by_obj[jumped]["path"] == "full" and by_obj[jumped]["status"] != "rejected"
    assert any(v["mask_rle"] is not None for v in by_obj[jumped]["views"])
    assert by_obj[jumped]["diagnostics"]["tracker_lost"]  # the tracker's reason
    (other,) = set(by_obj) - {jumped}
    assert by_obj[other]["path"] == "tracked"
    assert "proposals" in out["timings_s"] and "track" in out["timings_s"]
    # the fallback is the full path: the same pose as a per-frame full estimate of the frame
    T = pose_matrix(by_obj[jumped]["T_world_from_obj"])
    full = _poses(_estimate(stack, 0, None))
    np.testing.assert_allclose(T, full[jumped], atol=1e-6)
    # the full path restarted its track at the found pose
    rec2 = TrackStateRecord.model_validate_json(r.get(key))
    T2 = decode_array(next(x for x in rec2.tracks if x.obj_id == jumped).T_world_from_obj)
    np.testing.assert_allclose(T2, T, atol=1e-9)
    assert rec2.frames == 2


def test_other_instruments_restart_the_track(stack: Stack) -> None:
    """State stored for other instruments (or cameras) is not used: the frame set runs the
    full path and starts new tracks."""
    tid = f"chg-{uuid.uuid4().hex[:6]}"
    _estimate(stack, 0, tid)
    one = sorted(stack.ids.values())[:1]
    with GatewayClient(stack.gateway, timeout_s=120) as c:
        out = c.estimate_sample(
            stack.dataset, stack.samples[1], options={"instrument_ids": one}, track_id=tid
        ).result
    t = out["tracking"]
    assert t["state"] == "restarted" and "instruments changed" in t["message"], t
    assert [g["path"] for g in out["instances"]] == ["full"]


def test_unknown_or_expired_track_id_starts_afresh(stack: Stack) -> None:
    tid = f"exp-{uuid.uuid4().hex[:6]}"
    _estimate(stack, 0, tid)
    stack.redis.client().delete(_state_key(stack, tid))  # as after TOOLSIGHT_TRACK_TTL_S
    out = _estimate(stack, 1, tid)
    t = out["tracking"]
    assert t["state"] == "started" and t["frames"] == 1
    assert [g["path"] for g in out["instances"]] == ["full", "full"]
    assert t["paths"]["tracked"] == 0


def test_instruments_neither_tracked_nor_found_are_reported_lost(stack: Stack) -> None:
    """A frame set whose images show nothing (black RGB, no depth): the tracker loses both
    instruments, the full path finds neither; both are reported lost, their tracks kept."""
    tid = f"gone-{uuid.uuid4().hex[:6]}"
    _estimate(stack, 0, tid)
    req, files = estimate_parts(
        stack.dataset,
        stack.samples[1],
        options={"instrument_ids": sorted(stack.ids.values())},
        track_id=tid,
    )
    import cv2

    black = cv2.imencode(".png", np.zeros((480, 640, 3), np.uint8))[1].tobytes()
    files = [(n, (f[0], black, f[2])) for n, f in files if n.startswith("rgb_")]
    with GatewayClient(stack.gateway, timeout_s=120) as c:
        out = c.estimate(req, files).result
    t = out["tracking"]
    assert t["paths"]["tracked"] == 0 and t["paths"]["lost"] == 2, t
    assert {x["obj_id"] for x in t["lost"]} == set(stack.ids)
    for x in t["lost"]:
        assert x["message"].startswith("tracker: ") and "full path" in x["message"]
        assert x["instrument_id"] == stack.ids[x["obj_id"]]
    assert t["tracks"] == 2  # the tracks are kept (tried again on the next frame set)
    nxt = _estimate(stack, 0, tid)  # the kept tracks find both where they were left
    assert nxt["tracking"]["paths"]["lost"] == 0


def test_bad_track_id_is_a_422_naming_it(stack: Stack) -> None:
    for bad in ("has space", "x" * 65, "", "semi;colon"):
        req, files = estimate_parts(stack.dataset, stack.samples[0], track_id=bad)
        body = [("request", (None, json.dumps(req).encode(), "application/json"))]
        resp = httpx.post(stack.gateway + "/v1/estimate", files=[*body, *files], timeout=30)
        assert resp.status_code == 422, (bad, resp.text)
        assert resp.json()["detail"]["field"] == "request.track_id"
    req, files = estimate_parts(
        stack.dataset, stack.samples[0], track_id="ok", options={"max_instances_per_class": 2}
    )
    body = [("request", (None, json.dumps(req).encode(), "application/json"))]
    resp = httpx.post(stack.gateway + "/v1/estimate", files=[*body, *files], timeout=30)
    assert resp.status_code == 422
    assert resp.json()["detail"]["field"] == "options.max_instances_per_class"
    # nothing was queued: no job, no state
    assert stack.redis.client().get(_state_key(stack, "ok")) is None
