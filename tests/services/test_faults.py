"""Faults with real processes (issue 6, item 5), plus a small bounded load (item 6): a private
redis-server with persistence (AOF, fsync always) in a temp dir, the gateway, the four stages,
the templates worker and the pipeline worker as subprocesses.

In order (each test leaves the stack healthy): kill -9 of the pipeline worker mid-job -> a new
worker reclaims the job and its result is stored exactly once; a retry with the same
idempotency key returns the stored result without recomputing; Redis restarted -> instruments
still there, the stack answers again without manual steps; Redis losing its data -> a pending
registration is re-queued from the model store and the workers re-create their groups; many
concurrent requests -> each 200 or 429, never a 5xx; a stage killed -> a quick 503, and once it
is back a retry with the same idempotency key succeeds.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import httpx
import pytest

from tests.conftest import uncluttered
from tests.services.conftest import frameset_parts, model_zip
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import generate_dataset

if TYPE_CHECKING:
    from tests.services.conftest import Processes, RedisServer

MAX_QUEUED = 3


@dataclass
class Stack:
    gateway: str
    procs: Processes
    redis: RedisServer
    ns: str
    dataset: BopMultiViewDataset
    ports: dict[str, int]
    instrument_id: str = ""

    def proc(self, name: str) -> Any:
        return next(p for n, p, _ in reversed(self.procs.procs) if n == name)

    def job(self, jid: str) -> dict[str, Any]:
        return dict(httpx.get(f"{self.gateway}/v1/jobs/{jid}", timeout=10).json())

    def wait_job(self, jid: str, timeout_s: float = 120) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while (rec := self.job(jid))["status"] not in ("done", "failed", "expired", "cancelled"):
            assert time.monotonic() < deadline, f"{rec}\n{self.procs.logs()}"
            time.sleep(0.1)
        return rec


@pytest.fixture(scope="module")
def stack(
    redis_class: type[RedisServer],
    tmp_path_factory: pytest.TempPathFactory,
    free_port: Callable[[], int],
    processes: type[Processes],
) -> Iterator[Stack]:
    redis = redis_class(persist=True)
    ns = f"faults-{uuid.uuid4().hex[:8]}"
    ports = {k: free_port() for k in ("gateway", "proposals", "association", "coarse", "refine")}
    env = {
        "TOOLSIGHT_REDIS_URL": redis.url,
        "TOOLSIGHT_NAMESPACE": ns,
        "TOOLSIGHT_MODEL_STORE": str(tmp_path_factory.mktemp("store")),
        "TOOLSIGHT_TEMPLATE_VIEWS": "12",
        "TOOLSIGHT_PROPOSALS_URL": f"http://127.0.0.1:{ports['proposals']}",
        "TOOLSIGHT_ASSOCIATION_URL": f"http://127.0.0.1:{ports['association']}",
        "TOOLSIGHT_COARSE_POSE_URL": f"http://127.0.0.1:{ports['coarse']}",
        "TOOLSIGHT_REFINEMENT_URL": f"http://127.0.0.1:{ports['refine']}",
        "TOOLSIGHT_CLAIM_IDLE_MS": "2000",
        "TOOLSIGHT_REGISTRY_RESYNC_S": "1",
        "TOOLSIGHT_STAGE_RETRY_S": "1",
        "TOOLSIGHT_MAX_QUEUED_JOBS": str(MAX_QUEUED),
        "TOOLSIGHT_ESTIMATE_TIMEOUT_S": "120",
    }
    procs = processes(env, tmp_path_factory.mktemp("logs"))
    try:
        urls = [
            procs.app("services.gateway.app", ports["gateway"]),
            procs.app("services.proposals.app", ports["proposals"]),
            procs.app("services.association.app", ports["association"]),
            procs.app("services.coarse_pose.app", ports["coarse"]),
            procs.app("services.refinement.app", ports["refine"]),
        ]
        procs.worker("services.templates.worker")
        procs.worker("services.worker")
        out = tmp_path_factory.mktemp("scene")
        cfg = uncluttered(("scalpel",), seed=5, width=320, height=240, cameras=(0, 1, 3))
        generate_dataset(out, cfg)
        procs.wait_ready(urls)
        st = Stack(urls[0], procs, redis, ns, BopMultiViewDataset(out), ports)
        st.instrument_id = _register(st)
        yield st
    finally:
        procs.stop()
        redis.stop()


def _mesh_zip(dataset: BopMultiViewDataset) -> bytes:
    (obj_id,) = dataset.models_info()
    return model_zip(dataset, obj_id)


def _register(st: Stack, wait: bool = True) -> str:
    meta = {"name": "scalpel", "units": "mm", "center": False}
    r = httpx.post(
        f"{st.gateway}/v1/instruments",
        files={"mesh": ("scalpel.zip", _mesh_zip(st.dataset))},
        data={"metadata": json.dumps(meta)},
        timeout=30,
    )
    assert r.status_code == 202, r.text
    iid = str(r.json()["id"])
    if wait:
        _wait_ready(st, iid)
    return iid


def _wait_ready(st: Stack, iid: str, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while (info := httpx.get(f"{st.gateway}/v1/instruments/{iid}").json())["status"] != "ready":
        assert info["status"] != "failed", info
        assert time.monotonic() < deadline, f"{info}\n{st.procs.logs()}"
        time.sleep(0.1)


def _parts(st: Stack, **extra: Any) -> tuple[dict[str, str], dict[str, tuple[str, bytes]]]:
    views, files = frameset_parts(st.dataset, depth=False)
    req = {"views": views, "options": {"instrument_ids": [st.instrument_id]}, **extra}
    return {"request": json.dumps(req)}, files


def _post(st: Stack, path: str = "/v1/estimate", **extra: Any) -> httpx.Response:
    data, files = _parts(st, **extra)
    return httpx.post(st.gateway + path, data=data, files=files, timeout=150)


def _post_honouring_retry_after(st: Stack, within_s: float = 30) -> httpx.Response:
    """A client that retries a 503 after its Retry-After (the stack recovering)."""
    deadline = time.monotonic() + within_s
    while True:
        r = _post(st)
        if r.status_code != 503 or time.monotonic() > deadline:
            return r
        time.sleep(float(r.headers["retry-after"]))


def _stream_len(st: Stack) -> int:
    return int(st.redis.client().xlen(f"{st.ns}:stream:estimate"))


@pytest.mark.slow
def test_kill_9_worker_mid_job_is_reclaimed_and_done_once(stack: Stack) -> None:
    jid = f"kill-{uuid.uuid4().hex[:8]}"
    assert _post(stack, "/v1/jobs/estimate", job_id=jid).status_code == 202
    deadline = time.monotonic() + 60
    while (rec := stack.job(jid))["status"] != "running":
        assert rec["status"] == "queued" and time.monotonic() < deadline, rec
        time.sleep(0.02)
    worker = stack.proc("services.worker")
    worker.kill()  # SIGKILL: no cleanup, the entry stays pending on the dead consumer
    worker.wait(10)
    assert stack.job(jid)["status"] == "running", "the job finished before the kill"
    first = stack.redis.client().hget(f"{stack.ns}:job:{jid}", "consumer")
    stack.procs.worker("services.worker")
    rec = stack.wait_job(jid)
    assert rec["status"] == "done", rec
    raw = stack.redis.client().hgetall(f"{stack.ns}:job:{jid}")
    processed_by = json.loads(raw[b"processed_by"])
    assert len(processed_by) == 1 and processed_by[0].encode() != first, (processed_by, first)
    assert rec["attempts"] == 2
    assert rec["result"]["instances"], rec["result"]
    assert stack.redis.client().xpending(f"{stack.ns}:stream:estimate", "pipeline")["pending"] == 0


def test_idempotent_retry_returns_the_stored_result_without_recomputing(stack: Stack) -> None:
    jid = f"idem-{uuid.uuid4().hex[:8]}"
    r1 = _post(stack, job_id=jid)
    assert r1.status_code == 200, r1.text
    # traceability: the result names exactly the instrument model and templates it used
    info = httpx.get(f"{stack.gateway}/v1/instruments/{stack.instrument_id}").json()
    (used,) = r1.json()["provenance"]["instruments"]
    assert used["mesh_hash"] == info["mesh_hash"] and used["mesh_hash"]
    assert used["templates_key"] == info["templates"]["cache_key"]
    n = _stream_len(stack)
    t0 = time.monotonic()
    data, files = _parts(stack)
    r2 = httpx.post(
        stack.gateway + "/v1/estimate",
        data=data,
        files=files,
        headers={"Idempotency-Key": jid},
        timeout=30,
    )
    assert r2.status_code == 200 and r2.json() == r1.json()
    assert time.monotonic() - t0 < 5
    assert _stream_len(stack) == n  # nothing was queued again
    rec = stack.redis.client().hgetall(f"{stack.ns}:job:{jid}")
    assert len(json.loads(rec[b"processed_by"])) == 1 and rec[b"attempts"] == b"1"


def test_redis_restart_keeps_instruments_and_the_stack_recovers(stack: Stack) -> None:
    jid = f"before-{uuid.uuid4().hex[:8]}"
    assert _post(stack, job_id=jid).status_code == 200
    stack.redis.restart()
    deadline = time.monotonic() + 30
    while httpx.get(stack.gateway + "/readyz").status_code != 200:
        assert time.monotonic() < deadline
        time.sleep(0.1)
    listed = httpx.get(stack.gateway + "/v1/instruments").json()
    assert [(m["id"], m["status"]) for m in listed] == [(stack.instrument_id, "ready")]
    assert stack.job(jid)["status"] == "done"  # persisted across the restart
    r = _post_honouring_retry_after(stack)
    assert r.status_code == 200, f"{r.text}\n{stack.procs.logs()}"


@pytest.mark.slow
def test_redis_data_loss_requeues_registrations_from_the_store(stack: Stack) -> None:
    tw = stack.proc("services.templates.worker")
    tw.terminate()
    tw.wait(10)
    iid = _register(stack, wait=False)  # pending: its job is only in Redis ...
    stack.redis.client().flushall()  # ... which loses everything (own server, not 6379)
    stack.procs.worker("services.templates.worker")
    _wait_ready(stack, iid)  # re-queued from the model store
    assert {m["id"] for m in httpx.get(stack.gateway + "/v1/instruments").json()} == {
        stack.instrument_id,
        iid,
    }
    r = _post_honouring_retry_after(stack)  # the pipeline worker re-created its group
    assert r.status_code == 200, f"{r.text}\n{stack.procs.logs()}"
    assert httpx.delete(f"{stack.gateway}/v1/instruments/{iid}").status_code == 204


def test_concurrent_load_gets_200_or_429_never_5xx(stack: Stack) -> None:
    n = 4 * MAX_QUEUED

    def one(_: int) -> tuple[int, float, str]:
        t0 = time.monotonic()
        r = _post(stack)
        return r.status_code, time.monotonic() - t0, r.headers.get("retry-after", "")

    with ThreadPoolExecutor(n) as pool:
        out = list(pool.map(one, range(n)))
    codes = [c for c, _, _ in out]
    assert set(codes) <= {200, 429}, out
    assert 1 <= codes.count(200) and codes.count(429) >= 1, out
    assert all(ra for c, _, ra in out if c == 429)


@pytest.mark.slow
def test_stage_killed_is_a_quick_503_and_a_retry_after_its_restart_succeeds(
    stack: Stack,
) -> None:
    coarse = stack.proc("coarse_pose")
    coarse.kill()
    coarse.wait(10)
    jid = f"stage-{uuid.uuid4().hex[:8]}"
    t0 = time.monotonic()
    r = _post(stack, job_id=jid)
    assert r.status_code == 503, r.text
    assert "coarse_pose" in r.json()["detail"]["message"] and "retry-after" in r.headers
    assert time.monotonic() - t0 < 30
    # the stage comes back (as Kubernetes would restart it); the same idempotency key runs the
    # failed job again, once
    url = stack.procs.app("services.coarse_pose.app", stack.ports["coarse"])
    deadline = time.monotonic() + 60
    while True:  # (Processes.wait_ready would object to the killed one)
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                break
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, stack.procs.logs()
        time.sleep(0.1)
    r = _post(stack, job_id=jid)
    assert r.status_code == 200, r.text
    rec = stack.redis.client().hgetall(f"{stack.ns}:job:{jid}")
    assert len(json.loads(rec[b"processed_by"])) == 1 and rec[b"attempts"] == b"1"
