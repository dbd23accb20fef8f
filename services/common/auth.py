"""API keys with scopes for the gateway, and the shared internal token of the stage services.

Keys come from `TOOLSIGHT_API_KEYS` and/or `TOOLSIGHT_API_KEYS_FILE` (one entry per line, `#`
comments; e.g. a mounted Kubernetes/Docker secret). An entry is `<scopes>:<key>`, scopes
`estimate`, `admin` or both joined by `+` (`admin+estimate:...`). A client sends its key as
`Authorization: Bearer <key>` or `X-API-Key: <key>`.

- `estimate`: `POST /v1/estimate`, `/v1/jobs*`; `admin`: register / delete instruments and
  `POST /v1/demo`; either scope: reading instruments and any other path. The web viewer's
  static files (`/`, `/viewer/...`) are open; the API calls it makes need a key.
- no key -> 401 (with `WWW-Authenticate: Bearer`), a key without the scope -> 403.
- `/healthz`, `/readyz`, `/metrics` and the OpenAPI docs are open while
  `TOOLSIGHT_PUBLIC_HEALTH` is true (the default: probes and scrapers carry no key).
- Keys are compared as SHA-256 digests with `hmac.compare_digest` against every configured key
  (no early exit), kept only as digests in memory and never logged (logs name `key #n of
  <source>`).
- No key configured = auth disabled, announced by a WARNING at startup (local dev, demo, tests);
  `TOOLSIGHT_REQUIRE_AUTH=true` makes a missing key set a startup error.

Stage services are cluster-internal: they bind loopback by default and are reached only by the
pipeline worker. With `TOOLSIGHT_INTERNAL_TOKEN` set, every stage endpoint except the open
health paths also requires `X-Internal-Token: <token>` (the worker sends it). When auth is
required (`TOOLSIGHT_REQUIRE_AUTH=true` or API keys configured) the token is mandatory: a stage
service or pipeline worker without one refuses to start (`check_internal_auth`) instead of
trusting the network. `toolsight serve` generates a token per start when none is given;
compose and Kubernetes take it from a secret.
"""

from __future__ import annotations

import hmac
import logging
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

from fastapi import FastAPI, Request, Response
from fastapi.responses import JSONResponse

from services.common.api_keys import MIN_KEY_CHARS, ApiKey, key_digest, read_api_keys

if TYPE_CHECKING:
    from services.common.settings import Settings

PUBLIC_PATHS = frozenset(
    {"/healthz", "/readyz", "/metrics", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"}
    # the web viewer's static files (like /docs: no data; its API calls send the key)
    | {"/", "/viewer", "/viewer/", "/viewer/index.html", "/viewer/viewer.js", "/viewer/viewer.css"}
)
#: The web viewer's static files carry no data (its API calls need a key like any client).
STATIC_PATHS = frozenset({"/", "/viewer"})
STATIC_PREFIXES = ("/viewer/",)
INTERNAL_TOKEN_HEADER = "x-internal-token"


def load_api_keys(settings: Settings) -> list[ApiKey]:
    """Every key of `settings.api_keys` and `settings.api_keys_file`."""
    return read_api_keys(settings.api_keys.get_secret_value(), settings.api_keys_file)


def required_scope(method: str, path: str) -> str | None:
    """The scope a gateway route needs; None = any valid key."""
    if path == "/v1/demo":  # registers the demo instruments
        return "admin"
    if path == "/v1/instruments" and method == "POST":
        return "admin"
    if path.startswith("/v1/instruments/") and method == "DELETE":
        return "admin"
    if path.startswith("/v1/rigs") and method in ("POST", "DELETE"):  # register, reset, delete
        return "admin"
    if path == "/v1/demo":  # registers the demo instruments (and queues a job)
        return "admin"
    if path == "/v1/estimate" or path.startswith("/v1/jobs"):
        return "estimate"
    return None


def presented_key(request: Request) -> str | None:
    auth = request.headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
        return None
    key = request.headers.get("x-api-key")
    return key.strip() if key else None


class Authenticator:
    """Matches a presented key against the configured ones in constant time."""

    def __init__(self, keys: list[ApiKey]) -> None:
        self.keys = keys

    def identify(self, presented: str | None) -> ApiKey | None:
        if presented is None:
            return None
        d = key_digest(presented)
        found = None
        for k in self.keys:  # no early exit: the time does not depend on which key matched
            if hmac.compare_digest(d, k.digest):
                found = k
        return found


def _deny(status: int, message: str) -> JSONResponse:
    headers = {"WWW-Authenticate": 'Bearer realm="toolsight"'} if status == 401 else {}
    return JSONResponse(
        {"detail": {"field": "authorization", "message": message}},
        status_code=status,
        headers=headers,
    )


def install_api_key_auth(app: FastAPI, settings: Settings, log: logging.Logger) -> None:
    """Require API keys with scopes on the gateway (see the module docstring)."""
    keys = load_api_keys(settings)
    if not keys:
        log.warning(
            "AUTH DISABLED: no API keys configured (TOOLSIGHT_API_KEYS / "
            "TOOLSIGHT_API_KEYS_FILE); any client may estimate, register and delete "
            "instruments. Configure keys (and TOOLSIGHT_REQUIRE_AUTH=true) outside local dev."
        )
        return
    auth = Authenticator(keys)
    public = PUBLIC_PATHS if settings.public_health else frozenset()
    log.info(
        "API key auth enabled",
        extra={"fields": {"keys": len(keys), "public_health": settings.public_health}},
    )

    @app.middleware("http")
    async def _api_key(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        path = request.url.path
        if path in public or path in STATIC_PATHS or path.startswith(STATIC_PREFIXES):
            return await call_next(request)
        key = auth.identify(presented_key(request))
        if key is None:
            return _deny(401, "send a valid API key: `Authorization: Bearer <key>` or X-API-Key")
        scope = required_scope(request.method, path)
        if scope is not None and scope not in key.scopes:
            return _deny(403, f"this API key lacks the scope {scope!r}")
        return await call_next(request)


def internal_auth_required(settings: Settings) -> bool:
    """Auth is required of this deployment: `require_auth`, or API keys are configured."""
    return settings.require_auth or bool(load_api_keys(settings))


def internal_token(settings: Settings) -> str:
    """The internal token: `TOOLSIGHT_INTERNAL_TOKEN`, else the content of
    `TOOLSIGHT_INTERNAL_TOKEN_FILE` ("" when neither is set).

    Raises:
        ValueError: the token file is set but cannot be read.
    """
    tok = settings.internal_token.get_secret_value() if settings.internal_token else ""
    if tok or settings.internal_token_file is None:
        return tok
    try:
        return settings.internal_token_file.read_text().strip()
    except OSError as e:
        raise ValueError(f"TOOLSIGHT_INTERNAL_TOKEN_FILE: cannot read it: {e.strerror}") from None


def check_internal_auth(settings: Settings, who: str) -> None:
    """Fail fast when auth is required but no (or a short) internal token is configured.

    Raises:
        ValueError: naming `who` and the setting to provide.
    """
    tok = internal_token(settings)
    if tok and len(tok) < MIN_KEY_CHARS:
        raise ValueError(
            f"{who}: TOOLSIGHT_INTERNAL_TOKEN must have at least {MIN_KEY_CHARS} characters"
        )
    if not tok and internal_auth_required(settings):
        raise ValueError(
            f"{who}: auth is required (TOOLSIGHT_REQUIRE_AUTH or API keys configured) but "
            "TOOLSIGHT_INTERNAL_TOKEN is not set: the stage services would answer anyone. Set "
            "it (the same secret value for the stages and the workers; `toolsight serve` "
            "generates one)"
        )


def install_internal_token(app: FastAPI, settings: Settings, service: str) -> None:
    """Require `X-Internal-Token` on a stage service when a token is configured; refuse to
    start without one when auth is required (`check_internal_auth`)."""
    check_internal_auth(settings, service)
    token = internal_token(settings)
    if not token:
        return
    want = key_digest(token)
    public = PUBLIC_PATHS if settings.public_health else frozenset()

    @app.middleware("http")
    async def _internal(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        if request.url.path in public:
            return await call_next(request)
        got = request.headers.get(INTERNAL_TOKEN_HEADER, "")
        if not hmac.compare_digest(key_digest(got), want):
            return JSONResponse(
                {"detail": "stage services need the internal token (X-Internal-Token)"},
                status_code=401,
            )
        return await call_next(request)


def internal_headers(settings: Settings) -> dict[str, str]:
    """Headers the pipeline worker sends to the stages."""
    tok = internal_token(settings)
    return {INTERNAL_TOKEN_HEADER: tok} if tok else {}
