"""The gateway's OpenAPI says what the gateway does (issue 18, item 3): security schemes on the
guarded routes, the Idempotency-Key header (and that it is honoured), Location on every 202,
cursor/limit pagination of the lists, per route only its own error statuses, canonical
quaternions (w >= 0). In-process gateway (TestClient) on a real redis-server, no worker."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from scipy.spatial.transform import Rotation

from services.common.auth import PUBLIC_PATHS, required_scope
from services.common.model_store import ModelStore
from services.gateway.openapi import ROUTE_ERRORS
from services.gateway.schemas import pose_model
from tests.services.conftest import add_ready, box_obj
from toolsight.client import Camera, Client

if TYPE_CHECKING:
    from tests.services.conftest import GatewaySettings

KEY = "admin+estimate-key-0123456789"


@dataclass
class Gateway:
    http: TestClient
    client: Client  # the light client, on the in-process transport
    ready_ids: list[str]


@pytest.fixture
def gateway(gateway_settings: GatewaySettings) -> Iterator[Gateway]:
    from services.gateway.app import create_app

    s = gateway_settings(api_keys=f"admin+estimate:{KEY}")
    store = ModelStore(s.model_store)
    ids = [add_ready(store, box_obj(60.0 + 10 * i), f"t{i}", "t.obj") for i in range(5)]
    with TestClient(create_app(s)) as http:
        client = Client(str(http.base_url), api_key=KEY, transport=http._transport)
        yield Gateway(http, client, ids)


@pytest.fixture(scope="module")
def doc() -> dict[str, Any]:
    from services.gateway.app import create_app
    from services.schemas import default_settings

    out: dict[str, Any] = create_app(settings=default_settings()).openapi()
    return out


def _operations(doc: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            yield method, path, op


def test_guarded_routes_declare_both_security_schemes_and_401(doc: dict[str, Any]) -> None:
    schemes = doc["components"]["securitySchemes"]
    assert schemes["bearerAuth"] == {**schemes["bearerAuth"], "type": "http", "scheme": "bearer"}
    assert schemes["apiKeyHeader"]["in"] == "header"
    assert schemes["apiKeyHeader"]["name"] == "X-API-Key"
    for method, path, op in _operations(doc):
        if path in PUBLIC_PATHS:
            assert "security" not in op and "401" not in op["responses"], path
            continue
        assert op["security"] == [{"bearerAuth": []}, {"apiKeyHeader": []}], path
        assert "401" in op["responses"], path
        scoped = required_scope(method.upper(), path) is not None
        assert ("403" in op["responses"]) == scoped, (method, path)


def test_every_api_route_lists_its_own_errors(doc: dict[str, Any]) -> None:
    api = {(m, p) for m, p, _ in _operations(doc) if p.startswith("/v1/")}
    assert api == set(ROUTE_ERRORS), "routes and ROUTE_ERRORS differ"
    for method, path, op in _operations(doc):
        if not path.startswith("/v1/"):
            continue
        codes = {int(c) for c in op["responses"] if int(c) >= 400}
        assert set(ROUTE_ERRORS[(method, path)]) <= codes, (method, path)
        assert codes - set(ROUTE_ERRORS[(method, path)]) <= {401, 403, 503}, (method, path)
        ref = op["responses"]["503"]["content"]["application/json"]["schema"]["$ref"]
        assert ref.endswith("/ErrorResponse")
    # e.g. reading an instrument can neither be over a queue limit nor need multipart
    codes = set(doc["paths"]["/v1/instruments/{instrument_id}"]["get"]["responses"])
    assert not codes & {"413", "415", "429", "502", "504"}


def test_202_answers_document_and_send_location(gateway: Gateway, doc: dict[str, Any]) -> None:
    accepted = [(m, p, op) for m, p, op in _operations(doc) if "202" in op["responses"]]
    assert {(m, p) for m, p, _ in accepted} >= {
        ("post", "/v1/instruments"),
        ("post", "/v1/jobs/estimate"),
        ("post", "/v1/demo"),
    }
    for _, _, op in accepted:
        assert "Location" in op["responses"]["202"]["headers"]
    r = gateway.http.post(
        "/v1/instruments",
        headers={"Authorization": f"Bearer {KEY}"},
        files={"mesh": ("box.obj", box_obj(90.0), "text/plain")},
        data={"metadata": json.dumps({"name": "box", "units": "mm"})},
    )
    assert r.status_code == 202, r.text
    assert r.headers["location"] == r.json()["status_url"] == f"/v1/instruments/{r.json()['id']}"


def _frame(gw: Gateway) -> dict[str, Any]:
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    return {
        "images": {0: rgb},
        "cameras": {0: Camera(K, np.eye(4))},
        "instrument_ids": gw.ready_ids[:1],
    }


def test_idempotency_key_is_documented_and_honoured(gateway: Gateway, doc: dict[str, Any]) -> None:
    for path in ("/v1/estimate", "/v1/jobs/estimate"):
        params = {p["name"]: p for p in doc["paths"][path]["post"]["parameters"]}
        assert params["Idempotency-Key"]["in"] == "header"
    frame = _frame(gateway)
    first = gateway.client.submit(**frame, idempotency_key="ik-1")
    again = gateway.client.submit(**frame, idempotency_key="ik-1")
    other = gateway.client.submit(**frame)  # the client generates a new key per call
    assert first.job_id == again.job_id == "ik-1"
    assert other.job_id not in ("ik-1",)
    r = gateway.http.get("/v1/jobs", headers={"X-API-Key": KEY})
    assert sorted(j["job_id"] for j in r.json()) == sorted(["ik-1", other.job_id])


def test_job_submission_sends_location(gateway: Gateway) -> None:
    frame = _frame(gateway)
    job = gateway.client.submit(**frame)
    # the light client reads the body; the header says the same
    r = gateway.http.get(f"/v1/jobs/{job.job_id}", headers={"X-API-Key": KEY})
    assert r.status_code == 200 and job.status_url == f"/v1/jobs/{job.job_id}"
    from toolsight.client.calls import estimate_call, estimate_request

    request, parts = estimate_request(**frame)
    call = estimate_call(request, parts, "loc-1", sync=False)
    resp = gateway.client.send(call)
    assert resp.status_code == 202 and resp.headers["location"] == "/v1/jobs/loc-1"


def test_instruments_are_paginated_by_cursor(gateway: Gateway) -> None:
    h = {"X-API-Key": KEY}
    first = gateway.http.get("/v1/instruments", params={"limit": 2}, headers=h)
    assert first.status_code == 200 and len(first.json()) == 2
    nxt = first.links["next"]["url"]
    second = gateway.http.get(nxt, headers=h)
    assert [m["obj_id"] for m in second.json()] == [3, 4]
    listed = gateway.client.instruments(page_size=2)  # follows every Link
    assert [i.id for i in listed] == gateway.ready_ids
    last = gateway.http.get("/v1/instruments", params={"limit": 5}, headers=h)
    assert len(last.json()) == 5 and "next" not in last.links
    bad = gateway.http.get("/v1/instruments", params={"cursor": "x"}, headers=h)
    assert bad.status_code == 422 and bad.json()["detail"]["field"] == "cursor"


def test_jobs_are_paginated_by_cursor(gateway: Gateway) -> None:
    h = {"X-API-Key": KEY}
    frame = _frame(gateway)
    ids = [gateway.client.submit(**frame).job_id for _ in range(3)]
    page = gateway.http.get("/v1/jobs", params={"limit": 2}, headers=h)
    assert [j["job_id"] for j in page.json()] == ids[::-1][:2]  # newest first
    rest = gateway.http.get(page.links["next"]["url"], headers=h)
    assert [j["job_id"] for j in rest.json()] == ids[:1]
    bad = gateway.http.get("/v1/jobs", params={"cursor": "nope"}, headers=h)
    assert bad.status_code == 422 and bad.json()["detail"]["field"] == "cursor"


def test_api_quaternions_are_canonical() -> None:
    Rs = Rotation.random(500, random_state=7).as_matrix()
    negative = 0
    for R in Rs:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = [1.0, -2.0, 3.0]
        raw = Rotation.from_matrix(R).as_quat()
        negative += raw[3] < 0
        pose = pose_model(T)
        assert pose is not None
        q = np.asarray(pose.quaternion_xyzw)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-12)
    assert negative > 100  # scipy alone gives w < 0 about half the time: the case is exercised
