"""Every service app: the common endpoints, OpenAPI, readiness that reflects Redis (in-process
TestClient; the end-to-end tests run the same apps as uvicorn processes)."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
from fastapi.testclient import TestClient

from services.common.settings import Settings

if TYPE_CHECKING:
    from tests.services.conftest import RedisServer


STAGE_ROUTES = {
    "gateway": ["/v1/instruments", "/v1/estimate", "/v1/jobs/estimate", "/v1/jobs/{job_id}"],
    "templates": ["/v1/templates", "/v1/templates/{instrument_id}"],
    "proposals": ["/v1/propose"],
    "association": ["/v1/associate"],
    "coarse_pose": ["/v1/coarse"],
    "refinement": ["/v1/refine", "/v1/gate", "/v1/verify", "/v1/track"],
}


@pytest.mark.parametrize("service", sorted(STAGE_ROUTES))
def test_app_factory_and_openapi(service: str) -> None:
    module = importlib.import_module(f"services.{service}.app")
    assert module.app is not None
    app = module.create_app(Settings())
    paths = app.openapi()["paths"]
    for route in ["/healthz", "/readyz", *STAGE_ROUTES[service]]:
        assert route in paths, (service, route, sorted(paths))
    assert "/metrics" in {getattr(r, "path", "") for r in app.routes}


def test_gateway_estimate_is_documented_as_multipart() -> None:
    from services.gateway.app import create_app

    doc = create_app(Settings()).openapi()["paths"]["/v1/estimate"]["post"]
    assert "multipart/form-data" in doc["requestBody"]["content"]


def test_readiness_follows_redis(
    tmp_path: Path, redis_server: RedisServer, free_port: Callable[[], int]
) -> None:
    from services.gateway.app import create_app

    dead = Settings(redis_url=f"redis://127.0.0.1:{free_port()}/0", model_store=tmp_path)
    with TestClient(create_app(dead)) as c:
        assert c.get("/healthz").status_code == 200
        r = c.get("/readyz")
        assert r.status_code == 503 and "redis unreachable" in r.json()["reason"]
    live = Settings(
        redis_url=redis_server.url,
        model_store=tmp_path,
        namespace="t-ready",
        readiness_probes_stages=False,  # the gateway alone: no stages to probe
    )
    with TestClient(create_app(live)) as c:
        assert c.get("/readyz").status_code == 200
        assert c.get("/v1/instruments").json() == []
        text = c.get("/metrics").text
        assert 'toolsight_http_requests_total{code="200",method="GET"' in text
        r = c.post("/v1/estimate", data={"request": "{}"}, files={"rgb_0": ("a.png", b"x")})
        assert r.status_code == 422 and r.json()["detail"]["field"] == "request.views"


def test_association_opens_no_renderer_until_a_template_set_is_missing(tmp_path: Path) -> None:
    """The association stage renders only to build a missing template set: no EGL context at
    startup; the other stages open theirs at startup (not ready when they cannot render)."""
    from types import SimpleNamespace

    from services.association.app import _Backend as Association
    from services.common.backends import StageBackend

    ctx = SimpleNamespace(settings=Settings(model_store=tmp_path), redis=None)
    assert Association.lazy_renderer and not StageBackend.lazy_renderer
    backend = Association(ctx)  # type: ignore[arg-type]
    assert backend.stages._renderer is None
