"""Gateway: the public `/v1` API, one module per resource. The instrument, estimate and job
routes are the app's own (FastAPI lists included routers' routes lazily, not in `app.routes`);
the viewer's and the rigs' come as routers, after them.

- instruments (`services.gateway.instruments`): `POST /v1/instruments` (multipart: `mesh` file +
  `metadata` JSON) -> 202; the templates worker renders and caches the templates via the
  registration stream. `GET /v1/instruments`, `GET /v1/instruments/{id}`,
  `DELETE /v1/instruments/{id}`.
- estimates and jobs (`services.gateway.estimates`): `POST /v1/estimate` (multipart: `request`
  JSON + image parts, see `schemas`): validated, frames stored once in Redis (TTL), a job queued
  on the estimate stream, and the result awaited until the deadline (504 with the job id after
  it). `POST /v1/jobs/estimate` -> 202, `GET /v1/jobs/{id}`.
- overlays, previews, recent jobs, the demo and the web viewer (`services.gateway.viewer`).
- rigs (`services.gateway.rigs`); `/healthz`, `/readyz`, `/metrics` (`services.common.app`).
"""

from __future__ import annotations

from fastapi import FastAPI

from services.common.app import create_service_app
from services.common.auth import install_api_key_auth
from services.common.metrics import keep_metrics_outermost
from services.common.settings import Settings
from services.gateway import estimates, instruments, rigs, viewer
from services.gateway.limits import install_body_limits
from services.gateway.openapi import install_openapi
from services.gateway.state import GatewayState
from services.gateway.validation import install_error_shapes


def create_app(settings: Settings | None = None) -> FastAPI:
    app = create_service_app(
        "gateway",
        title="toolsight gateway",
        description=(
            "Register instrument CAD models and estimate their 6D poses from synchronized, "
            "calibrated multi-view frame sets (mm, OpenCV cameras, T_a_from_b naming)."
        ),
        init=GatewayState,
        settings=settings,
    )
    install_body_limits(app)
    install_error_shapes(app)
    install_api_key_auth(app, app.state.ctx.settings, app.state.ctx.log)
    estimates.with_request_schemas(app)
    install_openapi(app)  # security, Idempotency-Key, Location, each route's errors
    instruments.add_routes(app)
    estimates.add_routes(app)
    app.include_router(viewer.create_router())
    app.include_router(rigs.create_router())
    keep_metrics_outermost(app)  # 401/403/413 of the middlewares above are counted by route
    return app


app = create_app()
