"""services/common against a real Redis: payload codecs (bit-exact), the job queue (consumer
groups, idempotent submit, ack after store, reclaim of stale entries), the frame store (TTL),
the model store (safe ids and uploads), and the settings."""

from __future__ import annotations

import io
import json
import threading
import time
import zipfile
from typing import TYPE_CHECKING

import numpy as np
import pytest

from services.common.codec import (
    CoarsePayload,
    InstancePayload,
    PosePayload,
    coarse_from_payload,
    coarse_to_payload,
    decode_array,
    encode_array,
    instance_from_payload,
    instance_to_payload,
    masklet_from_payload,
    masklet_to_payload,
    pose_from_payload,
    pose_to_payload,
)
from services.common.frames import FramesExpiredError, FrameStore
from services.common.model_store import ModelStore, ModelStoreError, UnknownInstrumentError
from services.common.queue import JobQueue
from services.common.settings import Settings
from toolsight.data.frameset import FrameSet, View
from toolsight.detection.types import Instance3D, Masklet
from toolsight.geometry.camera import Camera
from toolsight.pose.types import CoarseEstimate, PoseResult, PoseStatus

if TYPE_CHECKING:
    from tests.services.conftest import RedisServer


def _bits_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# --- codec -------------------------------------------------------------------------------------


def test_arrays_round_trip_bit_exactly_through_json() -> None:
    rng = np.random.default_rng(0)
    arrays = [
        rng.normal(size=(4, 4)) * 1e3,
        np.array([np.nan, np.inf, -np.inf, -0.0, 5e-324, 1.0 + 2**-52]),
        rng.normal(size=(3, 5)).astype(np.float32),
        rng.integers(0, 65535, size=(7,)).astype(np.uint16),
        rng.random((6, 5)) > 0.5,
        np.zeros((0, 4, 4)),
    ]
    for a in arrays:
        wire = json.loads(encode_array(a).model_dump_json())
        from services.common.codec import ArrayPayload

        b = decode_array(ArrayPayload.model_validate(wire))
        assert _bits_equal(a, b), a


def test_decode_array_rejects_bad_sizes_and_dtypes() -> None:
    p = encode_array(np.zeros(3))
    with pytest.raises(ValueError, match="do not fit shape"):
        decode_array(p.model_copy(update={"shape": [4]}), "T")
    with pytest.raises(ValueError, match="unsupported dtype"):
        decode_array(p.model_copy(update={"dtype": "object"}), "T")


def _masklet(cam: int, rng: np.random.Generator) -> Masklet:
    mask = np.zeros((40, 50), bool)
    mask[5:20, 10 : 10 + cam + 5] = True
    mask[rng.integers(0, 40, 30), rng.integers(0, 50, 30)] = True
    m = Masklet.from_mask(cam, mask, float(rng.random()))
    m.class_scores = {3: float(rng.random()), 1: float(rng.random())}
    return m


def test_core_objects_round_trip_exactly() -> None:
    rng = np.random.default_rng(1)
    m = _masklet(2, rng)
    m2 = masklet_from_payload(masklet_to_payload(m))
    assert np.array_equal(m.mask, m2.mask) and m2.bbox_xywh == m.bbox_xywh
    assert list(m2.class_scores.items()) == list(m.class_scores.items())  # order kept
    assert m2.class_evidence is None  # none (oracle-like) stays none
    m.class_evidence = {3: 0.7, 1: 0.25}
    m3 = masklet_from_payload(masklet_to_payload(m))
    assert m3.class_evidence == m.class_evidence

    inst = Instance3D(
        3, rng.normal(size=3) * 100, 0.123456789, {0: _masklet(0, rng), 2: m}, [0.5], {2: 0.25}
    )
    wire = InstancePayload.model_validate_json(instance_to_payload(inst).model_dump_json())
    back = instance_from_payload(wire)
    assert _bits_equal(back.center_world, inst.center_world)
    assert list(back.masklets) == [0, 2] and back.score == inst.score
    assert back.masklet_scores == {2: 0.25} and back.detection_score(0) == inst.score

    nan = float("nan")
    c = CoarseEstimate(
        3,
        np.full((4, 4), np.nan),
        nan,
        nan,
        np.zeros((0, 4, 4)),
        np.zeros(0),
        np.zeros(0, np.int64),
        0,
        0.1,
        "no view",
    )
    c2 = coarse_from_payload(
        CoarsePayload.model_validate_json(coarse_to_payload(c).model_dump_json())
    )
    assert np.isnan(c2.score) and c2.message == "no view" and not c2.ok

    T = np.eye(4)
    T[:3, 3] = rng.normal(size=3)
    p = PoseResult(
        3,
        T,
        {0: T @ T, 4: T},
        0.5,
        nan,
        0.1,
        {0: 0.25},
        2,
        PoseStatus.NOT_CONVERGED,
        "m",
        {"coarse": 0.1},
    )
    p2 = pose_from_payload(PosePayload.model_validate_json(pose_to_payload(p).model_dump_json()))
    assert _bits_equal(p2.T_world_from_obj, T) and _bits_equal(p2.T_cam_from_obj[0], T @ T)
    assert p2.status is PoseStatus.NOT_CONVERGED and np.isnan(p2.final_score)


# --- queue -------------------------------------------------------------------------------------


def _queue(redis_server: RedisServer, ns: str, idle_ms: int = 60000) -> JobQueue:
    q = JobQueue(redis_server.client(), ns, "jobs", "workers", claim_idle_ms=idle_ms)
    q.ensure_group()
    return q


def test_submit_is_idempotent_per_job_id(redis_server: RedisServer, namespace: str) -> None:
    q = _queue(redis_server, namespace)
    assert q.submit("job-1", "estimate", {"x": 1})
    assert not q.submit("job-1", "estimate", {"x": 2})  # retry: not queued again
    assert q.r.xlen(q.stream) == 1
    assert q.job("job-1")["request"] == {"x": 1}
    with pytest.raises(ValueError, match="job_id"):
        q.submit("bad id/..", "estimate", {})


def test_result_is_stored_before_ack_and_wakes_waiters(
    redis_server: RedisServer, namespace: str
) -> None:
    q = _queue(redis_server, namespace)
    q.submit("j", "estimate", {"n": 1})
    got: list[object] = []
    waiter = threading.Thread(target=lambda: got.append(q.wait("j", 10)))
    waiter.start()
    (d,) = q.read("c1", block_ms=100)
    rec = q.start(d, "c1")
    assert rec is not None and rec["attempts"] == 1
    assert q.pending_count() == 1
    q.complete(d, "c1", {"answer": 42})
    assert q.pending_count() == 0
    waiter.join(5)
    rec = got[0]
    assert isinstance(rec, dict) and rec["status"] == "done" and rec["result"] == {"answer": 42}
    assert rec["processed_by"] == ["c1"]


def test_stale_pending_entry_is_reclaimed_by_another_consumer(
    redis_server: RedisServer, namespace: str
) -> None:
    q = _queue(redis_server, namespace, idle_ms=100)
    q.submit("j", "estimate", {})
    (d,) = q.read("dead", block_ms=100)  # delivered, never acked: the consumer "crashed"
    assert q.read("alive", block_ms=10) == []  # not stale yet
    time.sleep(0.15)
    (d2,) = q.read("alive", block_ms=10)
    assert d2.entry_id == d.entry_id and d2.job_id == "j"
    rec = q.start(d2, "alive")
    assert rec is not None and rec["attempts"] == 1
    q.complete(d2, "alive", {"ok": True})
    assert q.pending_count() == 0


def test_heartbeat_keeps_a_slow_job_from_being_taken_over(
    redis_server: RedisServer, namespace: str
) -> None:
    q = _queue(redis_server, namespace, idle_ms=150)
    q.submit("j", "estimate", {})
    (d,) = q.read("slow", block_ms=100)
    with q.heartbeat(d, "slow", 0.03):
        time.sleep(0.4)
        assert q.read("other", block_ms=10) == []


def test_redelivered_done_job_is_only_acked(redis_server: RedisServer, namespace: str) -> None:
    q = _queue(redis_server, namespace, idle_ms=50)
    q.submit("j", "estimate", {})
    (d,) = q.read("a", block_ms=100)
    q.start(d, "a")
    # crash after storing the result but before the ack: simulate by storing without ack
    q.r.hset(q.job_key("j"), mapping={"status": "done", "result": "{}"})
    time.sleep(0.1)
    (d2,) = q.read("b", block_ms=10)
    rec = q.start(d2, "b")
    assert rec is not None and q.already_done(rec)
    q.ack(d2)
    assert q.pending_count() == 0


# --- frames ------------------------------------------------------------------------------------


def _frameset(rng: np.random.Generator, depth: bool = True) -> FrameSet:
    views = []
    for cam in (2, 0):
        K = np.array([[500.0 + rng.random(), 0, 31.5], [0, 501.0, 23.5], [0, 0, 1]])
        T = np.eye(4)
        T[:3, 3] = rng.normal(size=3) * 1000
        c = Camera(K, 64, 48, T, rng.normal(size=5) * 0.01)
        rgb = rng.integers(0, 256, (48, 64, 3)).astype(np.uint8)
        d = (rng.random((48, 64)) * 2000).astype(np.float32) if depth else None
        views.append(View(cam, c, rgb, d, 1000 + cam))
    return FrameSet(views)


def test_frames_round_trip_exactly_and_expire(redis_server: RedisServer, namespace: str) -> None:
    fs = _frameset(np.random.default_rng(2))
    store = FrameStore(redis_server.client(), namespace, ttl_s=1)
    key = store.put(fs)
    back = FrameStore(redis_server.client(), namespace, ttl_s=1).get(key)  # fresh cache
    for a, b in zip(fs.views, back.views, strict=True):
        assert a.cam_id == b.cam_id and a.timestamp_us == b.timestamp_us
        assert _bits_equal(a.rgb, b.rgb) and _bits_equal(a.depth, b.depth)
        assert _bits_equal(a.camera.K, b.camera.K)
        assert _bits_equal(a.camera.T_cam_from_world, b.camera.T_cam_from_world)
        assert _bits_equal(a.camera.dist, b.camera.dist)
    assert 0 < store.r.ttl(f"{namespace}:fs:{key}:0:rgb") <= 1
    time.sleep(1.2)
    with pytest.raises(FramesExpiredError, match="not stored"):
        FrameStore(redis_server.client(), namespace, ttl_s=1).get(key)
    with pytest.raises(ValueError, match="malformed"):
        store.get("../etc")


# --- model store -------------------------------------------------------------------------------


def _zip(files: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in files.items():
            z.writestr(name, data)
    return buf.getvalue()


def test_model_store_ids_and_uploads_are_safe(tmp_path) -> None:  # type: ignore[no-untyped-def]
    store = ModelStore(tmp_path)
    meta = store.create(filename="../../evil name.ply", data=b"ply\n", name="a", units="mm")
    assert meta["mesh_file"] == "evil_name.ply"
    assert (store.instrument_dir(meta["id"]) / "mesh" / "evil_name.ply").is_file()
    assert meta["obj_id"] == 1 and meta["status"] == "pending"
    meta2 = store.create(filename="b.stl", data=b"x", name="b", units="cm")
    assert meta2["obj_id"] == 2
    with pytest.raises(ModelStoreError, match="obj_id 2 is already registered"):
        store.create(filename="c.stl", data=b"x", name="c", units="mm", obj_id=2)
    with pytest.raises(UnknownInstrumentError, match="malformed"):
        store.get("../instruments")
    with pytest.raises(ModelStoreError, match="unsafe path"):
        store.create(filename="m.zip", data=_zip({"../x.obj": b"v"}), name="z", units="mm")
    with pytest.raises(ModelStoreError, match="exactly one mesh"):
        store.create(
            filename="m.zip", data=_zip({"a.obj": b"v", "b.ply": b"v"}), name="z", units="mm"
        )
    with pytest.raises(ModelStoreError, match="unsupported file"):
        store.create(filename="m.exe", data=b"x", name="z", units="mm")
    z = store.create(
        filename="m.zip", data=_zip({"d/a.obj": b"v", "d/a.png": b"p"}), name="z", units="mm"
    )
    assert z["mesh_file"] == "d/a.obj"
    assert [m["name"] for m in store.list_all()] == ["a", "b", "z"]
    store.delete(meta["id"])
    assert [m["name"] for m in store.list_all()] == ["b", "z"]
    with pytest.raises(UnknownInstrumentError):
        store.get(meta["id"])


def test_settings_fail_fast_and_split_replica_urls(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TOOLSIGHT_PROPOSALS_URL", "http://a:1, http://b:2/")
    monkeypatch.setenv("TOOLSIGHT_TEMPLATE_VIEWS", "42")
    s = Settings()
    assert s.urls("proposals") == ["http://a:1", "http://b:2"] and s.template_views == 42
    monkeypatch.setenv("TOOLSIGHT_TEMPLATE_VIEWS", "41")
    with pytest.raises(ValueError, match="template_views"):
        Settings()
    monkeypatch.setenv("TOOLSIGHT_TEMPLATE_VIEWS", "42")
    monkeypatch.setenv("TOOLSIGHT_NAMESPACE", "bad ns")
    with pytest.raises(ValueError, match="namespace"):
        Settings()
