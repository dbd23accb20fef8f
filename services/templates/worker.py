"""Templates worker: `python -m services.templates.worker` consumes the registration stream
(consumer group `templates`) and renders/caches each new instrument's templates."""

from __future__ import annotations

import threading
import time

import redis

from services.common.app import redis_client
from services.common.logs import configure_logging, job_id_var
from services.common.model_store import ModelStore, UnknownInstrumentError
from services.common.queue import Delivery, JobQueue, consumer_name, run_until_signalled
from services.common.settings import Settings
from services.templates import REGISTRATION_GROUP, REGISTRATION_STREAM
from services.templates.render import register_instrument
from toolsight.render import Renderer


def handle(
    q: JobQueue, d: Delivery, me: str, store: ModelStore, renderer: Renderer, settings: Settings
) -> str:
    """Process one registration delivery; returns the instrument's final status."""
    rec = q.begin(d, me, settings.max_attempts)
    if isinstance(rec, str):
        return rec
    iid = rec["request"]["instrument_id"]
    with q.heartbeat(d, me, settings.heartbeat_s()):
        try:
            meta = register_instrument(store, renderer, settings, iid)
        except UnknownInstrumentError:  # deleted meanwhile
            q.complete(d, me, {"instrument_id": iid, "status": "deleted"})
            return "deleted"
    q.complete(d, me, {"instrument_id": iid, "status": meta["status"]})
    return str(meta["status"])


def resync_registrations(q: JobQueue, store: ModelStore) -> list[str]:
    """Re-queue every instrument the store has as pending/rendering whose registration job is
    gone from Redis (Redis restarted without its data): the model store is the source of
    truth. Returns the re-queued instrument ids."""
    out = []
    for meta in store.list_all():
        if meta.get("status") not in ("pending", "rendering"):
            continue
        job_id = f"register-{meta['id']}"
        if q.job(job_id) is None and q.submit(job_id, "register", {"instrument_id": meta["id"]}):
            out.append(str(meta["id"]))
    return out


def run(settings: Settings, stop: threading.Event) -> None:
    log = configure_logging("templates-worker", settings.log_level)
    from toolsight.render import create_renderer

    r = redis_client(settings)
    store = ModelStore(settings.model_store)
    renderer = create_renderer("egl")
    q = JobQueue(
        r,
        settings.namespace,
        REGISTRATION_STREAM,
        REGISTRATION_GROUP,
        job_ttl_s=settings.job_ttl_s,
        claim_idle_ms=settings.claim_idle_ms,
    )
    if not q.ensure_group_retrying(stop):
        return
    me = consumer_name()
    log.info("templates worker started", extra={"fields": {"consumer": me}})
    next_resync = 0.0
    while not stop.is_set():
        if time.monotonic() >= next_resync:
            try:
                again = resync_registrations(q, store)
                if again:
                    log.warning("re-queued lost registrations", extra={"fields": {"ids": again}})
            except redis.RedisError:
                pass  # retried at the next period
            next_resync = time.monotonic() + settings.registry_resync_s
        for d in q.read_or_wait(me, stop):
            token = job_id_var.set(d.job_id)
            try:
                outcome = handle(q, d, me, store, renderer, settings)
                log.info("registration finished", extra={"fields": {"outcome": outcome}})
            except redis.RedisError:  # the entry stays pending and is reclaimed later
                log.exception("redis failed during a registration")
            finally:
                job_id_var.reset(token)
    r.close()


def main() -> None:
    run_until_signalled(run)


if __name__ == "__main__":
    main()
