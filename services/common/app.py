"""The shared shape of every HTTP service: app factory + lifespan that loads the backends once
(in the service's compute thread), `/healthz`, `/readyz`, `/metrics`, JSON logs with job ids.

A stage's compute runs on one dedicated thread per process: the renderer's GL context and the
backends belong to that thread (STYLE: one pipeline per thread), requests queue for it, and the
service scales by replicas.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import os
import socket
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from dataclasses import dataclass
from typing import Any, Protocol, TypedDict, TypeVar

import redis
from fastapi import FastAPI, HTTPException, Request, Response
from fastapi.responses import JSONResponse

from services.common.auth import install_internal_token
from services.common.http import Endpoint
from services.common.logs import configure_logging, job_id_var
from services.common.metrics import ServiceMetrics, install_metrics, keep_metrics_outermost
from services.common.redact import redact_paths
from services.common.settings import Settings, get_settings

T = TypeVar("T")

#: Identifies this process in stage responses (which replica served a call).
REPLICA = f"{socket.gethostname()}:{os.getpid()}"


class StageTiming(TypedDict):
    """The fields every stage answer ends with (`XResponse(..., **stage_timing(t0))`)."""

    seconds: float
    replica: str


def stage_timing(t0: float) -> StageTiming:
    """A stage answer's compute seconds since `t0` (`time.perf_counter()`) and this replica."""
    return StageTiming(seconds=time.perf_counter() - t0, replica=REPLICA)


def redis_client(settings: Settings) -> redis.Redis:
    return redis.Redis.from_url(
        settings.redis_url, socket_timeout=30, socket_connect_timeout=2, health_check_interval=30
    )


def redis_ok(client: redis.Redis) -> str | None:
    """None when Redis answers PING, else the reason."""
    try:
        client.ping()
        return None
    except redis.RedisError as e:
        return f"redis unreachable: {type(e).__name__}: {e}"


class ServiceContext:
    """Per-process state of a service: settings, Redis, metrics, the compute thread and the
    loaded backend object (whatever `init` returned)."""

    def __init__(self, service: str, settings: Settings) -> None:
        self.service = service
        self.settings = settings
        self.log = logging.getLogger(f"services.{service}")
        self.redis = redis_client(settings)
        self.metrics = ServiceMetrics(service)
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=service)
        self.backend: Any = None
        self.load_error: str | None = None
        #: more readiness checks (None = fine, else the reason), asked after Redis
        self.readiness_checks: list[Callable[[], str | None]] = []

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """Run `fn(*args)` on the compute thread, keeping the caller's job id in the logs."""
        loop = asyncio.get_running_loop()
        job = job_id_var.get()

        def call() -> T:
            token = job_id_var.set(job)
            try:
                return fn(*args)
            finally:
                job_id_var.reset(token)

        return await loop.run_in_executor(self.executor, call)

    def not_ready_reason(self) -> str | None:
        if self.load_error is not None:
            return f"backends failed to load: {self.load_error}"
        if self.backend is None:
            return "backends are loading"
        reason = redis_ok(self.redis)
        for check in self.readiness_checks:
            if reason is not None:
                break
            reason = check()
        return reason


def create_service_app(
    service: str,
    *,
    title: str,
    description: str,
    init: Callable[[ServiceContext], Any] | None = None,
    settings: Settings | None = None,
    version: str = "1",
) -> FastAPI:
    """A FastAPI app with the common endpoints; `init(ctx)` runs once on the compute thread
    at startup and its return value becomes `ctx.backend` (readiness waits for it)."""
    settings = settings or get_settings()
    configure_logging(service, settings.log_level)
    ctx = ServiceContext(service, settings)
    app = FastAPI(
        title=title, description=description, version=version, lifespan=_lifespan(ctx, init)
    )
    app.state.ctx = ctx
    install_metrics(app, ctx.metrics)
    if service != "gateway":
        install_internal_token(app, settings, service)
    _install_redis_errors_and_job_ids(app, ctx)
    _add_health_routes(app, ctx)
    keep_metrics_outermost(app)  # the gateway calls it again after its own middlewares
    return app


def _lifespan(
    ctx: ServiceContext, init: Callable[[ServiceContext], Any] | None
) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """Startup: `init(ctx)` on the compute thread -> `ctx.backend` (or `ctx.load_error`)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        t0 = time.perf_counter()
        try:
            ctx.backend = await ctx.run(init, ctx) if init is not None else True
            ctx.log.info("backends loaded", extra={"fields": {"seconds": time.perf_counter() - t0}})
        except Exception as e:  # readiness reports it; the process stays up for /healthz
            ctx.load_error = f"{type(e).__name__}: {e}"
            ctx.log.exception("backends failed to load")
        yield
        ctx.executor.shutdown(wait=False, cancel_futures=True)
        ctx.redis.close()

    return lifespan


def _install_redis_errors_and_job_ids(app: FastAPI, ctx: ServiceContext) -> None:
    """503 + Retry-After while Redis is away; the `X-Job-Id` header in the logs."""
    settings = ctx.settings

    @app.exception_handler(redis.RedisError)
    async def _redis_down(request: Request, exc: redis.RedisError) -> JSONResponse:
        # fail fast with a retryable status instead of a 500 (or a hang) while Redis is away
        ctx.log.warning("redis unavailable", extra={"fields": {"error": type(exc).__name__}})
        return JSONResponse(
            {"detail": {"field": "redis", "message": f"Redis unavailable ({type(exc).__name__})"}},
            status_code=503,
            headers={"Retry-After": str(settings.retry_after_s)},
        )

    @app.middleware("http")
    async def _job_id(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        token = job_id_var.set(request.headers.get("x-job-id", ""))
        try:
            return await call_next(request)
        finally:
            job_id_var.reset(token)


def _add_health_routes(app: FastAPI, ctx: ServiceContext) -> None:
    """`/healthz` (alive) and `/readyz` (backends loaded, Redis and the other checks fine)."""
    service, settings = ctx.service, ctx.settings

    @app.get("/healthz", tags=["health"], summary="the process is alive")
    def healthz() -> dict[str, str]:
        return {"status": "alive", "service": service}  # no host or pid: it is public

    @app.get(
        "/readyz",
        tags=["health"],
        summary="ready: backends loaded and Redis reachable (else 503 with the reason)",
        responses={503: {"description": "not ready; `reason` says why"}},
    )
    def readyz() -> JSONResponse:
        reason = ctx.not_ready_reason()
        if reason is not None:
            return JSONResponse(
                {"status": "not_ready", "reason": reason},
                status_code=503,
                headers={"Retry-After": str(settings.retry_after_s)},
            )
        return JSONResponse({"status": "ready", "service": service})


def context(request: Request) -> ServiceContext:
    ctx = request.app.state.ctx
    assert isinstance(ctx, ServiceContext)
    if ctx.backend is None:
        raise HTTPException(503, detail=ctx.not_ready_reason() or "not ready")
    return ctx


def error_status(e: Exception) -> int:
    """HTTP status of a stage failure: 410 frames expired, 409 instrument not ready, 404
    unknown instrument or rig, 422 bad input, 500 otherwise."""
    from services.common.backends import NotReadyError
    from services.common.frames import FramesExpiredError
    from services.common.model_store import UnknownInstrumentError
    from services.common.rig_store import UnknownRigError

    if isinstance(e, FramesExpiredError):
        return 410
    if isinstance(e, NotReadyError):
        return 409
    if isinstance(e, UnknownInstrumentError | UnknownRigError):
        return 404
    if isinstance(e, ValueError):
        return 422
    return 500


async def run_stage(ctx: ServiceContext, fn: Callable[..., T], *args: Any) -> T:
    """`ctx.run` with failures mapped to HTTP errors (`error_status`) and counted."""
    t0 = time.perf_counter()
    try:
        out = await ctx.run(fn, *args)
    except HTTPException:
        raise
    except Exception as e:
        code = error_status(e)
        ctx.metrics.work.labels(ctx.service, "error").inc()
        if code >= 500:
            ctx.log.exception("stage failed")
        detail = redact_paths(f"{type(e).__name__}: {e}", ctx.settings)  # no directory layout
        raise HTTPException(code, detail=detail) from e
    dt = time.perf_counter() - t0
    ctx.metrics.work.labels(ctx.service, "ok").inc()
    ctx.metrics.work_seconds.labels(ctx.service).observe(dt)
    ctx.log.info("stage call done", extra={"fields": {"seconds": round(dt, 6)}})
    return out


@dataclass(frozen=True)
class StageRoute:
    """One `POST` endpoint of a stage service: `call(ctx.backend, body)` on the compute thread
    (`run_stage`).

    Attributes:
        endpoint: its path (e.g. "/v1/associate") and the body's and the answer's pydantic
            models (`services.common.stage_api.ASSOCIATE`, ...).
        name: the endpoint's name (its OpenAPI operationId is derived from it).
        call: (backend, request body) -> response, e.g. an unbound method of the backend class.
        doc: the endpoint's description in the OpenAPI document (None: none).
    """

    endpoint: Endpoint[Any, Any]
    name: str
    call: Callable[[Any, Any], Any]
    doc: str | None = None


def add_stage_route(app: FastAPI, route: StageRoute) -> None:
    """Add `route` to `app` (tag "stage")."""

    async def endpoint(req: Any, request: Request) -> Any:
        ctx = context(request)
        return await run_stage(ctx, route.call, ctx.backend, req)

    endpoint.__name__ = endpoint.__qualname__ = route.name
    endpoint.__doc__ = route.doc
    # FastAPI reads the body's model from the signature
    endpoint.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [
            inspect.Parameter(
                "req", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=route.endpoint.request
            ),
            inspect.Parameter(
                "request", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=Request
            ),
        ],
        return_annotation=route.endpoint.response,
    )
    app.post(route.endpoint.path, response_model=route.endpoint.response, tags=["stage"])(endpoint)


class AppFactory(Protocol):
    """A service module's `create_app`: the app with `settings` (None: from the environment)."""

    def __call__(self, settings: Settings | None = None) -> FastAPI: ...


def stage_app_factory(
    service: str,
    description: str,
    init: Callable[[ServiceContext], Any],
    routes: Sequence[StageRoute],
) -> AppFactory:
    """The `create_app` of a stage service (`service`, e.g. "coarse_pose", titled "toolsight
    coarse pose"): `create_service_app` with the `routes`, in their order (`settings`: None,
    from the environment)."""

    def create_app(settings: Settings | None = None) -> FastAPI:
        app = create_service_app(
            service,
            title=f"toolsight {service.replace('_', ' ')}",
            description=description,
            init=init,
            settings=settings,
        )
        for route in routes:
            add_stage_route(app, route)
        return app

    return create_app
