"""Fuzzing the gateway's OpenAPI with schemathesis (issue 6, item 7), bounded: every operation
gets `MAX_EXAMPLES` generated requests (valid and invalid by the schema); no response may be a
server error (a 503 with Retry-After, e.g. "no pipeline worker", is the declared answer, not a
crash) and every response must match its documented status, schema and content type. In-process
app on a real redis-server with one ready instrument; no worker runs. `POST /v1/estimate`'s
`request` part is generated from the `EstimateRequest` schema (the OpenAPI declares it as JSON)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest
from hypothesis import HealthCheck, given, settings

schemathesis = pytest.importorskip("schemathesis")

from fastapi.testclient import TestClient  # noqa: E402

from services.common.model_store import ModelStore  # noqa: E402
from services.common.settings import Settings  # noqa: E402

if TYPE_CHECKING:
    from tests.services.conftest import RedisServer

MAX_EXAMPLES = 30
#: (status, detail.field) of every response, by operation
STATS: dict[str, list[tuple[int, str]]] = {}


@schemathesis.check
def no_unexpected_server_error(ctx: Any, response: Any, case: Any) -> bool | None:
    code = response.status_code
    if code >= 500 and not (code == 503 and "retry-after" in response.headers):
        raise AssertionError(f"{case.method} {case.formatted_path} -> {code}: {response.text}")
    return None


@pytest.fixture(scope="module")
def gateway_schema(
    redis_server: RedisServer, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Any]:
    import trimesh

    from services.gateway.app import create_app

    store_dir: Path = tmp_path_factory.mktemp("store")
    s = Settings(redis_url=redis_server.url, namespace="fuzz-gw", model_store=store_dir)
    store = ModelStore(store_dir)
    mesh = str(trimesh.creation.box(extents=(100, 20, 10)).export(file_type="obj")).encode()
    meta = store.create(filename="t.obj", data=mesh, name="t", units="mm")
    store.update(meta["id"], status="ready", progress=1.0)
    app = create_app(s)
    with TestClient(app):  # runs the lifespan: the app is ready
        yield schemathesis.openapi.from_asgi("/openapi.json", app)
    r = redis_server.client()
    keys = list(r.scan_iter(match="fuzz-gw:*"))
    if keys:
        r.delete(*keys)


def test_gateway_fuzz_no_server_errors_and_responses_match_the_schema(
    gateway_schema: Any,
) -> None:
    checks = [
        no_unexpected_server_error,
        schemathesis.checks.response_schema_conformance,
        schemathesis.checks.content_type_conformance,
        # every status answered is one the route declares (services.gateway.openapi)
        schemathesis.checks.status_code_conformance,
    ]
    # POST /v1/demo takes no input and synthesises a whole scene: not worth fuzzing
    ops = [r.ok() for r in gateway_schema.get_all_operations() if r.ok().label != "POST /v1/demo"]
    assert len(ops) >= 10, [op.label for op in ops]
    calls: dict[str, int] = {}

    def fuzz(op: Any) -> None:
        @settings(
            max_examples=MAX_EXAMPLES,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            derandomize=True,
            database=None,
        )
        @given(case=op.as_strategy())
        def run(case: Any) -> None:
            resp = case.call_and_validate(checks=checks)
            field = ""
            if resp.status_code >= 400 and isinstance(resp.json().get("detail"), dict):
                field = str(resp.json()["detail"].get("field"))
            STATS.setdefault(op.label, []).append((resp.status_code, field))
            calls[op.label] = calls.get(op.label, 0) + 1

        run()

    for op in ops:
        fuzz(op)
    assert all(n >= 1 for n in calls.values()) and len(calls) == len(ops), calls
    # the structured `request` part is generated from its schema: fuzzing reaches past parsing
    fields = {f for _, f in STATS["POST /v1/estimate"]}
    assert fields - {"request", ""}, STATS["POST /v1/estimate"]
