"""Prometheus metrics: one registry per app/worker (several apps may share a test process)."""

from __future__ import annotations

import time
from collections.abc import Iterable

from fastapi import FastAPI, Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Histogram,
    generate_latest,
)
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.common.asgi import HttpMiddleware


class ServiceMetrics:
    """Request counters/latencies of one service + a counter of stage work items."""

    def __init__(self, service: str) -> None:
        self.service = service
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "toolsight_http_requests_total",
            "HTTP requests by route and status code",
            ["service", "route", "method", "code"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "toolsight_http_request_seconds",
            "HTTP request latency by route",
            ["service", "route"],
            registry=self.registry,
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60),
        )
        self.work = Counter(
            "toolsight_stage_items_total",
            "work items processed by this stage (views, instances, jobs, registrations)",
            ["service", "outcome"],
            registry=self.registry,
        )
        self.work_seconds = Histogram(
            "toolsight_stage_compute_seconds",
            "compute time of one work item",
            ["service"],
            registry=self.registry,
            buckets=(0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 300),
        )

    def text(self) -> bytes:
        return generate_latest(self.registry)


def route_template(routes: Iterable[BaseRoute], scope: Scope) -> str:
    """The path template of the route `scope` goes to (`/v1/jobs/{job_id}`), also for a request
    answered before routing (401/403/413 of a middleware); "unmatched" when none."""
    for r in routes:
        match, child = r.matches(scope)
        if match == Match.NONE:
            continue
        for candidate in (child.get("route"), r):
            path = getattr(candidate, "path", None)
            if path:
                return str(path)
        inner = getattr(getattr(r, "original_router", None), "routes", None)
        if inner is not None:
            return route_template(inner, scope)
    return "unmatched"


class RequestMetrics(HttpMiddleware):
    """ASGI middleware counting / timing every request by route template and status. It is
    kept outermost (`keep_metrics_outermost`), so the answers of the auth and body-limit
    middlewares (401, 403, 413) and of backpressure (429) are counted too."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics) -> None:
        super().__init__(app)
        self.metrics = metrics

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        t0 = time.perf_counter()
        status = 500  # an exception that escapes every handler

        async def observed(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = int(msg["status"])
            await send(msg)

        try:
            await self.app(scope, receive, observed)
        finally:
            app = scope.get("app")
            path = route_template(app.routes, scope) if app is not None else "unmatched"
            m = self.metrics
            m.requests.labels(m.service, path, scope["method"], str(status)).inc()
            m.latency.labels(m.service, path).observe(time.perf_counter() - t0)


def keep_metrics_outermost(app: FastAPI) -> None:
    """Move `RequestMetrics` to the outside of every middleware installed so far."""
    mine = [m for m in app.user_middleware if m.cls is RequestMetrics]
    app.user_middleware = mine + [m for m in app.user_middleware if m.cls is not RequestMetrics]


def install_metrics(app: FastAPI, metrics: ServiceMetrics) -> None:
    """Count/time every request and serve `GET /metrics`."""
    app.add_middleware(RequestMetrics, metrics=metrics)

    @app.get("/metrics", include_in_schema=False)
    def _metrics() -> Response:
        return Response(metrics.text(), media_type=CONTENT_TYPE_LATEST)
