"""API keys with scopes on the gateway and the internal token of the stage services (issue 6,
item 3): no key 401, wrong scope 403, keys from settings or a secret file, compared in constant
time against every key, never logged; health/metrics open by a setting; auth disabled (with a
loud warning) when no key is configured."""

from __future__ import annotations

import hmac
import json
import logging
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from services.common import auth
from services.common.settings import Settings

if TYPE_CHECKING:
    from tests.services.conftest import RedisServer

EST = "est-key-0123456789abcdef"
ADMIN = "adm-key-0123456789abcdef"
BOTH = "all-key-0123456789abcdef"


def _gateway(s: Settings) -> TestClient:
    from services.gateway.app import create_app

    return TestClient(create_app(s))


@pytest.fixture
def settings(redis_server: RedisServer, namespace: str, tmp_path: Path) -> Settings:
    keys_file = tmp_path / "keys"
    keys_file.write_text(f"# mounted secret\nadmin:{ADMIN}\n\nadmin+estimate:{BOTH}\n")
    return Settings(
        redis_url=redis_server.url,
        namespace=namespace,
        model_store=tmp_path / "store",
        api_keys=f"estimate:{EST}",
        api_keys_file=keys_file,
        readiness_probes_stages=False,  # the gateway alone: no stages to probe
    )


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    with _gateway(settings) as c:
        yield c


def _h(key: str, bearer: bool = True) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"} if bearer else {"X-API-Key": key}


MESH = b"v 0 0 0\nv 100 0 0\nv 0 30 0\nv 0 0 10\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"
ROUTES = [
    # method, path, scope needed (None: any key)
    ("GET", "/v1/instruments", None),
    ("GET", "/v1/instruments/ins_0123456789abcdef", None),
    ("POST", "/v1/instruments", "admin"),
    ("DELETE", "/v1/instruments/ins_0123456789abcdef", "admin"),
    ("POST", "/v1/estimate", "estimate"),
    ("POST", "/v1/jobs/estimate", "estimate"),
    ("GET", "/v1/jobs/some-job", "estimate"),
    ("DELETE", "/v1/jobs/some-job", "estimate"),
    ("GET", "/v1/jobs", "estimate"),
    ("POST", "/v1/demo", "admin"),
]


def _call(c: TestClient, method: str, path: str, headers: dict[str, str]) -> int:
    if method == "POST" and path == "/v1/instruments":
        r = c.post(
            path,
            headers=headers,
            files={"mesh": ("t.obj", MESH)},
            data={"metadata": json.dumps({"name": "t", "units": "mm"})},
        )
    elif method == "POST":
        r = c.post(path, headers=headers, data={"request": "{}"}, files={"x": ("a", b"b")})
    else:
        r = c.request(method, path, headers=headers)
    return r.status_code


@pytest.mark.parametrize(("method", "path", "scope"), ROUTES)
def test_keys_and_scopes(client: TestClient, method: str, path: str, scope: str | None) -> None:
    r = client.request(method, path)
    assert r.status_code == 401, r.text
    assert r.json()["detail"]["field"] == "authorization"
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert _call(client, method, path, _h("wrong-key-0123456789abcdef")) == 401
    assert _call(client, method, path, {"Authorization": f"Basic {EST}"}) == 401
    for key, scopes in ((EST, {"estimate"}), (ADMIN, {"admin"}), (BOTH, {"admin", "estimate"})):
        for bearer in (True, False):
            allowed = scope is None or scope in scopes
            if allowed and path == "/v1/demo":
                continue  # would synthesise the demo scene; the denials are what matters
            code = _call(client, method, path, _h(key, bearer))
            if allowed:
                assert code not in (401, 403), (key, method, path, code)
            else:
                assert code == 403, (key, method, path, code)


def test_health_is_open_by_a_setting(settings: Settings) -> None:
    with _gateway(settings) as c:
        for path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):
            assert c.get(path).status_code == 200, path
    closed = settings.model_copy(update={"public_health": False})
    with _gateway(closed) as c:
        for path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):
            assert c.get(path).status_code == 401, path
            assert c.get(path, headers=_h(EST)).status_code == 200, path


def test_keys_are_compared_in_constant_time_and_never_logged(
    settings: Settings, caplog: pytest.LogCaptureFixture, capfd: pytest.CaptureFixture[str]
) -> None:
    keys = auth.load_api_keys(settings)
    assert len(keys) == 3 and all(len(k.digest) == 32 for k in keys)
    calls = []
    real = hmac.compare_digest

    def counting(a: bytes, b: bytes) -> bool:
        calls.append(1)
        return real(a, b)

    a = auth.Authenticator(keys)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(auth.hmac, "compare_digest", counting)
        assert a.identify(EST) is not None and len(calls) == 3  # the first key matched: no exit
        assert a.identify("nope-0123456789abcdef") is None and len(calls) == 6
    caplog.set_level(logging.DEBUG)
    with _gateway(settings) as c:
        c.get("/v1/instruments", headers=_h(EST))
        c.get("/v1/instruments", headers=_h("wrong-key-0123456789abcdef"))
    text = caplog.text + "".join(capfd.readouterr())
    for key in (EST, ADMIN, BOTH):
        assert key not in text
        assert key not in repr(settings) and key not in str(settings.model_dump())


def test_key_configuration_errors_fail_fast(tmp_path: Path) -> None:
    for bad in ("secretNoScope0123456", "root:secret0123456789", "estimate:shrt", ":secret0123"):
        with pytest.raises(ValidationError) as e:
            Settings(api_keys=bad)
        assert "TOOLSIGHT_API_KEYS" in str(e.value) and bad.split(":")[-1] not in str(e.value)
    with pytest.raises(ValidationError, match="TOOLSIGHT_API_KEYS_FILE"):
        Settings(api_keys_file=tmp_path / "missing")
    with pytest.raises(ValidationError, match="require_auth"):
        Settings(require_auth=True)
    assert Settings(require_auth=True, api_keys=f"estimate:{EST}").require_auth


def test_no_keys_means_auth_disabled_with_a_warning(
    redis_server: RedisServer, namespace: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    s = Settings(redis_url=redis_server.url, namespace=namespace, model_store=tmp_path)
    with caplog.at_level(logging.WARNING), _gateway(s) as c:
        assert c.get("/v1/instruments").status_code == 200
    assert "AUTH DISABLED" in caplog.text


def test_stage_services_require_the_internal_token_when_set(tmp_path: Path) -> None:
    from services.templates.app import create_app

    s = Settings(model_store=tmp_path, internal_token="internal-0123456789")
    with TestClient(create_app(s)) as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/v1/templates").status_code == 401
        assert c.get("/v1/templates", headers={"X-Internal-Token": "guess"}).status_code == 401
        ok = c.get("/v1/templates", headers=auth.internal_headers(s))
        assert ok.status_code == 200 and ok.json() == []
    with TestClient(create_app(Settings(model_store=tmp_path))) as c:
        assert c.get("/v1/templates").status_code == 200  # trusted network without a token


def test_the_internal_token_is_mandatory_when_auth_is_required(tmp_path: Path) -> None:
    """Issue 16 item 2: with API keys or require_auth, a stage service (and the pipeline
    worker) refuses to start without an internal token instead of answering anyone."""
    from services.templates.app import create_app
    from services.worker import run as worker_run

    keys = f"estimate:{EST}"
    for s in (
        Settings(model_store=tmp_path, api_keys=keys),
        Settings(model_store=tmp_path, api_keys=keys, require_auth=True),
    ):
        with pytest.raises(ValueError, match="TOOLSIGHT_INTERNAL_TOKEN is not set"):
            create_app(s)
        with pytest.raises(ValueError, match="TOOLSIGHT_INTERNAL_TOKEN is not set"):
            worker_run(s, threading.Event())
    with pytest.raises(ValueError, match="at least 16 characters"):
        create_app(Settings(model_store=tmp_path, internal_token="short"))
    s = Settings(model_store=tmp_path, api_keys=keys, internal_token="internal-0123456789")
    with TestClient(create_app(s)) as c:
        assert c.get("/v1/templates").status_code == 401
        assert c.get("/v1/templates", headers=auth.internal_headers(s)).status_code == 200
        assert c.get("/healthz").status_code == 200
        # the stage's own /metrics counts the refusals by route
        text = c.get("/metrics").text
        assert 'route="/v1/templates"' in text and 'code="401"' in text, text


def test_denials_and_limits_are_counted_by_route(settings: Settings) -> None:
    """Issue 16 item 7: 401/403/413 answered by middlewares appear in the gateway's /metrics."""
    with _gateway(settings) as c:
        assert c.get("/v1/instruments").status_code == 401
        assert c.delete("/v1/instruments/x", headers=_h(EST)).status_code == 403
        big = {"content-length": str(settings.max_request_bytes + 1)}
        assert c.post("/v1/estimate", headers={**_h(EST), **big}).status_code == 413
        text = c.get("/metrics").text
    for route, method, code in (
        ("/v1/instruments", "GET", "401"),
        ("/v1/instruments/{instrument_id}", "DELETE", "403"),
        ("/v1/estimate", "POST", "413"),
    ):
        line = (
            f'toolsight_http_requests_total{{code="{code}",method="{method}",'
            f'route="{route}",service="gateway"}} 1.0'
        )
        assert line in text, (line, [t for t in text.splitlines() if "requests_total{" in t])


def test_public_healthz_shows_no_host_or_pid(settings: Settings) -> None:
    import os
    import socket

    with _gateway(settings) as c:
        body = c.get("/healthz").text
    assert socket.gethostname() not in body and str(os.getpid()) not in body, body


def test_the_internal_token_can_come_from_a_mounted_file(tmp_path: Path) -> None:
    from services.templates.app import create_app

    token = tmp_path / "internal_token"
    token.write_text("file-token-0123456789abcdef\n")
    s = Settings(model_store=tmp_path, api_keys=f"estimate:{EST}", internal_token_file=token)
    assert auth.internal_headers(s) == {"x-internal-token": "file-token-0123456789abcdef"}
    with TestClient(create_app(s)) as c:
        assert c.get("/v1/templates").status_code == 401
        assert c.get("/v1/templates", headers=auth.internal_headers(s)).status_code == 200
    missing = Settings(model_store=tmp_path, internal_token_file=tmp_path / "nope")
    with pytest.raises(ValueError, match="TOOLSIGHT_INTERNAL_TOKEN_FILE: cannot read it"):
        create_app(missing)
