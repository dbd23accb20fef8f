"""Backpressure and deadlines (issue 6, item 4): a bounded queue answers 429 with Retry-After; a
job past its deadline or cancelled stops consuming the worker (it is dropped before running, or
at the next stage boundary); a stage that is down or hangs ends the request quickly (503 / 504),
never a hung request; Redis down is a quick 503. Real redis-server; the gateway in-process; the
pipeline worker as `services.worker.run` in a thread, or `handle` with an `EstimateRunner` whose
stage calls go through an httpx mock transport (recording every call)."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import httpx
import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient

from services.common.http import StageError
from services.common.metrics import ServiceMetrics
from services.common.model_store import ModelStore
from services.common.queue import JobQueue
from services.common.settings import Settings
from services.worker import EstimateRunner, handle

if TYPE_CHECKING:
    from tests.services.conftest import RedisServer

W, H = 64, 48


def _box_obj() -> bytes:
    import trimesh

    return str(trimesh.creation.box(extents=(100, 20, 10)).export(file_type="obj")).encode()


@dataclass
class Stack:
    settings: Settings
    client: TestClient
    ready_id: str
    redis: Any

    def body(self, **extra: Any) -> tuple[dict[str, str], dict[str, tuple[str, bytes]]]:
        ok, png = cv2.imencode(".png", np.zeros((H, W, 3), np.uint8))
        assert ok
        req = {
            "views": [
                {
                    "cam_id": 0,
                    "K": [[50, 0, W / 2], [0, 50, H / 2], [0, 0, 1]],
                    "T_cam_from_world": np.eye(4).tolist(),
                }
            ],
            "options": {"instrument_ids": [self.ready_id]},
            **extra,
        }
        return {"request": json.dumps(req)}, {"rgb_0": ("0.png", png.tobytes())}

    def post(self, path: str = "/v1/jobs/estimate", **extra: Any) -> httpx.Response:
        data, files = self.body(**extra)
        return self.client.post(path, data=data, files=files)

    def queue(self) -> JobQueue:
        s = self.settings
        return JobQueue(self.redis, s.namespace, "estimate", "pipeline", claim_idle_ms=60000)


def _settings(redis_url: str, ns: str, store: Path, **kw: Any) -> Settings:
    return Settings(redis_url=redis_url, namespace=ns, model_store=store, **kw)


@pytest.fixture
def make_stack(
    redis_server: RedisServer, namespace: str, tmp_path: Path
) -> Iterator[Callable[..., Stack]]:
    from services.gateway.app import create_app

    opened: list[TestClient] = []

    def make(redis_url: str | None = None, **kw: Any) -> Stack:
        s = _settings(redis_url or redis_server.url, namespace, tmp_path / "store", **kw)
        store = ModelStore(s.model_store)
        meta = store.create(filename="t.obj", data=_box_obj(), name="t", units="mm")
        store.update(meta["id"], status="ready", progress=1.0, mesh_hash="abc123")
        c = TestClient(create_app(s))
        c.__enter__()
        opened.append(c)
        return Stack(s, c, meta["id"], redis_server.client())

    yield make
    for c in opened:
        c.__exit__(None, None, None)


def test_bounded_queue_429_with_retry_after_and_slots_freed(
    make_stack: Callable[..., Stack],
) -> None:
    st = make_stack(max_queued_jobs=2, retry_after_s=7)
    ids = []
    for _ in range(2):
        r = st.post()
        assert r.status_code == 202, r.text
        ids.append(r.json()["job_id"])
    for path in ("/v1/jobs/estimate", "/v1/estimate"):
        r = st.post(path)
        assert r.status_code == 429, r.text
        assert r.headers["retry-after"] == "7" and r.json()["detail"]["field"] == "queue"
    manifests = [k for k in st.redis.keys(f"{st.settings.namespace}:fs:*") if k.count(b":") == 2]
    assert len(manifests) == 2  # the refused requests stored no frames
    # cancelling a job frees its slot at once
    r = st.client.delete(f"/v1/jobs/{ids[0]}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert st.client.delete(f"/v1/jobs/{ids[0]}").json()["status"] == "cancelled"
    assert st.post().status_code == 202
    assert st.post().status_code == 429
    assert st.client.delete("/v1/jobs/nope").status_code == 404


def test_expired_job_frees_its_slot_and_is_never_run(make_stack: Callable[..., Stack]) -> None:
    st = make_stack(max_queued_jobs=1)
    t0 = time.monotonic()
    r = st.post(deadline_s=1.5)
    assert r.status_code == 202
    jid = r.json()["job_id"]
    assert st.post().status_code == 429
    assert time.monotonic() - t0 < 1.5, "too slow to test the deadline"
    time.sleep(max(0.0, 1.6 - (time.monotonic() - t0)))
    assert st.post().status_code == 202  # the expired job no longer holds the slot
    calls = _Calls()
    runner = EstimateRunner(st.settings, httpx.Client(transport=calls.transport()))
    q = st.queue()
    q.ensure_group()
    d = next(x for x in q.read("w", block_ms=100, count=5) if x.job_id == jid)
    assert handle(q, runner, d, "w", st.settings, ServiceMetrics("w")) == "expired"
    assert calls.paths == []  # no stage was called for it
    rec = st.client.get(f"/v1/jobs/{jid}").json()
    assert rec["status"] == "expired" and rec["error_code"] == 504


@dataclass
class _Calls:
    """A mock of the four stages: empty proposals and associations; `on_propose` runs inside
    the proposals call."""

    paths: list[str] = field(default_factory=list)
    on_propose: Callable[[], None] | None = None

    def transport(self) -> httpx.MockTransport:
        def handler(request: httpx.Request) -> httpx.Response:
            self.paths.append(request.url.path)
            body = json.loads(request.content)
            if request.url.path == "/v1/propose":
                if self.on_propose is not None:
                    self.on_propose()
                out = {"cam_id": body["cam_id"], "masklets": [], "seconds": 0.0, "replica": "m"}
            else:
                out = {"instances": [], "seconds": 0.0, "replica": "m"}
            return httpx.Response(200, json=out)

        return httpx.MockTransport(handler)


def test_cancel_mid_job_stops_at_the_next_stage(make_stack: Callable[..., Stack]) -> None:
    st = make_stack()
    jid = st.post().json()["job_id"]
    q = st.queue()
    q.ensure_group()
    calls = _Calls(on_propose=lambda: st.client.delete(f"/v1/jobs/{jid}"))
    runner = EstimateRunner(st.settings, httpx.Client(transport=calls.transport()))
    (d,) = q.read("w", block_ms=100)
    assert handle(q, runner, d, "w", st.settings, ServiceMetrics("w")) == "cancelled"
    assert calls.paths == ["/v1/propose"]  # association and the pose stages never ran
    assert q.pending_count() == 0 and q.job(jid)["status"] == "cancelled"  # type: ignore[index]


def test_result_carries_provenance(make_stack: Callable[..., Stack], tmp_path: Path) -> None:
    """Item 8: version, config hash (changes with the config), mesh hash, model file hashes,
    library versions and the GL renderer string."""
    import hashlib

    import toolsight

    models = tmp_path / "models"
    (models / "dinov2").mkdir(parents=True)
    (models / "dinov2" / "model.onnx").write_bytes(b"fake weights")
    (models / "unrelated.onnx").write_bytes(b"not used by dinov2")
    st = make_stack(models_dir=models)
    q = st.queue()
    q.ensure_group()
    runner = EstimateRunner(st.settings, httpx.Client(transport=_Calls().transport()))
    results = []
    for opts in ({}, {"refine": False}, {"backends": {"descriptor": "dinov2"}}):
        data, files = st.body(options={"instrument_ids": [st.ready_id], **opts})
        jid = st.client.post("/v1/jobs/estimate", data=data, files=files).json()["job_id"]
        (d,) = q.read("w", block_ms=100)
        assert handle(q, runner, d, "w", st.settings, ServiceMetrics("w")) == "done"
        results.append(st.client.get(f"/v1/jobs/{jid}").json()["result"]["provenance"])
    base, no_refine, dino = results
    assert base["software_version"] == toolsight.__version__
    assert base["instruments"] == [
        {
            "instrument_id": st.ready_id,
            "obj_id": 1,
            "mesh_hash": "abc123",
            "templates_key": None,
            "registered_at": base["instruments"][0]["registered_at"],
        }
    ]
    assert base["model_files"] == {}
    assert len({base["config_hash"], no_refine["config_hash"], dino["config_hash"]}) == 3
    cfg = json.dumps(base["config"], sort_keys=True).encode()
    assert base["config_hash"] == hashlib.sha256(cfg).hexdigest()
    assert dino["model_files"] == {"dinov2/model.onnx": hashlib.sha256(b"fake weights").hexdigest()}
    from toolsight.versions import gl_renderer, library_versions

    for p in results:  # versions and GL renderer of this (the worker's) process
        assert p["libraries"] == library_versions()
        assert p["libraries"]["numpy"] == np.__version__
        assert p["gl_renderer"] == gl_renderer() and p["gl_renderer"]


@pytest.fixture
def worker_thread() -> Iterator[Callable[[Settings], None]]:
    from services.worker import run

    stops: list[tuple[threading.Event, threading.Thread]] = []

    def start(s: Settings) -> None:
        stop = threading.Event()
        t = threading.Thread(target=run, args=(s, stop), daemon=True)
        t.start()
        stops.append((stop, t))
        q = JobQueue(redis.Redis.from_url(s.redis_url), s.namespace, "estimate", "pipeline")
        deadline = time.monotonic() + 10
        while not q.live_consumers(1000):  # the gateway sends 503 until a worker is seen
            assert time.monotonic() < deadline
            time.sleep(0.05)

    yield start
    for stop, t in stops:
        stop.set()
        t.join(10)


def _dead_url(free_port: Callable[[], int]) -> str:
    return f"http://127.0.0.1:{free_port()}"


def test_stage_down_is_a_quick_503(
    make_stack: Callable[..., Stack],
    worker_thread: Callable[[Settings], None],
    free_port: Callable[[], int],
) -> None:
    dead = _dead_url(free_port)
    urls = {f"{s}_url": dead for s in ("proposals", "association", "coarse_pose", "refinement")}
    st = make_stack(stage_retry_s=0.5, **urls)
    worker_thread(st.settings)
    t0 = time.monotonic()
    r = st.post("/v1/estimate", timeout_s=30)
    took = time.monotonic() - t0
    assert r.status_code == 503, r.text
    assert "no replica reachable" in r.json()["detail"]["message"]
    assert r.headers["retry-after"] == str(st.settings.retry_after_s)
    assert took < 5, took


def test_hanging_stage_ends_at_the_job_deadline(
    make_stack: Callable[..., Stack], worker_thread: Callable[[Settings], None]
) -> None:
    with socket.socket() as hole:  # accepts connections (backlog), never answers
        hole.bind(("127.0.0.1", 0))
        hole.listen(16)
        url = f"http://127.0.0.1:{hole.getsockname()[1]}"
        st = make_stack(proposals_url=url)
        worker_thread(st.settings)
        t0 = time.monotonic()
        r = st.post("/v1/estimate", timeout_s=30, deadline_s=1.0)
        took = time.monotonic() - t0
    assert r.status_code == 504, r.text
    assert r.json()["detail"]["status"] == "expired"
    assert took < 5, took


def test_redis_down_is_a_quick_503(
    make_stack: Callable[..., Stack], free_port: Callable[[], int]
) -> None:
    st = make_stack(redis_url=f"redis://127.0.0.1:{free_port()}/0")
    t0 = time.monotonic()
    r = st.post()
    assert r.status_code == 503, r.text
    assert r.json()["detail"]["field"] == "redis" and "retry-after" in r.headers
    assert time.monotonic() - t0 < 5


def test_no_worker_is_a_quick_503_for_sync_requests(make_stack: Callable[..., Stack]) -> None:
    st = make_stack()
    t0 = time.monotonic()
    r = st.post("/v1/estimate", timeout_s=30)
    assert r.status_code == 503 and r.json()["detail"]["field"] == "worker", r.text
    assert time.monotonic() - t0 < 5
    assert st.redis.keys(f"{st.settings.namespace}:fs:*") == []
    assert st.post().status_code == 202  # the job API still queues for workers to come


class _StageServer:
    """A real HTTP server on loopback answering POSTs with `body`; `die=True`: accept the
    connection, then close it without an answer (a replica killed mid-call)."""

    def __init__(self, body: dict[str, Any], die: bool = False, port: int = 0) -> None:
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        self.calls = 0
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server's name
                server.calls += 1
                self.rfile.read(int(self.headers["content-length"]))
                if die:
                    self.connection.shutdown(socket.SHUT_RDWR)
                    return
                data = json.dumps(body).encode()
                self.send_response(200)
                self.send_header("content-type", "application/json")
                self.send_header("content-length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args: Any) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True).start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def test_stage_call_fails_over_and_waits_for_a_restarting_stage(
    free_port: Callable[[], int],
) -> None:
    """A replica dying mid-call is retried on the next one; a stage that is down and comes
    back within `retry_s` is reached (stage calls are idempotent)."""
    from services.common.http import StageClient
    from services.common.stage_api import AssociateRequest, AssociateResponse

    ok_body = {"instances": [], "seconds": 0.0, "replica": "ok"}
    req = AssociateRequest(
        frameset_key="0" * 32, instrument_ids=[], descriptor="classical", views=[]
    )
    dying, alive = _StageServer(ok_body, die=True), _StageServer(ok_body)
    try:
        c = StageClient("association", [dying.url, alive.url], httpx.Client(timeout=5))
        for _ in range(3):
            assert c.post("/v1/associate", req, AssociateResponse).replica == "ok"
        assert dying.calls >= 1 and alive.calls == 3
    finally:
        dying.close()
        alive.close()
    port = free_port()
    late: list[_StageServer] = []
    timer = threading.Timer(0.5, lambda: late.append(_StageServer(ok_body, port=port)))
    timer.start()
    try:
        c = StageClient(
            "association", [f"http://127.0.0.1:{port}"], httpx.Client(timeout=5), retry_s=5.0
        )
        t0 = time.monotonic()
        assert c.post("/v1/associate", req, AssociateResponse).replica == "ok"
        assert 0.4 < time.monotonic() - t0 < 4
        c.retry_s = 0.3
        late[0].close()
        with pytest.raises(StageError) as e:
            c.post("/v1/associate", req, AssociateResponse)
        assert e.value.status == 503
    finally:
        timer.join()
        for s in late:
            s.close()
