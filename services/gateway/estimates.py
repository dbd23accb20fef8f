"""The estimate and job routes of the gateway: `POST /v1/estimate` (multipart: `request` JSON +
image parts, see `schemas`): validated, frames stored once in Redis (TTL), a job queued on the
estimate stream (`estimate_jobs.submit_estimate`), and the result awaited until the deadline
(504 with the job id after it); `POST /v1/jobs/estimate` -> 202, `GET /v1/jobs/{id}`,
`DELETE /v1/jobs/{id}` (cancel)."""

from __future__ import annotations

import uuid
from typing import Any

from fastapi import FastAPI, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile as StarletteUpload

from services.common.app import context
from services.common.queue import check_client_job_id
from services.gateway.estimate_jobs import submit_estimate
from services.gateway.limits import read_body_limited, terminal_response
from services.gateway.schemas import EstimateRequest, EstimateResult, JobAccepted, JobStatus
from services.gateway.state import GatewayState, gateway_state
from services.gateway.validation import field_error, parse_model_part

_MULTIPART_DOC: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["request"],
                    "properties": {
                        "request": {
                            "$ref": "#/components/schemas/EstimateRequest",
                            "description": "EstimateRequest as JSON (see its schema)",
                        }
                    },
                    "additionalProperties": {
                        "type": "string",
                        "format": "binary",
                        "description": "image parts named by the views (rgb_<cam_id>, "
                        "depth_<cam_id> by default)",
                    },
                },
                "encoding": {"request": {"contentType": "application/json"}},
            }
        },
    }
}


def with_request_schemas(app: FastAPI) -> None:
    """Put `EstimateRequest` (parsed by hand from its multipart part) into the OpenAPI
    components, so clients and fuzzers see the structure of the `request` part."""
    base = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        doc = base()
        defs = EstimateRequest.model_json_schema(ref_template="#/components/schemas/{model}")
        comps = doc.setdefault("components", {}).setdefault("schemas", {})
        comps.update(defs.pop("$defs", {}))
        comps["EstimateRequest"] = defs
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]


async def _parse_estimate(request: Request) -> tuple[EstimateRequest, dict[str, bytes]]:
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("multipart/form-data"):
        raise field_error(
            415, "content-type", "send multipart/form-data: a `request` JSON part + images"
        )
    limit = context(request).settings.max_request_bytes
    await read_body_limited(request, limit)  # 413 beyond the limit, before parsing
    form = await request.form(max_files=256, max_fields=16, max_part_size=limit)
    parts = form.getlist("request")
    if not parts:
        raise field_error(422, "request", "the multipart body needs a `request` part (JSON)")
    if len(parts) > 1:
        raise field_error(422, "request", "part sent more than once")
    part = parts[0]
    raw = await part.read() if isinstance(part, StarletteUpload) else part
    req = parse_model_part(EstimateRequest, raw, "request")
    max_views = context(request).settings.max_views
    if len(req.views) > max_views:
        raise field_error(413, "request.views", f"{len(req.views)} views, the limit is {max_views}")
    files: dict[str, bytes] = {}
    for name, value in form.multi_items():
        if name == "request":
            continue
        if name in files:
            raise field_error(422, name, "part sent twice")
        if isinstance(value, StarletteUpload):
            files[name] = await value.read()
        else:
            raise field_error(422, name, "image parts must be files")
    return req, files


def _job_id(req: EstimateRequest, request: Request) -> str:
    job_id = req.job_id or request.headers.get("idempotency-key") or uuid.uuid4().hex
    try:
        return check_client_job_id(job_id)
    except ValueError as e:
        raise field_error(422, "job_id", str(e).split(": ", 1)[-1]) from None


def _job_status(rec: dict[str, Any]) -> JobStatus:
    return JobStatus(
        job_id=rec["job_id"],
        status=rec["status"],
        created_at=float(rec["created_at"]),
        updated_at=float(rec["updated_at"]),
        attempts=int(rec["attempts"]),
        error=rec.get("error"),
        error_code=int(rec["error_code"]) if rec.get("error_code") else None,
        result=EstimateResult.model_validate(rec["result"]) if rec.get("result") else None,
    )


def estimate_job(gw: GatewayState, job_id: str, unknown: str = "") -> dict[str, Any]:
    """The record of estimate job `job_id` (422 a malformed id, 404 unknown: the message ends
    in `unknown`)."""
    try:
        rec = gw.jobs.job(job_id)
    except ValueError as e:
        raise field_error(422, "job_id", str(e)) from None
    if rec is None or rec.get("kind") != "estimate":
        raise field_error(404, "job_id", f"no estimate job {job_id}{unknown}")
    return rec


async def _estimate(gw: GatewayState, req: EstimateRequest, job_id: str) -> Any:
    """The result of the submitted job `job_id` once done, its terminal error, or 504 past
    the deadline."""
    timeout = min(req.timeout_s or gw.settings.estimate_timeout_s, gw.settings.estimate_timeout_s)
    rec = await run_in_threadpool(gw.jobs.wait, job_id, timeout)
    if rec is None or rec["status"] in ("failed", "cancelled", "expired"):
        return terminal_response(job_id, rec, gw.settings)
    if rec["status"] == "done":
        return EstimateResult.model_validate(rec["result"])
    return JSONResponse(
        {
            "detail": {
                "job_id": job_id,
                "status": rec["status"],
                "status_url": f"/v1/jobs/{job_id}",
                "message": f"deadline of {timeout:g} s passed",
            }
        },
        status_code=504,
    )


def add_routes(app: FastAPI) -> None:
    """The estimate and job routes, on the app itself (after the instrument routes)."""

    @app.post(
        "/v1/estimate",
        response_model=EstimateResult,
        tags=["estimate"],
        summary="poses of one frame set, synchronously (504 with the job id past the deadline)",
        openapi_extra=_MULTIPART_DOC,
        responses={504: {"description": "deadline passed; poll /v1/jobs/{job_id}"}},
    )
    async def estimate(request: Request) -> Any:
        gw = gateway_state(request)
        req, files = await _parse_estimate(request)
        job_id = _job_id(req, request)
        await run_in_threadpool(submit_estimate, gw, req, files, job_id, True)
        return await _estimate(gw, req, job_id)

    @app.post(
        "/v1/jobs/estimate",
        status_code=202,
        response_model=JobAccepted,
        tags=["jobs"],
        summary="queue an estimate job (same body as /v1/estimate)",
        openapi_extra=_MULTIPART_DOC,
    )
    async def submit_job(request: Request, response: Response) -> JobAccepted:
        gw = gateway_state(request)
        req, files = await _parse_estimate(request)
        job_id = _job_id(req, request)
        await run_in_threadpool(submit_estimate, gw, req, files, job_id)
        rec = gw.jobs.job(job_id)
        response.headers["Location"] = f"/v1/jobs/{job_id}"
        return JobAccepted(
            job_id=job_id,
            status=rec["status"] if rec else "queued",
            status_url=f"/v1/jobs/{job_id}",
        )

    @app.get("/v1/jobs/{job_id}", response_model=JobStatus, tags=["jobs"])
    def get_job(job_id: str, request: Request) -> JobStatus:
        return _job_status(estimate_job(gateway_state(request), job_id))

    @app.delete("/v1/jobs/{job_id}", response_model=JobStatus, tags=["jobs"])
    def cancel_job(job_id: str, request: Request) -> JobStatus:
        """Cancel a queued or running job (a worker drops it at its next stage boundary); a
        finished job is returned unchanged."""
        gw = gateway_state(request)
        estimate_job(gw, job_id)
        gw.jobs.terminate(job_id, "cancelled", "cancelled by the client", 409)
        rec = gw.jobs.job(job_id)
        assert rec is not None
        return _job_status(rec)
