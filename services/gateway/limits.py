"""Request limits, deadlines and terminal job answers of the gateway.

- A body over its limit gets 413 before it is parsed: from `Content-Length` when sent
  (`install_body_limits`), else while it streams in (chunked uploads: the ASGI receive channel
  is counted, `BodyLimit`), so a 300 MB chunked mesh is cut off at the limit, not read whole.
- Every estimate job has a deadline (`deadline_s` of the request, capped by
  `TOOLSIGHT_JOB_DEADLINE_S`); a job not finished by then is dropped by the worker (expired).
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import FastAPI, HTTPException, Request, Response
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.common.asgi import HttpMiddleware
from services.common.settings import Settings

_ESTIMATE_PATHS = ("/v1/estimate", "/v1/jobs/estimate")
_METADATA_SLACK = 1 << 20  # the metadata part and multipart framing of a mesh upload


def body_limit(settings: Settings, method: str, path: str) -> int | None:
    """The largest accepted body of a route, bytes (None: no limit here)."""
    if method != "POST":
        return None
    if path in _ESTIMATE_PATHS:
        return settings.max_request_bytes
    if path == "/v1/instruments":
        return settings.max_mesh_bytes + _METADATA_SLACK
    return None


def _too_large(limit: int) -> JSONResponse:
    return JSONResponse(
        {"detail": {"field": "body", "message": f"the request body is over {limit} bytes"}},
        status_code=413,
    )


class BodyTooLarge(HTTPException):
    """The streamed body passed its route's limit (raised from the receive channel, so
    whatever is reading the body stops there)."""

    def __init__(self, limit: int) -> None:
        super().__init__(
            413, detail={"field": "body", "message": f"the request body is over {limit} bytes"}
        )


class BodyLimit(HttpMiddleware):
    """ASGI middleware: count the bytes a route receives; past its `body_limit`, the read
    raises `BodyTooLarge` (413) instead of handing on more."""

    def __init__(self, app: ASGIApp, settings_of: Callable[[Scope], Settings]) -> None:
        super().__init__(app)
        self.settings_of = settings_of

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        limit = body_limit(self.settings_of(scope), scope["method"], scope["path"])
        if limit is None:
            await self.app(scope, receive, send)
            return
        seen = 0
        over = started = False

        async def counted() -> Message:
            nonlocal seen, over
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    over = True
                    raise BodyTooLarge(limit)
            return msg

        async def tracked(msg: Message) -> None:
            nonlocal started
            if over:  # whatever the reader made of the cut-off body (e.g. a 400), it is a 413
                if not started:
                    started = True
                    await _too_large(limit)(scope, receive, send)
                return
            started = started or msg["type"] == "http.response.start"
            await send(msg)

        try:
            await self.app(scope, counted, tracked)
        except BaseException:
            # the 413 may come back wrapped (middleware task groups): answer it here
            if not over:
                raise
            if not started:
                await _too_large(limit)(scope, receive, send)


def install_body_limits(app: FastAPI) -> None:
    """413 from `Content-Length` before anything is read, else once the streamed body passes
    the limit."""
    app.add_middleware(BodyLimit, settings_of=lambda scope: scope["app"].state.ctx.settings)

    @app.middleware("http")
    async def _limit(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        limit = body_limit(request.app.state.ctx.settings, request.method, request.url.path)
        if limit is not None:
            try:
                n = int(request.headers.get("content-length", "0"))
            except ValueError:
                return JSONResponse(
                    {"detail": {"field": "content-length", "message": "not an integer"}},
                    status_code=400,
                )
            if n > limit:
                return _too_large(limit)
        return await call_next(request)


async def read_body_limited(request: Request, limit: int) -> None:
    """Read the body (it is then parsed from memory), 413 once it passes `limit` bytes."""
    chunks = []
    n = 0
    async for chunk in request.stream():
        n += len(chunk)
        if n > limit:
            raise HTTPException(
                413, detail={"field": "body", "message": f"the request body is over {limit} bytes"}
            )
        chunks.append(chunk)
    request._body = b"".join(chunks)  # Starlette's form parser reads the cached body


def job_deadline(settings: Settings, deadline_s: float | None) -> float:
    """Epoch seconds by which a job submitted now must finish."""
    span = settings.job_deadline_s
    if deadline_s is not None:
        span = min(deadline_s, span)
    return time.time() + span


def instrument_provenance(metas: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """What identifies each requested instrument's model (carried into the result)."""
    return [
        {
            "instrument_id": m["id"],
            "obj_id": int(m["obj_id"]),
            "mesh_hash": m.get("mesh_hash"),
            "templates_key": (m.get("templates") or {}).get("cache_key"),
            "registered_at": m.get("created_at"),
        }
        for m in metas
    ]


def terminal_response(job_id: str, rec: dict[str, Any] | None, settings: Settings) -> JSONResponse:
    """The answer of a synchronous estimate whose job ended without a result (or vanished)."""
    retry = {"Retry-After": str(settings.retry_after_s)}
    if rec is None:
        return JSONResponse(
            {
                "detail": {
                    "job_id": job_id,
                    "status": "lost",
                    "message": "the job record is gone (Redis lost its data?); retry with the "
                    "same idempotency key",
                }
            },
            status_code=503,
            headers=retry,
        )
    status = rec["status"]
    if status == "cancelled":
        code = 409
    elif status == "expired":
        code = 504
    else:
        code = int(rec.get("error_code") or 500)
    return JSONResponse(
        {"detail": {"job_id": job_id, "status": status, "message": rec.get("error")}},
        status_code=code,
        headers=retry if code in (503, 429) else None,
    )
