"""No 5xx from client input (issue 16, items 3, 4 and 7): deep, huge and adversarial values sent to
every gateway route get a 4xx in the documented `{field, message}` shape, bounded in size and
without the deployment's paths; an idempotency key reused with another request is refused (409).
In-process gateway (TestClient) on a real redis-server; no worker runs."""

from __future__ import annotations

import contextlib
import json
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import httpx
import numpy as np
import pytest

from tests.services.conftest import InProcessGateway, box_obj, in_process_gateway, png

if TYPE_CHECKING:
    from tests.services.conftest import GatewaySettings, Processes, RedisServer

W, H = 64, 48
DEEP = 10_000


@pytest.fixture
def gateway(gateway_settings: GatewaySettings, tmp_path: Path) -> Iterator[InProcessGateway]:
    models = tmp_path / "models"
    models.mkdir()
    with in_process_gateway(gateway_settings(models_dir=models, max_mesh_bytes=2_000_000)) as gw:
        yield gw


def _request(gw: InProcessGateway) -> dict[str, Any]:
    K = [[50.0, 0.0, W / 2], [0.0, 50.0, H / 2], [0.0, 0.0, 1.0]]
    return {
        "views": [{"cam_id": 0, "K": K, "T_cam_from_world": np.eye(4).tolist()}],
        "options": {"instrument_ids": [gw.ready_id]},
    }


def _files(depth: np.ndarray | None = None) -> dict[str, tuple[str, bytes]]:
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    out = {"rgb_0": ("0.png", png(rgb))}
    if depth is not None:
        out["depth_0"] = ("0d.png", png(depth))
    return out


def _deep(n: int = DEEP) -> str:
    return "[" * n + "]" * n


def _check_error(r: Any, status: int, field: str) -> dict[str, Any]:
    assert r.status_code == status, r.text[:500]
    assert len(r.content) < 4000, f"{len(r.content)} bytes of error body"
    detail = r.json()["detail"]
    assert field in detail["field"], detail
    assert detail["message"]
    return dict(detail)


def _estimate(gw: InProcessGateway, req: Any, files: Any = None, **kw: Any) -> Any:
    body = req if isinstance(req, str) else json.dumps(req)
    return gw.client.post("/v1/jobs/estimate", data={"request": body}, files=files, **kw)


def _set(req: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    *head, last = path.split(".")
    node: Any = req
    for p in head:
        node = node[int(p)] if p.isdigit() else node[p]
    node[int(last) if last.isdigit() else last] = value
    return req


# -- estimate: values that used to pass validation and fail later (5xx or nonsense) ----------

ESTIMATE_CASES: list[tuple[str, str, Any, str]] = [
    ("cam_id 2**70", "views.0.cam_id", 2**70, "views.0.cam_id"),
    ("options.views 2**70", "options.views", [2**70], "options.views"),
    ("depth_scale 1e308", "views.0.depth_scale", 1e308, "views.0.depth_scale"),
    ("dist 1e300", "views.0.dist", [1e300, 0, 0, 0, 0], "views.0.dist"),
    ("timestamp 2**70", "views.0.timestamp_us", 2**70, "views.0.timestamp_us"),
    ("max instances 2**63", "options.max_instances_per_class", 2**63, "max_instances_per_class"),
    ("width 2**40", "views.0.width", 2**40, "views.0.width"),
    ("reserved job id", "job_id", "register-ins_0123456789abcdef", "job_id"),
    ("sam2 without files", "options.backends", {"proposer": "sam2"}, "backends.proposer"),
    ("dinov2 without files", "options.backends", {"descriptor": "dinov2"}, "backends.descriptor"),
    ("foundationpose w/o files", "options.backends", {"coarse": "foundationpose"}, "coarse"),
    ("huge instrument id", "options.instrument_ids", ["x" * 100_000], "instrument_ids"),
]


@pytest.mark.parametrize(
    ("name", "path", "value", "field"), ESTIMATE_CASES, ids=[c[0] for c in ESTIMATE_CASES]
)
def test_estimate_values_are_refused_at_submit(
    gateway: InProcessGateway, name: str, path: str, value: Any, field: str
) -> None:
    r = _estimate(gateway, _set(_request(gateway), path, value), _files())
    detail = _check_error(r, 422, field)
    text = json.dumps(detail)
    assert str(gateway.settings.models_dir) not in text and "/tmp" not in text, text
    assert gateway.keys() == []


def test_backend_refusal_names_the_backend(gateway: InProcessGateway) -> None:
    req = _set(_request(gateway), "options.backends", {"proposer": "sam2"})
    detail = _check_error(_estimate(gateway, req, _files()), 422, "options.backends.proposer")
    assert "'sam2' is not available on this deployment" in detail["message"], detail


def test_deep_and_huge_json_parts_are_4xx(gateway: InProcessGateway) -> None:
    _check_error(_estimate(gateway, _deep(), _files()), 422, "request")
    deep_in_field = json.dumps(_request(gateway))[:-1] + ', "job_id": ' + _deep() + "}"
    _check_error(_estimate(gateway, deep_in_field, _files()), 422, "request")
    big = json.dumps({**_request(gateway), "job_id": "j" * (2 << 20)})
    _check_error(_estimate(gateway, big, _files()), 413, "request")
    r = gateway.client.post(
        "/v1/instruments",
        data={"metadata": _deep()},
        files={"mesh": ("t.obj", box_obj())},
    )
    _check_error(r, 422, "metadata")
    assert gateway.keys() == []


def test_huge_job_ids_are_not_echoed(gateway: InProcessGateway) -> None:
    huge = "a b" * 200_000
    detail = _check_error(
        _estimate(gateway, {**_request(gateway), "job_id": huge}, _files()), 422, "job_id"
    )
    assert len(json.dumps(detail)) < 2000
    r = _estimate(gateway, _request(gateway), _files(), headers={"Idempotency-Key": "k!" * 30_000})
    _check_error(r, 422, "job_id")
    r = gateway.client.get("/v1/jobs/" + "%20" * 5_000)
    assert r.status_code == 422 and len(r.content) < 2000, r.text[:300]


def test_a_duplicated_request_part_is_refused(gateway: InProcessGateway) -> None:
    body = json.dumps(_request(gateway))
    r = gateway.client.post("/v1/jobs/estimate", data={"request": [body, body]}, files=_files())
    _check_error(r, 422, "request")
    assert gateway.keys() == []


def test_8bit_depth_is_refused_even_without_use_depth(gateway: InProcessGateway) -> None:
    req = _set(_request(gateway), "options.use_depth", False)
    r = _estimate(gateway, req, _files(depth=np.zeros((H, W), np.uint8)))
    detail = _check_error(r, 422, "depth_0")
    assert "16-bit" in detail["message"]


# -- idempotency -------------------------------------------------------------------------------


def test_an_idempotency_key_is_bound_to_its_request(gateway: InProcessGateway) -> None:
    req = {**_request(gateway), "job_id": "idem-1"}
    first = _estimate(gateway, req, _files())
    assert first.status_code == 202, first.text
    again = _estimate(gateway, req, _files())
    assert again.status_code == 202 and again.json()["job_id"] == "idem-1", again.text
    other = _set(json.loads(json.dumps(req)), "options.refine", False)
    detail = _check_error(_estimate(gateway, other, _files()), 409, "job_id")
    assert "'idem-1'" in detail["message"], detail
    other_image = _files(depth=np.full((H, W), 500, np.uint16))
    _check_error(_estimate(gateway, req, other_image), 409, "job_id")
    # the header key is bound the same way
    hdr = {"Idempotency-Key": "idem-2"}
    assert _estimate(gateway, _request(gateway), _files(), headers=hdr).status_code == 202
    r = _estimate(gateway, _set(_request(gateway), "options.refine", False), _files(), headers=hdr)
    _check_error(r, 409, "job_id")
    # a synchronous retry of the same request is the same job (no worker: 503, not 409)
    same_sync = gateway.client.post(
        "/v1/estimate", data={"request": json.dumps(req)}, files=_files()
    )
    assert same_sync.status_code != 409, same_sync.text


# -- registration ------------------------------------------------------------------------------

SYM_ALL5 = [[5.0] * 16]
REGISTER_CASES: list[tuple[str, dict[str, Any], str]] = [
    ("obj_id 2**63", {"obj_id": 2**63}, "metadata.obj_id"),
    ("obj_id 10**6", {"obj_id": 10**6}, "metadata.obj_id"),
    ("symmetry all 5", {"symmetries_discrete": SYM_ALL5}, "metadata.symmetries_discrete[0]"),
    (
        "symmetry reflection",
        {"symmetries_discrete": [[-1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]},
        "metadata.symmetries_discrete[0]",
    ),
    (
        "symmetry last row",
        {"symmetries_discrete": [[1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 1, 0, 0, 1]]},
        "metadata.symmetries_discrete[0]",
    ),
    ("symmetry 15 values", {"symmetries_discrete": [[1.0] * 15]}, "symmetries_discrete[0]"),
    (
        "zero axis",
        {"symmetries_continuous": [{"axis": [0.0, 0.0, 0.0]}]},
        "metadata.symmetries_continuous[0].axis",
    ),
    ("name with NUL", {"name": "to\x00ol"}, "metadata.name"),
    ("name with ESC", {"name": "\x1b[31mred"}, "metadata.name"),
    ("name with CR LF", {"name": "a\r\nb"}, "metadata.name"),
    ("name with bidi override", {"name": "abc\u202edef"}, "metadata.name"),
    ("mesh_file with LF", {"mesh_file": "a\n.obj"}, "metadata.mesh_file"),
]


@pytest.mark.parametrize(
    ("name", "extra", "field"), REGISTER_CASES, ids=[c[0] for c in REGISTER_CASES]
)
def test_registration_values_are_refused(
    gateway: InProcessGateway, name: str, extra: dict[str, Any], field: str
) -> None:
    meta = {"name": "t", "units": "mm", **extra}
    r = gateway.client.post(
        "/v1/instruments",
        data={"metadata": json.dumps(meta)},
        files={"mesh": ("t.obj", box_obj())},
    )
    _check_error(r, 422, field)
    assert len(gateway.client.get("/v1/instruments").json()) == 1


def test_registration_parts_sent_twice_are_refused(gateway: InProcessGateway) -> None:
    meta = json.dumps({"name": "t", "units": "mm"})
    mesh = ("t.obj", box_obj())
    r = gateway.client.post(
        "/v1/instruments", data={"metadata": meta}, files=[("mesh", mesh), ("mesh", mesh)]
    )
    _check_error(r, 422, "mesh")
    r = gateway.client.post(
        "/v1/instruments", data={"metadata": [meta, meta]}, files={"mesh": mesh}
    )
    _check_error(r, 422, "metadata")
    r = gateway.client.post(
        "/v1/instruments", data={"metadata": meta}, files={"mesh": ("a\x1bb.obj", box_obj())}
    )
    _check_error(r, 422, "mesh")
    assert len(gateway.client.get("/v1/instruments").json()) == 1


def test_a_chunked_mesh_upload_is_cut_off_at_the_limit(
    redis_server: RedisServer,
    namespace: str,
    tmp_path: Path,
    free_port: Callable[[], int],
    processes: type[Processes],
) -> None:
    """Without Content-Length, a real gateway stops reading an upload once it passes the limit
    (it answers 413 while the client is still sending), instead of reading it whole."""
    limit = 2_000_000
    env = {
        "TOOLSIGHT_REDIS_URL": redis_server.url,
        "TOOLSIGHT_NAMESPACE": namespace,
        "TOOLSIGHT_MODEL_STORE": str(tmp_path / "store"),
        "TOOLSIGHT_MAX_MESH_BYTES": str(limit),
    }
    procs = processes(env, tmp_path)
    port = free_port()
    try:
        url = procs.app("services.gateway.app", port)
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, procs.logs()
            time.sleep(0.1)
        boundary = "b0undary"
        head = (
            "POST /v1/instruments HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Content-Type: multipart/form-data; boundary={boundary}\r\n"
            "Transfer-Encoding: chunked\r\n\r\n"
        ).encode()
        first = (
            f'--{boundary}\r\nContent-Disposition: form-data; name="metadata"\r\n\r\n'
            '{"name": "t", "units": "mm"}\r\n'
            f'--{boundary}\r\nContent-Disposition: form-data; name="mesh"; filename="t.obj"'
            "\r\n\r\n"
        ).encode()
        chunk = b"v 0 0 0\n" * 8192  # 64 KiB
        sent = 0
        answer = b""
        with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
            sock.sendall(head + b"%x\r\n%s\r\n" % (len(first), first))
            sock.settimeout(0.0)
            try:
                for _ in range(300 * 1024 * 1024 // len(chunk)):  # up to 300 MB
                    sock.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                    sent += len(chunk)
                    try:
                        answer += sock.recv(65536)
                    except BlockingIOError:
                        continue
                    if answer:
                        break
            except (BrokenPipeError, ConnectionResetError, BlockingIOError):
                pass  # the server stopped reading and closed
            sock.settimeout(10)
            with contextlib.suppress(OSError):
                while b"\r\n\r\n" not in answer:
                    more = sock.recv(65536)
                    if not more:
                        break
                    answer += more
        assert answer.startswith(b"HTTP/1.1 413"), answer[:300]
        assert sent < 4 * limit, f"sent {sent} bytes before the 413 for a limit of {limit}"
    finally:
        procs.stop()


def test_query_parameter_errors_have_the_documented_shape(gateway: InProcessGateway) -> None:
    for query in ("limit=-1", "limit=abc", f"limit={2**70}"):
        detail = _check_error(gateway.client.get(f"/v1/jobs?{query}"), 422, "limit")
        assert set(detail) >= {"field", "message"}


# -- every route, adversarial values ---------------------------------------------------------

ADVERSARIAL_STRINGS = [
    "",
    "x" * 20_000,
    "../../etc/passwd",
    "a\x00b",
    "\x1b[2J",
    "register-x",
    "%00",
    "\ud7ff\ue000\U0010ffff",
    _deep(2000),
    "-1",
    str(2**70),
    "NaN",
    "1e308",
]


def _server_error(r: Any) -> bool:
    return r.status_code >= 500 and not (r.status_code == 503 and "retry-after" in r.headers)


def test_every_route_answers_adversarial_values_without_5xx(gateway: InProcessGateway) -> None:
    doc = gateway.client.get("/openapi.json").json()
    failures = []
    calls = 0
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            if path == "/v1/demo":
                continue  # synthesises a whole scene; takes no input
            params = op.get("parameters", [])
            multipart = "multipart/form-data" in op.get("requestBody", {}).get("content", {})
            for value in ADVERSARIAL_STRINGS:
                url = path
                query = {}
                for p in params:
                    if p["in"] == "path":
                        url = url.replace("{" + p["name"] + "}", quote(value, safe="") or "x")
                    elif p["in"] == "query":
                        query[p["name"]] = value
                kw: dict[str, Any] = {"params": query}
                if multipart:
                    part = "metadata" if path == "/v1/instruments" else "request"
                    kw["data"] = {part: value}
                    kw["files"] = (
                        {"mesh": ("t.obj", b"v 0 0 0\n")}
                        if path == "/v1/instruments"
                        else {"rgb_0": ("0.png", b"\x89PNG")}
                    )
                r = gateway.client.request(method.upper(), url, **kw)
                calls += 1
                if _server_error(r) or len(r.content) > 20_000 and r.status_code >= 400:
                    failures.append((method, path, value[:30], r.status_code, r.text[:200]))
    assert calls > 100
    assert failures == [], failures


def test_obj_ids_stay_within_bop_digits(gateway: InProcessGateway) -> None:
    """After obj_id 999999 the next free id is a small one, never 1000000 (BOP names model files
    with 6 digits)."""
    meta = {"name": "top", "units": "mm", "obj_id": 999_999}
    mesh = ("t.obj", box_obj())
    r = gateway.client.post(
        "/v1/instruments", data={"metadata": json.dumps(meta)}, files={"mesh": mesh}
    )
    assert r.status_code == 202 and r.json()["obj_id"] == 999_999, r.text
    r = gateway.client.post(
        "/v1/instruments",
        data={"metadata": json.dumps({"name": "next", "units": "mm"})},
        files={"mesh": mesh},
    )
    assert r.status_code == 202, r.text
    assert r.json()["obj_id"] == 2  # "tool" has 1
