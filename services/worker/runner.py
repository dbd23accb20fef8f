"""The pipeline worker's loop: consume estimate jobs from the Redis stream (consumer group
`pipeline`), run each (`EstimateRunner`), store its result, then ack the stream entry
(at-least-once; a redelivered job whose result is stored is only acked)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

import httpx
import redis

from services.common.app import redis_client
from services.common.auth import check_internal_auth
from services.common.http import StageError
from services.common.jobs import EstimateJob
from services.common.logs import configure_logging, job_id_var
from services.common.metrics import ServiceMetrics
from services.common.queue import Delivery, JobQueue, consumer_name, run_until_signalled
from services.common.settings import Settings
from services.gateway import ESTIMATE_GROUP, ESTIMATE_STREAM
from services.gateway.schemas import EstimateResult
from services.worker.context import JobAborted
from services.worker.estimate import EstimateRunner


class JobRunner(Protocol):
    """What `handle` needs of an `EstimateRunner`."""

    def run(
        self, job: EstimateJob, live: Callable[[], str | None] | None = None
    ) -> EstimateResult: ...


def handle(
    q: JobQueue,
    runner: JobRunner,
    d: Delivery,
    me: str,
    settings: Settings,
    metrics: ServiceMetrics,
) -> str:
    """Process one delivery; returns the outcome ("done", "failed", "skipped", "cancelled",
    "expired")."""
    rec = q.begin(d, me, settings.max_attempts)
    if isinstance(rec, str):
        return rec
    t0 = time.perf_counter()
    with q.heartbeat(d, me, settings.heartbeat_s()):
        try:
            job = EstimateJob.from_payload(d.job_id, rec["request"])
            result = runner.run(job, lambda: q.live_error(d.job_id))
        except JobAborted as e:  # cancelled / past its deadline: stop, free the worker
            if e.reason == "expired":
                q.terminate(d.job_id, "expired", "the job's deadline passed", 504)
            q.ack(d)
            return e.reason
        except StageError as e:
            if e.status == 504 and q.live_error(d.job_id) == "expired":
                q.terminate(d.job_id, "expired", f"the job's deadline passed ({e})", 504)
                q.ack(d)
                return "expired"
            q.fail(d, me, str(e), e.status if 400 <= e.status < 500 or e.status == 503 else 502)
            return "failed"
        except Exception as e:  # noqa: BLE001 - any failure is reported on the job
            q.fail(d, me, f"{type(e).__name__}: {e}", 500)
            return "failed"
    q.complete(d, me, result.model_dump(mode="json"))
    metrics.work_seconds.labels("worker").observe(time.perf_counter() - t0)
    return "done"


def _queue(settings: Settings, r: redis.Redis) -> JobQueue:
    return JobQueue(
        r,
        settings.namespace,
        ESTIMATE_STREAM,
        ESTIMATE_GROUP,
        job_ttl_s=settings.job_ttl_s,
        claim_idle_ms=settings.claim_idle_ms,
    )


def run(settings: Settings, stop: threading.Event) -> None:
    """Consume jobs until `stop` is set."""
    log = configure_logging("worker", settings.log_level)
    check_internal_auth(settings, "pipeline worker")  # fails fast: the stages would refuse it
    metrics = ServiceMetrics("worker")
    if settings.worker_metrics_port:
        from prometheus_client import start_http_server

        start_http_server(
            settings.worker_metrics_port, addr=settings.host, registry=metrics.registry
        )
    r = redis_client(settings)
    q = _queue(settings, r)
    if not q.ensure_group_retrying(stop):
        return
    me = consumer_name()
    client = httpx.Client(
        timeout=httpx.Timeout(settings.stage_timeout_s, connect=settings.stage_connect_timeout_s)
    )
    runner = EstimateRunner(settings, client)
    log.info("pipeline worker started", extra={"fields": {"consumer": me}})
    while not stop.is_set():
        for d in q.read_or_wait(me, stop):
            token = job_id_var.set(d.job_id)
            try:
                outcome = handle(q, runner, d, me, settings, metrics)
                metrics.work.labels("worker", outcome).inc()
                log.info("job finished", extra={"fields": {"outcome": outcome, "consumer": me}})
            except redis.RedisError:  # the entry stays pending and is reclaimed later
                log.exception("redis failed during a job")
            finally:
                job_id_var.reset(token)
    runner.close()
    client.close()
    r.close()


def main() -> None:
    run_until_signalled(run)
