"""The gateway's viewer routes: overlay PNGs of jobs, template previews, recent jobs, the demo
scene, and the web viewer itself (plain HTML/JS/CSS from `services/gateway/viewer/`).

- `GET /v1/jobs/{job_id}/views/{cam_id}/overlay.png[?coarse=true]`: the overlay of one camera
  of a done job (`services.gateway.overlays`); 404 when the job or view is unknown, the job
  failed, or its frames expired before the overlay was first asked for; 409 while it runs.
- `GET /v1/instruments/{id}/preview.png`: 8 of its rendered templates (409 until ready).
- `GET /v1/jobs?limit=N`: the most recent estimate jobs (newest first, from the job stream).
- `POST /v1/demo`: the bundled demo scene (`services.gateway.demo_scene`).
- `GET /viewer/` (and `/` redirects there): the web viewer.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import FileResponse, RedirectResponse
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from services.common.app import ServiceContext, context
from services.common.model_store import UnknownInstrumentError
from services.gateway.estimate_jobs import submit_estimate
from services.gateway.estimates import estimate_job
from services.gateway.overlays import (
    OverlayRenderer,
    OverlayUnavailableError,
    template_preview_png,
)
from services.gateway.pagination import check_stream_cursor, next_link
from services.gateway.schemas import EstimateRequest
from services.gateway.state import GatewayState, gateway_state
from services.gateway.validation import field_error

STATIC_DIR = Path(__file__).resolve().parent / "viewer"
#: The viewer's files (served by name; nothing else under STATIC_DIR is reachable).
STATIC_FILES = {
    "index.html": "text/html; charset=utf-8",
    "viewer.js": "text/javascript; charset=utf-8",
    "viewer.css": "text/css; charset=utf-8",
}
_PNG: dict[int | str, dict[str, Any]] = {
    200: {"content": {"image/png": {}}, "description": "PNG image"}
}


class JobSummary(BaseModel):
    job_id: str
    status: str
    created_at: float
    updated_at: float
    cam_ids: list[int] = Field(default_factory=list)
    instruments: list[str] = Field(default_factory=list, description="names looked for")
    error: str | None = None


class DemoInstrument(BaseModel):
    id: str
    name: str
    status: str
    progress: float


class DemoStatus(BaseModel):
    status: Literal["registering", "queued"] = Field(
        description="registering: the demo instruments' templates are rendering, call again; "
        "queued: a job of the demo frame set was queued"
    )
    instruments: list[DemoInstrument]
    job_id: str | None = None
    status_url: str | None = None
    scene: dict[str, Any] = Field(default_factory=dict)


def _png(data: bytes) -> Response:
    return Response(data, media_type="image/png", headers={"Cache-Control": "private, max-age=600"})


def create_router() -> APIRouter:
    """The viewer's routes, in this order: overlays and previews, recent jobs, the demo, the
    web viewer's files."""
    router = APIRouter()
    _add_overlay(router)
    _add_preview(router)
    _add_recent_jobs(router)
    _add_demo(router)
    _add_static(router)
    return router


def _add_overlay(router: APIRouter) -> None:
    state: dict[str, OverlayRenderer] = {}

    def overlays(ctx: ServiceContext) -> OverlayRenderer:
        if "r" not in state:
            gw: GatewayState = ctx.backend
            s = gw.settings
            state["r"] = OverlayRenderer(
                ctx.redis, s.namespace, gw.frames, gw.store, s.job_ttl_s, s.frame_ttl_s
            )
        return state["r"]

    @router.get(
        "/v1/jobs/{job_id}/views/{cam_id}/overlay.png",
        tags=["jobs"],
        summary="overlay of one camera of a done job (masklets, boxes, contour points, pose)",
        response_class=Response,
        responses={
            **_PNG,
            404: {"description": "unknown job or view, job failed, or frames expired"},
            409: {"description": "the job is not done yet"},
        },
    )
    async def job_overlay(
        job_id: str,
        cam_id: int,
        request: Request,
        coarse: bool = Query(False, description="also draw the coarse pose's outline (grey)"),
    ) -> Response:
        ctx = context(request)
        gw: GatewayState = ctx.backend
        ov = overlays(ctx)
        rec = await run_in_threadpool(estimate_job, gw, job_id, " (unknown, or expired)")
        hit = await run_in_threadpool(ov.cached, job_id, cam_id, coarse)
        if hit is None:
            try:
                hit = await ctx.run(ov.png, rec, cam_id, coarse)
            except OverlayUnavailableError as e:
                raise field_error(e.status, e.field, str(e)) from None
        return _png(hit)


def _add_preview(router: APIRouter) -> None:

    @router.get(
        "/v1/instruments/{instrument_id}/preview.png",
        tags=["instruments"],
        summary="8 of the instrument's rendered templates (a preview strip)",
        response_class=Response,
        responses={**_PNG, 404: {"description": "unknown"}, 409: {"description": "not ready"}},
    )
    def instrument_preview(instrument_id: str, request: Request) -> Response:
        gw = gateway_state(request)
        try:
            meta = gw.store.get(instrument_id)
            return _png(template_preview_png(gw.store, meta))
        except UnknownInstrumentError as e:
            raise field_error(404, "instrument_id", str(e)) from None
        except OverlayUnavailableError as e:
            raise field_error(e.status, e.field, str(e)) from None


def _add_recent_jobs(router: APIRouter) -> None:

    @router.get(
        "/v1/jobs",
        response_model=list[JobSummary],
        tags=["jobs"],
        summary="the most recent estimate jobs, newest first, a page at a time (Link: rel=next)",
    )
    def recent_jobs(
        request: Request,
        response: Response,
        limit: int = Query(20, ge=1, le=200, description="at most this many"),
        cursor: str | None = Query(
            None, max_length=41, description="the next page's cursor (Link header)"
        ),
    ) -> list[JobSummary]:
        gw = gateway_state(request)
        jids, last_id = _recent_job_ids(gw, limit, cursor)
        if last_id is not None:
            response.headers["Link"] = next_link(request.url.path, limit, last_id)
        return _job_summaries(gw, jids)


def _recent_job_ids(
    gw: GatewayState, limit: int, cursor: str | None
) -> tuple[list[str], str | None]:
    """Up to `limit` estimate job ids from the job stream, newest first (before `cursor`), and
    the next page's cursor (None on the last page)."""
    entries: Any = gw.jobs.r.xrevrange(
        gw.jobs.stream, max=check_stream_cursor(cursor), count=limit * 2
    )
    seen: list[str] = []
    last_id: str | None = None  # the last entry this page covers: the next page's cursor
    stopped = False
    for entry_id, fields in entries or []:
        f = {_s(k): _s(v) for k, v in (fields or {}).items()}
        if f.get("kind") == "estimate" and f.get("job_id") and f["job_id"] not in seen:
            if len(seen) == limit:
                stopped = True
                break
            seen.append(f["job_id"])
        last_id = _s(entry_id)
    if last_id is not None and (stopped or len(entries or []) == limit * 2):
        return seen, last_id
    return seen, None


def _job_summaries(gw: GatewayState, job_ids: list[str]) -> list[JobSummary]:
    """The summaries of those jobs whose records have not expired, in the given order."""
    r = gw.jobs.r
    out: list[JobSummary] = []
    for jid in job_ids:
        raw = r.hmget(gw.jobs.job_key(jid), ["status", "created_at", "updated_at", "error"])
        status, created, updated, error = (_s(v) if v is not None else None for v in raw)
        if status is None:  # expired
            continue
        req = gw.jobs.r.hget(gw.jobs.job_key(jid), "request")
        body: dict[str, Any] = _json(req)
        out.append(
            JobSummary(
                job_id=jid,
                status=status,
                created_at=float(created or 0.0),
                updated_at=float(updated or 0.0),
                cam_ids=[int(c) for c in body.get("cam_ids", [])],
                instruments=[str(n) for n in body.get("names", [])],
                error=error or None,
            )
        )
    return out


def _add_demo(router: APIRouter) -> None:

    @router.post(
        "/v1/demo",
        response_model=DemoStatus,
        status_code=202,
        tags=["viewer"],
        summary="run the bundled demo scene: registers its instruments, then queues a job",
    )
    async def run_demo(request: Request, response: Response) -> DemoStatus:
        """202 either way: `queued` (Location: the job) or `registering` (Location: the
        instrument list; post again once they are ready)."""
        ctx = context(request)
        gw: GatewayState = ctx.backend
        t0 = time.perf_counter()
        out = await ctx.run(_demo, gw, ctx, t0)
        response.headers["Location"] = out.status_url or "/v1/instruments"
        return out


def _add_static(router: APIRouter) -> None:

    @router.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("viewer/")  # relative: works behind a prefix

    @router.get("/viewer", include_in_schema=False)
    def viewer_slash() -> RedirectResponse:
        return RedirectResponse("viewer/")  # relative: works behind a prefix

    @router.get("/viewer/", include_in_schema=False)
    def viewer_index() -> FileResponse:
        return _static("index.html")

    @router.get("/viewer/{name}", include_in_schema=False)
    def viewer_file(name: str) -> FileResponse:
        return _static(name)


def _static(name: str) -> FileResponse:
    if name not in STATIC_FILES:
        raise field_error(404, "path", f"no viewer file {name!r}")
    return FileResponse(
        STATIC_DIR / name, media_type=STATIC_FILES[name], headers={"Cache-Control": "no-cache"}
    )


def _s(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _json(v: Any) -> dict[str, Any]:
    import json

    if v is None:
        return {}
    try:
        d = json.loads(v)
    except ValueError:
        return {}
    return d if isinstance(d, dict) else {}


def _demo(gw: GatewayState, ctx: ServiceContext, t0: float) -> DemoStatus:
    """Set up the demo (on the compute thread: synthesis renders) and queue its job."""
    from services.gateway import demo_scene

    with demo_scene.demo_lock(ctx.redis, gw.settings.namespace):
        root = demo_scene.ensure_dataset(gw.store)
        ins = demo_scene.ensure_instruments(
            gw.store, gw.registrations, root, gw.settings.max_mesh_bytes
        )
    listed = [
        DemoInstrument(
            id=m["id"],
            name=m["name"],
            status=m["status"],
            progress=float(m.get("progress", 0.0)),
        )
        for m in ins.metas.values()
    ]
    scene = {
        "key": demo_scene.DEMO_KEY,
        "cameras": len(demo_scene.DEMO_CONFIG.cameras),
        "size": [demo_scene.DEMO_CONFIG.width, demo_scene.DEMO_CONFIG.height],
        "setup_s": round(time.perf_counter() - t0, 3),
    }
    if ins.failed:
        bad = ins.failed[0]
        raise field_error(
            502,
            "instruments",
            f"demo instrument {bad['id']} ({bad['name']}) failed to register: {bad.get('error')}; "
            f"DELETE /v1/instruments/{bad['id']} and run the demo again",
        )
    if not ins.ready:
        return DemoStatus(status="registering", instruments=listed, scene=scene)
    request, files = demo_scene.demo_request(root, [m["id"] for m in ins.metas.values()])
    req = EstimateRequest.model_validate(request)
    job_id = submit_estimate(gw, req, files, str(req.job_id))
    return DemoStatus(
        status="queued",
        instruments=listed,
        job_id=job_id,
        status_url=f"/v1/jobs/{job_id}",
        scene=scene,
    )
