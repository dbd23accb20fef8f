"""Estimate jobs: a validated `EstimateRequest` -> frames stored once in Redis and one job
queued on the estimate stream (`POST /v1/estimate`, `POST /v1/jobs/estimate`, the viewer's demo)."""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Any

from fastapi import HTTPException

from services.common.jobs import EstimateJob, JobOptions
from services.common.model_store import UnknownInstrumentError
from services.common.queue import QueueFullError
from services.common.settings import Settings
from services.common.stage_api import PoseOptions
from services.gateway.backend_files import missing_backends
from services.gateway.frames import RequestError, frameset_from_request
from services.gateway.idempotency import request_fingerprint
from services.gateway.limits import instrument_provenance, job_deadline
from services.gateway.rigs import rig_request
from services.gateway.schemas import EstimateRequest
from services.gateway.validation import shorten

if TYPE_CHECKING:
    from services.gateway.state import GatewayState as _Gateway
    from toolsight.data.frameset import FrameSet

log = logging.getLogger("services.gateway")


def _err(status: int, field: str, message: str) -> HTTPException:
    return HTTPException(status, detail={"field": field, "message": message})


def _resolve_instruments(gw: _Gateway, ids: list[str] | None) -> list[dict[str, Any]]:
    if ids is None:
        metas = gw.store.ready()
        if not metas:
            raise _err(409, "options.instrument_ids", "no instrument is ready yet")
        return metas
    if not ids:
        raise _err(422, "options.instrument_ids", "must not be empty")
    out = []
    for iid in ids:
        try:
            meta = gw.store.get(iid)
        except (UnknownInstrumentError, ValueError):
            raise _err(
                404, "options.instrument_ids", f"unknown instrument {shorten(iid)}"
            ) from None
        if meta.get("status") != "ready":
            raise _err(409, "options.instrument_ids", f"instrument {iid} is {meta.get('status')}")
        out.append(meta)
    return sorted(out, key=lambda m: int(m["obj_id"]))


def _check_backends(gw: _Gateway, req: EstimateRequest) -> dict[str, str]:
    from toolsight.detection.descriptors import available_descriptors
    from toolsight.detection.proposals import available_proposers
    from toolsight.pose.backends import available_coarse_backends

    b = req.options.backends
    s = gw.settings
    chosen = {
        "proposer": b.proposer or s.proposer,
        "descriptor": b.descriptor or s.descriptor,
        "coarse_backend": b.coarse or s.coarse_backend,
    }
    known = {
        "proposer": available_proposers(),
        "descriptor": available_descriptors(),
        "coarse_backend": available_coarse_backends(),
    }
    for k, v in chosen.items():
        if v not in known[k]:
            field = "coarse" if k == "coarse_backend" else k
            raise _err(
                422,
                f"options.backends.{field}",
                f"unknown backend {shorten(v)}; known: {known[k]}",
            )
    for field, name in missing_backends(chosen, s.models_dir):
        raise _err(
            422,
            f"options.backends.{field}",
            f"backend {name!r} is not available on this deployment (its model files are not "
            "installed; `toolsight models check` lists what a models directory holds)",
        )
    return chosen


def submit_estimate(
    gw: _Gateway, req: EstimateRequest, files: dict[str, bytes], job_id: str, sync: bool = False
) -> str:
    """Validate `req`, store its frames and queue its `EstimateJob`; the job id. A job id that
    exists for the same request is that job (idempotency); `sync`: 503 without a live worker.

    Raises:
        HTTPException: the request is refused (its status and `{field, message}`).
    """
    fingerprint = request_fingerprint(req, files)
    existing = gw.jobs.job(job_id)
    if existing is not None:
        check_same_request(existing, job_id, fingerprint)
        if existing["status"] in ("queued", "running", "done"):
            return job_id  # idempotent: the same job (and, once done, its stored result)
        gw.jobs.forget(job_id)  # failed / cancelled / expired: a retry runs it again
    if gw.jobs.inflight() >= gw.settings.max_queued_jobs:  # before any decoding; and again ...
        raise _queue_full(gw.settings)
    if req.track_id is not None and req.options.max_instances_per_class != 1:
        raise _err(
            422,
            "options.max_instances_per_class",
            "tracking mode (track_id) follows one instance per instrument: needs 1",
        )
    req = rig_request(gw.rigs, req)  # the views' cameras from the rig (rig_id)
    metas = _resolve_instruments(gw, req.options.instrument_ids)
    backends = _check_backends(gw, req)
    try:
        frameset = frameset_from_request(req, files, gw.settings.max_pixels_per_view)
    except RequestError as e:
        raise _err(e.status, e.field, str(e).split(": ", 1)[-1]) from None
    s = gw.settings
    if gw.jobs.inflight() >= s.max_queued_jobs:  # ... before storing frames; submit decides
        raise _queue_full(s)
    if sync and not gw.jobs.live_consumers(int(s.worker_liveness_s * 1000)):
        raise HTTPException(
            503,
            detail={"field": "worker", "message": "no pipeline worker is running"},
            headers={"Retry-After": str(s.retry_after_s)},
        )
    fs_id = gw.frames.put(frameset)
    job = estimate_job(gw, req, job_id, metas, backends, frameset, fs_id)
    try:
        created = gw.jobs.submit(
            job_id,
            "estimate",
            job.to_payload(),
            capacity=s.max_queued_jobs,
            deadline=job.deadline,
            fingerprint=fingerprint,
        )
    except QueueFullError:
        gw.frames.delete(fs_id)
        raise _queue_full(s) from None
    if not created:  # lost a race with a retry: the same job, if the same request
        gw.frames.delete(fs_id)
        raced = gw.jobs.job(job_id)
        if raced is not None:
            check_same_request(raced, job_id, fingerprint)
    else:
        log.info(
            "estimate job queued",
            extra={"fields": {"job_id": job_id, "views": frameset.cam_ids, "frameset": fs_id}},
        )
    return job_id


def estimate_job(
    gw: _Gateway,
    req: EstimateRequest,
    job_id: str,
    metas: list[dict[str, Any]],
    backends: dict[str, str],
    frameset: FrameSet,
    fs_id: str,
) -> EstimateJob:
    """The job of a validated request: its instruments `metas` (by obj_id), the resolved
    `backends` (`_check_backends`) and its frame set, stored as `fs_id`."""
    o = req.options
    pose = PoseOptions(
        refine=o.refine,
        use_depth=o.use_depth,
        coarse_backend=backends["coarse_backend"],
        max_instances_per_class=o.max_instances_per_class,
        min_instance_score=o.min_instance_score,
    )
    submitted_at = time.time()
    return EstimateJob(
        job_id=job_id,
        frameset_key=fs_id,
        cam_ids=frameset.cam_ids,
        cam_sizes=[[v.camera.width, v.camera.height] for v in frameset.views],
        track_id=req.track_id,
        rig_id=req.rig_id,
        instrument_ids=[m["id"] for m in metas],  # by obj_id: the stages' order
        obj_ids=[int(m["obj_id"]) for m in metas],
        # the result's answers follow the order the client asked for
        requested_ids=list(dict.fromkeys(o.instrument_ids or [m["id"] for m in metas])),
        # with no instrument_ids every ready instrument is used: say which others are not
        left_out=[] if o.instrument_ids else _not_ready(gw),
        names=[m["name"] for m in metas],
        options=JobOptions(backends["proposer"], backends["descriptor"], pose),
        submitted_at=submitted_at,
        instruments=instrument_provenance(metas),
        deadline=job_deadline(gw.settings, req.deadline_s),
    )


def _not_ready(gw: _Gateway) -> list[dict[str, Any]]:
    """The registered instruments that are not ready, and why (`LeftOutInstrument`)."""
    return [
        {
            "instrument_id": m["id"],
            "name": m["name"],
            "reason": f"registration {m.get('status')}"
            + (f": {str(m['error'])[:200]}" if m.get("error") else ""),
        }
        for m in gw.store.list_all()
        if m.get("status") != "ready"
    ]


def _queue_full(s: Settings) -> HTTPException:
    return HTTPException(
        429,
        detail={
            "field": "queue",
            "message": f"{s.max_queued_jobs} estimate jobs are queued or running; retry later",
        },
        headers={"Retry-After": str(s.retry_after_s)},
    )


def check_same_request(rec: dict[str, Any], job_id: str, fingerprint: str) -> None:
    """409 when job `job_id` exists for another request (an idempotency key reused)."""
    stored = rec.get("fingerprint")  # absent on records written before fingerprints
    if rec.get("kind") != "estimate" or (stored is not None and stored != fingerprint):
        raise _err(
            409,
            "job_id",
            f"idempotency key {shorten(job_id)} was already used for a different request; "
            "use a new key (or resend the identical request)",
        )
