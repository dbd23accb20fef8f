"""The pipeline worker's job handling (`services.worker.handle`) against a real Redis: a job
whose consumer died is reclaimed and completed by another consumer exactly once, a stage error
fails the job with its status, a job past `max_attempts` is given up, and an unreadable job
payload fails the job; the job payload's round trip (`EstimateJob`) and the worker's instances
(masks decoded on first use) against the codec's."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import pytest

from services.common.http import StageError
from services.common.jobs import EstimateJob, JobOptions, JobPayloadError
from services.common.metrics import ServiceMetrics
from services.common.queue import Delivery, JobQueue
from services.common.settings import Settings
from services.common.stage_api import PoseOptions
from services.gateway.schemas import EstimateResult
from services.worker import handle

if TYPE_CHECKING:
    from tests.services.conftest import RedisServer


class _Runner:
    """Records the jobs it ran; answers like `EstimateRunner.run` (or raises `error`)."""

    def __init__(self, error: Exception | None = None) -> None:
        self.ran: list[str] = []
        self.error = error

    def run(self, job: EstimateJob, live: Any = None) -> EstimateResult:
        self.ran.append(job.job_id)
        if self.error is not None:
            raise self.error
        return EstimateResult(job_id=job.job_id, instances=[], timings_s={"total": 0.0})


def _job(job_id: str = "job", **kw: Any) -> EstimateJob:
    fields: dict[str, Any] = {
        "job_id": job_id,
        "frameset_key": "x",
        "cam_ids": [0, 1],
        "cam_sizes": [[64, 48], [64, 48]],
        "instrument_ids": ["ins_a"],
        "obj_ids": [1],
        "names": ["a"],
        "options": JobOptions("classical", "classical", PoseOptions()),
        **kw,
    }
    return EstimateJob(**fields)


def _payload() -> dict[str, Any]:
    return _job().to_payload()


def _setup(redis_server: RedisServer, ns: str, idle_ms: int) -> tuple[JobQueue, Settings]:
    s = Settings(redis_url=redis_server.url, namespace=ns, claim_idle_ms=idle_ms, max_attempts=2)
    q = JobQueue(redis_server.client(), ns, "estimate", "pipeline", claim_idle_ms=idle_ms)
    q.ensure_group()
    return q, s


def _one_job(
    redis_server: RedisServer, ns: str, job_id: str, idle_ms: int, payload: dict[str, Any]
) -> tuple[JobQueue, Settings, Delivery]:
    """A queue holding one submitted job, read by consumer "w"."""
    q, s = _setup(redis_server, ns, idle_ms)
    q.submit(job_id, "estimate", payload)
    (d,) = q.read("w", block_ms=100)
    return q, s, d


def _handle(q: JobQueue, runner: _Runner, d: Delivery, consumer: str, s: Settings) -> str:
    """`handle` with the test runner in place of the worker's."""
    return handle(q, runner, d, consumer, s, ServiceMetrics("w"))  # type: ignore[arg-type]


def test_dead_consumers_job_is_reclaimed_and_done_once(
    redis_server: RedisServer, namespace: str
) -> None:
    q, s = _setup(redis_server, namespace, idle_ms=100)
    q.submit("job-a", "estimate", _payload())
    (d,) = q.read("dead", block_ms=100)
    q.start(d, "dead")  # started, then the process died: no result, no ack
    runner = _Runner()
    time.sleep(0.15)
    (d2,) = q.read("alive", block_ms=10)
    assert _handle(q, runner, d2, "alive", s) == "done"
    rec = q.job("job-a")
    assert rec is not None and rec["status"] == "done" and rec["processed_by"] == ["alive"]
    assert rec["attempts"] == 2 and runner.ran == ["job-a"]
    assert q.pending_count() == 0
    # a late duplicate delivery of the finished job is acked without running it again
    q.r.xadd(q.stream, {"v": "1", "job_id": "job-a", "kind": "estimate"})
    (d3,) = q.read("alive", block_ms=100)
    assert _handle(q, runner, d3, "alive", s) == "skipped"
    assert runner.ran == ["job-a"] and q.pending_count() == 0


def test_stage_error_fails_the_job_with_its_status(
    redis_server: RedisServer, namespace: str
) -> None:
    q, s, d = _one_job(redis_server, namespace, "job-b", 60000, _payload())
    runner = _Runner(StageError("proposals", 409, "instrument ins_x is rendering"))
    assert _handle(q, runner, d, "w", s) == "failed"
    rec = q.job("job-b")
    assert rec is not None and rec["status"] == "failed" and rec["error_code"] == "409"
    assert "rendering" in rec["error"] and q.pending_count() == 0


def test_job_past_max_attempts_is_given_up(redis_server: RedisServer, namespace: str) -> None:
    q, s = _setup(redis_server, namespace, idle_ms=50)
    q.submit("job-c", "estimate", _payload())
    for consumer in ("a", "b"):  # two consumers die on it
        time.sleep(0.08)
        (d,) = q.read(consumer, block_ms=100)
        q.start(d, consumer)
    time.sleep(0.08)
    (d,) = q.read("c", block_ms=100)
    runner = _Runner()
    assert _handle(q, runner, d, "c", s) == "failed"
    rec = q.job("job-c")
    assert rec is not None and rec["status"] == "failed" and "gave up" in rec["error"]
    assert runner.ran == []


def test_select_instances_keeps_the_best_per_class_above_the_threshold() -> None:
    """The worker selects instances with the core function `PosePipeline.select` uses."""
    import numpy as np

    from toolsight.detection.types import Instance3D
    from toolsight.pose.pipeline import PipelineConfig, select_instances

    def inst(obj_id: int, score: float) -> Instance3D:
        return Instance3D(obj_id, np.zeros(3), score, {})

    items = [inst(1, 0.5), inst(2, 0.9), inst(1, 0.7), inst(2, 0.1), inst(3, 0.05)]
    cfg = PipelineConfig(max_instances_per_class=1, min_instance_score=0.08)
    got = select_instances(items, cfg)
    assert [(i.obj_id, i.score) for i in got] == [(2, 0.9), (1, 0.7)]
    got = select_instances(
        items, PipelineConfig(max_instances_per_class=None, min_relative_score=0.0)
    )
    assert [i.score for i in got] == [0.9, 0.7, 0.5, 0.1, 0.05]
    # the default floor: half the best instance's score
    got = select_instances(items, PipelineConfig(max_instances_per_class=None))
    assert [i.score for i in got] == [0.9, 0.7, 0.5]


def test_unreadable_job_payload_fails_the_job(redis_server: RedisServer, namespace: str) -> None:
    q, s, d = _one_job(redis_server, namespace, "job-d", 60000, {"v": 1, "frameset_key": "x"})
    runner = _Runner()
    assert _handle(q, runner, d, "w", s) == "failed"
    rec = q.job("job-d")
    assert rec is not None and rec["status"] == "failed" and rec["error_code"] == "500"
    assert "JobPayloadError" in rec["error"] and "instrument_ids" in rec["error"]
    assert runner.ran == []


def test_job_payload_round_trip() -> None:
    job = _job(
        "job-e",
        track_id="t1",
        rig_id="rig_1",
        requested_ids=["ins_a"],
        left_out=[{"instrument_id": "ins_b", "name": "b", "reason": "registration failed"}],
        submitted_at=12.5,
        deadline=99.0,
    )
    payload = job.to_payload()
    assert payload["options"] == {
        "proposer": "classical",
        "descriptor": "classical",
        "coarse_backend": "classical",
        "refine": True,
        "use_depth": True,
        "max_instances_per_class": 1,
        "min_instance_score": 0.0,
    }
    assert EstimateJob.from_payload("job-e", payload) == job
    assert job.by_obj == {1: ("ins_a", "a")}
    with pytest.raises(JobPayloadError, match="version 2"):
        EstimateJob.from_payload("job-e", {**payload, "v": 2})


def test_pose_option_defaults_are_the_pipeline_config_defaults() -> None:
    """One place for the defaults: `PipelineConfig`, read by `PoseOptions` and the public
    `EstimateOptions`."""
    from services.common.backends import pipeline_config
    from services.gateway.schemas import EstimateOptions
    from toolsight.pose.pipeline import PipelineConfig

    assert pipeline_config(PoseOptions()) == PipelineConfig()
    public, pose = EstimateOptions(), PoseOptions()
    for name in ("refine", "use_depth", "max_instances_per_class", "min_instance_score"):
        assert getattr(public, name) == getattr(pose, name)


def test_worker_instances_decode_masks_on_first_use() -> None:
    """`instance_of` = the codec's `instance_from_payload`, the masks decoded when read."""
    import numpy as np

    from services.common.codec import instance_from_payload, instance_to_payload
    from services.worker.full_path import instance_of
    from toolsight.detection.types import Instance3D, Masklet

    mask = np.zeros((6, 8), bool)
    mask[1:4, 2:7] = True
    m = Masklet(3, mask, (2, 1, 5, 3), 0.8, {1: 0.6, 2: 0.1}, {1: 0.7, 2: 0.2})
    p = instance_to_payload(Instance3D(1, np.array([1.0, 2.0, 3.0]), 0.6, {3: m}, [0.5], {3: 0.4}))
    lazy, eager = instance_of(p), instance_from_payload(p)
    got = lazy.masklets[3]
    assert got._mask is None  # type: ignore[attr-defined]
    assert (got.cam_id, got.bbox_xywh, got.score) == (3, (2, 1, 5, 3), 0.8)
    assert got.class_scores == eager.masklets[3].class_scores
    assert got.class_evidence == eager.masklets[3].class_evidence
    np.testing.assert_array_equal(got.mask, eager.masklets[3].mask)
    np.testing.assert_array_equal(lazy.center_world, eager.center_world)
    assert (lazy.obj_id, lazy.score, lazy.miss_distances, lazy.masklet_scores) == (
        eager.obj_id,
        eager.score,
        eager.miss_distances,
        eager.masklet_scores,
    )
