"""Bounded Redis (issue 16, item 6): job streams are trimmed once their entries are delivered and
acked (a pending or undelivered entry is never trimmed); job and registration records expire,
and a registration record goes with its instrument. Real redis-server."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
from fastapi.testclient import TestClient

from services.common.queue import JobQueue
from services.common.settings import Settings

if TYPE_CHECKING:
    from tests.services.conftest import RedisServer


def _queue(redis_server: RedisServer, namespace: str, keep: int) -> JobQueue:
    q = JobQueue(redis_server.client(), namespace, "jobs", "g", keep_recent=keep)
    q.ensure_group()
    return q


def test_trim_keeps_pending_undelivered_and_recent_entries(
    redis_server: RedisServer, namespace: str
) -> None:
    q = _queue(redis_server, namespace, keep=10)
    r = redis_server.client()
    q.keep_recent = 10**6  # no trimming while the jobs are set up
    for k in range(50):
        assert q.submit(f"j{k}", "estimate", {"k": k})
    deliveries = [d for _ in range(35) for d in q.read("c1", block_ms=10)]
    assert [d.job_id for d in deliveries] == [f"j{k}" for k in range(35)]
    for d in deliveries:
        if not 10 <= int(d.job_id[1:]) < 15:  # j10..j14 stay pending (a worker died on them)
            q.complete(d, "c1", {"ok": True})
    q.keep_recent = 10
    assert q.trim() == 10  # j0..j9: delivered and acked, older than every pending entry
    assert r.xlen(q.stream) == 40
    pending = r.xpending_range(q.stream, "g", min="-", max="+", count=100)
    assert len(pending) == 5
    for p in pending:  # the pending entries are intact: a reclaim gets their job ids
        (entry,) = r.xrange(q.stream, min=p["message_id"], max=p["message_id"])
        assert entry[1][b"job_id"].startswith(b"j1")
    reclaimed = q.r.xautoclaim(q.stream, "g", "c2", 0, start_id="0-0", count=10)[1]
    assert sorted(e[1][b"job_id"] for e in reclaimed) == [f"j1{k}".encode() for k in range(5)]
    for entry_id, fields in reclaimed:
        q.ack(q._deliveries([(entry_id, fields)])[0])
    assert q.trim() == 25  # now everything delivered is acked: j10..j34 go, j35..j49 stay
    assert r.xlen(q.stream) == 15  # undelivered j35..j49 (more than keep_recent) are kept
    rest = [d for _ in range(15) for d in q.read("c1", block_ms=10)]
    assert len(rest) == 15
    for d in rest:
        q.complete(d, "c1", {"ok": True})
    q.trim()
    assert r.xlen(q.stream) == 10  # the newest keep_recent, for the recent-jobs listing


def test_finishing_jobs_keeps_the_stream_bounded(redis_server: RedisServer, namespace: str) -> None:
    q = _queue(redis_server, namespace, keep=20)
    r = redis_server.client()
    for k in range(200):
        q.submit(f"j{k}", "estimate", {"k": k})
        for d in q.read("c1", block_ms=10):
            q._last_trim = 0.0  # as if a second had passed since the last trim
            q.complete(d, "c1", {"ok": True})
    assert r.xlen(q.stream) <= 21, r.xlen(q.stream)
    ttl = r.ttl(q.job_key("j199"))
    assert 0 < ttl <= q.job_ttl_s


def test_a_registration_record_goes_with_its_instrument(
    redis_server: RedisServer, namespace: str, tmp_path: Path
) -> None:
    import trimesh

    from services.gateway.app import create_app

    s = Settings(
        redis_url=redis_server.url,
        namespace=namespace,
        model_store=tmp_path / "store",
        readiness_probes_stages=False,
    )
    r = redis_server.client()
    mesh = trimesh.creation.box(extents=(100, 25, 12)).export(file_type="obj").encode()
    with TestClient(create_app(s)) as c:
        resp = c.post(
            "/v1/instruments",
            data={"metadata": json.dumps({"name": "t", "units": "mm"})},
            files={"mesh": ("t.obj", mesh)},
        )
        assert resp.status_code == 202, resp.text
        iid, job_id = resp.json()["id"], resp.json()["job_id"]
        key = f"{namespace}:job:{job_id}"
        assert 0 < r.ttl(key) <= s.job_ttl_s
        stream = f"{namespace}:stream:registrations"
        assert r.xlen(stream) == 1
        assert c.delete(f"/v1/instruments/{iid}").status_code == 204
        assert not r.exists(key), "the registration record outlived its instrument"
        assert r.xlen(stream) == 0


@pytest.mark.parametrize("keep", [0, 5])
def test_trim_without_consumers_or_entries_is_harmless(
    redis_server: RedisServer, namespace: str, keep: int
) -> None:
    q = _queue(redis_server, namespace, keep=keep)
    assert q.trim() == 0
    q.submit("only", "estimate", {})
    assert q.trim() == 0  # undelivered: kept
    assert redis_server.client().xlen(q.stream) == 1
