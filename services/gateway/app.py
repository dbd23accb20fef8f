"""Gateway: the public `/v1` API.

- `POST /v1/instruments` (multipart: `mesh` file + `metadata` JSON) -> 202; the templates worker
  renders and caches the templates via the registration stream. `GET /v1/instruments`,
  `GET /v1/instruments/{id}`, `DELETE /v1/instruments/{id}`.
- `POST /v1/estimate` (multipart: `request` JSON + image parts, see `schemas`): validated,
  frames stored once in Redis (TTL), a job queued on the estimate stream, and the result
  awaited until the deadline (504 with the job id after it). `POST /v1/jobs/estimate` -> 202,
  `GET /v1/jobs/{id}`.
"""

from __future__ import annotations

import logging
import uuid
from typing import Annotated, Any

from fastapi import (
    Depends,
    FastAPI,
    File,
    Form,
    HTTPException,
    Query,
    Request,
    Response,
    UploadFile,
)
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile as StarletteUpload

from services.common.app import ServiceContext, context, create_service_app
from services.common.auth import install_api_key_auth
from services.common.frames import FrameStore
from services.common.metrics import keep_metrics_outermost
from services.common.model_store import ModelStore, ModelStoreError, UnknownInstrumentError
from services.common.queue import JobQueue, check_client_job_id
from services.common.redact import redact_paths
from services.common.rig_store import RigStore
from services.common.settings import Settings
from services.gateway import ESTIMATE_GROUP, ESTIMATE_STREAM
from services.gateway.estimate_jobs import submit_estimate
from services.gateway.limits import (
    install_body_limits,
    read_body_limited,
    terminal_response,
)
from services.gateway.openapi import install_openapi
from services.gateway.pagination import instruments_page
from services.gateway.readiness import StackReadiness
from services.gateway.rigs import FlaggedCameras
from services.gateway.rigs import create_router as rigs_router
from services.gateway.schemas import (
    EstimateRequest,
    EstimateResult,
    InstrumentAccepted,
    InstrumentInfo,
    InstrumentMetadata,
    JobAccepted,
    JobStatus,
)
from services.gateway.uploads import mesh_validator
from services.gateway.validation import (
    InputError,
    check_printable,
    check_symmetries,
    install_error_shapes,
    parse_json_part,
    refuse_duplicate_parts,
    validation_detail,
)
from services.supervision import SupervisorCollector
from services.templates import REGISTRATION_GROUP, REGISTRATION_STREAM

log = logging.getLogger("services.gateway")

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


def _with_request_schemas(app: FastAPI) -> None:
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


class _Gateway:
    def __init__(self, ctx: ServiceContext) -> None:
        s = ctx.settings
        self.settings = s
        self.store = ModelStore(s.model_store)
        probe = self.store.root / ".write-probe"
        probe.write_text("ok")  # readiness needs a writable store
        probe.unlink()
        if s.readiness_probes_stages:  # /readyz names a stage or supervised child that is down
            ctx.readiness_checks.append(StackReadiness(s, ctx.redis).reason)
        # restarts and states of `toolsight serve`'s children in /metrics
        ctx.metrics.registry.register(SupervisorCollector(ctx.redis, s.namespace))
        self.rigs = RigStore(s.model_store)
        ctx.metrics.registry.register(FlaggedCameras(self.rigs))  # the calibration check
        self.frames = FrameStore(ctx.redis, s.namespace, s.frame_ttl_s)
        self.jobs = JobQueue(
            ctx.redis, s.namespace, ESTIMATE_STREAM, ESTIMATE_GROUP, job_ttl_s=s.job_ttl_s
        )
        self.registrations = JobQueue(
            ctx.redis, s.namespace, REGISTRATION_STREAM, REGISTRATION_GROUP, job_ttl_s=s.job_ttl_s
        )
        # no Redis call here: the gateway becomes ready whenever Redis answers (readyz), and
        # the workers create the consumer groups (reading the streams from their start)


def _err(status: int, field: str, message: str) -> HTTPException:
    return HTTPException(status, detail={"field": field, "message": message})


async def _single_registration_parts(request: Request) -> None:
    await refuse_duplicate_parts(request, ("mesh", "metadata"))


async def _parse_estimate(request: Request) -> tuple[EstimateRequest, dict[str, bytes]]:
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("multipart/form-data"):
        raise _err(415, "content-type", "send multipart/form-data: a `request` JSON part + images")
    limit = context(request).settings.max_request_bytes
    await read_body_limited(request, limit)  # 413 beyond the limit, before parsing
    form = await request.form(max_files=256, max_fields=16, max_part_size=limit)
    parts = form.getlist("request")
    if not parts:
        raise _err(422, "request", "the multipart body needs a `request` part (JSON)")
    if len(parts) > 1:
        raise _err(422, "request", "part sent more than once")
    part = parts[0]
    raw = await part.read() if isinstance(part, StarletteUpload) else part
    try:
        data = parse_json_part(raw, "request")
        req = EstimateRequest.model_validate(data)
    except InputError as e:
        raise e.http() from None
    except ValidationError as e:
        # no echoed input: it may hold NaN/Inf (which JSON cannot carry) or be huge
        raise HTTPException(
            422, detail=validation_detail(e.errors(include_url=False), "request")
        ) from None
    max_views = context(request).settings.max_views
    if len(req.views) > max_views:
        raise _err(413, "request.views", f"{len(req.views)} views, the limit is {max_views}")
    files: dict[str, bytes] = {}
    for name, value in form.multi_items():
        if name == "request":
            continue
        if name in files:
            raise _err(422, name, "part sent twice")
        if isinstance(value, StarletteUpload):
            files[name] = await value.read()
        else:
            raise _err(422, name, "image parts must be files")
    return req, files


def _job_id(req: EstimateRequest, request: Request) -> str:
    job_id = req.job_id or request.headers.get("idempotency-key") or uuid.uuid4().hex
    try:
        return check_client_job_id(job_id)
    except ValueError as e:
        raise _err(422, "job_id", str(e).split(": ", 1)[-1]) from None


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


def create_app(settings: Settings | None = None) -> FastAPI:
    app = create_service_app(
        "gateway",
        title="toolsight gateway",
        description=(
            "Register instrument CAD models and estimate their 6D poses from synchronized, "
            "calibrated multi-view frame sets (mm, OpenCV cameras, T_a_from_b naming)."
        ),
        init=_Gateway,
        settings=settings,
    )
    install_body_limits(app)
    install_error_shapes(app)
    install_api_key_auth(app, app.state.ctx.settings, app.state.ctx.log)
    _with_request_schemas(app)
    install_openapi(app)  # security, Idempotency-Key, Location, each route's errors

    # --- instruments -----------------------------------------------------------------------

    @app.post(
        "/v1/instruments",
        status_code=202,
        response_model=InstrumentAccepted,
        tags=["instruments"],
        summary="register a mesh (OBJ/PLY/STL/GLB/GLTF or zip) + metadata JSON",
    )
    def register(
        request: Request,
        response: Response,
        _parts: Annotated[None, Depends(_single_registration_parts)],
        mesh: Annotated[
            UploadFile, File(description="the mesh file or a zip with mesh + textures")
        ],
        metadata: Annotated[str, Form(description="InstrumentMetadata as JSON")],
    ) -> InstrumentAccepted:
        gw: _Gateway = context(request).backend
        try:
            meta_in = InstrumentMetadata.model_validate(parse_json_part(metadata, "metadata"))
            check_symmetries(meta_in.symmetries_discrete, meta_in.symmetries_continuous, "metadata")
            check_printable(mesh.filename or "", "mesh")
        except InputError as e:
            raise e.http() from None
        except ValidationError as e:
            raise HTTPException(
                422, detail=validation_detail(e.errors(include_url=False), "metadata")
            ) from None
        data = mesh.file.read(gw.settings.max_mesh_bytes + 1)
        try:
            meta = gw.store.create(
                filename=mesh.filename or "",
                data=data,
                name=meta_in.name,
                units=meta_in.units,
                obj_id=meta_in.obj_id,
                center=meta_in.center,
                symmetries_discrete=meta_in.symmetries_discrete,
                symmetries_continuous=[s.model_dump() for s in meta_in.symmetries_continuous],
                mesh_file=meta_in.mesh_file,
                max_bytes=gw.settings.max_mesh_bytes,
                max_zip_ratio=gw.settings.max_zip_ratio,
                validate=mesh_validator(
                    meta_in.units, gw.settings.max_mesh_faces, meta_in.check_extents
                ),
            )
        except ModelStoreError as e:
            status = 409 if e.field == "obj_id" else e.status
            message = redact_paths(str(e).split(": ", 1)[-1], gw.settings)
            raise _err(status, e.field, message) from None
        job_id = f"register-{meta['id']}"
        gw.registrations.submit(job_id, "register", {"instrument_id": meta["id"]})
        response.headers["Location"] = f"/v1/instruments/{meta['id']}"
        return InstrumentAccepted(
            id=meta["id"],
            obj_id=meta["obj_id"],
            status=meta["status"],
            job_id=job_id,
            status_url=f"/v1/instruments/{meta['id']}",
        )

    @app.get(
        "/v1/instruments",
        response_model=list[InstrumentInfo],
        tags=["instruments"],
        summary="registered instruments by obj_id, a page at a time (Link: rel=next)",
    )
    def list_instruments(
        request: Request,
        response: Response,
        limit: Annotated[int, Query(ge=1, le=1000, description="at most this many")] = 100,
        cursor: Annotated[
            str | None, Query(max_length=16, description="the next page's cursor (Link header)")
        ] = None,
    ) -> list[InstrumentInfo]:
        gw: _Gateway = context(request).backend
        page, link = instruments_page(gw.store.list_all(), limit, cursor, request.url.path)
        if link is not None:
            response.headers["Link"] = link
        return [InstrumentInfo.model_validate(m) for m in page]

    @app.get("/v1/instruments/{instrument_id}", response_model=InstrumentInfo, tags=["instruments"])
    def get_instrument(instrument_id: str, request: Request) -> InstrumentInfo:
        gw: _Gateway = context(request).backend
        try:
            return InstrumentInfo.model_validate(gw.store.get(instrument_id))
        except UnknownInstrumentError as e:
            raise _err(404, "instrument_id", str(e)) from None

    @app.delete("/v1/instruments/{instrument_id}", status_code=204, tags=["instruments"])
    def delete_instrument(instrument_id: str, request: Request) -> Response:
        gw: _Gateway = context(request).backend
        try:
            gw.store.delete(instrument_id)
        except UnknownInstrumentError as e:
            raise _err(404, "instrument_id", str(e)) from None
        gw.registrations.forget(f"register-{instrument_id}")  # its record goes with it
        return Response(status_code=204)

    # --- estimate --------------------------------------------------------------------------

    @app.post(
        "/v1/estimate",
        response_model=EstimateResult,
        tags=["estimate"],
        summary="poses of one frame set, synchronously (504 with the job id past the deadline)",
        openapi_extra=_MULTIPART_DOC,
        responses={504: {"description": "deadline passed; poll /v1/jobs/{job_id}"}},
    )
    async def estimate(request: Request) -> Any:
        gw: _Gateway = context(request).backend
        req, files = await _parse_estimate(request)
        job_id = _job_id(req, request)
        await run_in_threadpool(submit_estimate, gw, req, files, job_id, True)
        timeout = min(
            req.timeout_s or gw.settings.estimate_timeout_s, gw.settings.estimate_timeout_s
        )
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

    @app.post(
        "/v1/jobs/estimate",
        status_code=202,
        response_model=JobAccepted,
        tags=["jobs"],
        summary="queue an estimate job (same body as /v1/estimate)",
        openapi_extra=_MULTIPART_DOC,
    )
    async def submit_job(request: Request, response: Response) -> JobAccepted:
        gw: _Gateway = context(request).backend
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
        gw: _Gateway = context(request).backend
        try:
            rec = gw.jobs.job(job_id)
        except ValueError as e:
            raise _err(422, "job_id", str(e)) from None
        if rec is None or rec.get("kind") != "estimate":
            raise _err(404, "job_id", f"no estimate job {job_id}")
        return _job_status(rec)

    @app.delete("/v1/jobs/{job_id}", response_model=JobStatus, tags=["jobs"])
    def cancel_job(job_id: str, request: Request) -> JobStatus:
        """Cancel a queued or running job (a worker drops it at its next stage boundary); a
        finished job is returned unchanged."""
        gw: _Gateway = context(request).backend
        try:
            rec = gw.jobs.job(job_id)
        except ValueError as e:
            raise _err(422, "job_id", str(e)) from None
        if rec is None or rec.get("kind") != "estimate":
            raise _err(404, "job_id", f"no estimate job {job_id}")
        gw.jobs.terminate(job_id, "cancelled", "cancelled by the client", 409)
        rec = gw.jobs.job(job_id)
        assert rec is not None
        return _job_status(rec)

    # overlays, previews, recent jobs, demo and the web viewer (services/gateway/viewer.py)
    from services.gateway.viewer import create_router as viewer_router

    app.include_router(viewer_router())
    app.include_router(rigs_router())  # /v1/rigs (services/gateway/rigs.py)
    keep_metrics_outermost(app)  # 401/403/413 of the middlewares above are counted by route
    return app


app = create_app()
