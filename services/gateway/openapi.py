"""What the gateway's OpenAPI document says beyond the routes' own declarations, derived from
the rules the gateway enforces, so that generated clients and Swagger's Authorize button see
the API as it is:

- `securitySchemes` (bearer token, `X-API-Key` header) on every route the API key middleware
  guards (`services.common.auth`: everything but the public paths), with 401 and, where a scope
  is needed, 403;
- the `Idempotency-Key` header of the estimate routes;
- a `Location` header (the status URL to poll) on every 202 answer;
- per route only the error statuses it can answer (`ROUTE_ERRORS`, plus 401/403 from the auth
  rules and 503 on every `/v1` route: Redis unavailable or the gateway not ready yet);
- a `Link` header (`rel="next"`) on the paginated lists.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI

from services.common.auth import PUBLIC_PATHS, required_scope
from services.common.queue import JOB_ID
from services.gateway.schemas import ERROR_RESPONSES, ErrorResponse

IDEMPOTENCY_HEADER = "Idempotency-Key"
SECURITY_SCHEMES: dict[str, dict[str, Any]] = {
    "bearerAuth": {
        "type": "http",
        "scheme": "bearer",
        "description": "`Authorization: Bearer <key>`: a key of TOOLSIGHT_API_KEYS (required "
        "when the gateway has keys configured)",
    },
    "apiKeyHeader": {
        "type": "apiKey",
        "in": "header",
        "name": "X-API-Key",
        "description": "the same key in the X-API-Key header",
    },
}
#: either scheme (OpenAPI: the entries of `security` are alternatives)
SECURITY: list[dict[str, list[str]]] = [{"bearerAuth": []}, {"apiKeyHeader": []}]

#: The error statuses each route answers by itself (401/403/503 are added from the rules above).
#: 400: malformed multipart or Content-Length; 413: body over its route's limit.
ROUTE_ERRORS: dict[tuple[str, str], tuple[int, ...]] = {
    ("get", "/v1/instruments"): (422,),
    ("post", "/v1/instruments"): (400, 409, 413, 422),
    ("get", "/v1/instruments/{instrument_id}"): (404, 422),
    ("delete", "/v1/instruments/{instrument_id}"): (404, 422),
    ("get", "/v1/instruments/{instrument_id}/preview.png"): (404, 409, 422),
    ("post", "/v1/estimate"): (400, 404, 409, 410, 413, 415, 422, 429, 500, 502, 504),
    ("post", "/v1/jobs/estimate"): (400, 404, 409, 413, 415, 422, 429),
    ("get", "/v1/jobs"): (422,),
    ("get", "/v1/jobs/{job_id}"): (404, 422),
    ("delete", "/v1/jobs/{job_id}"): (404, 422),
    ("get", "/v1/jobs/{job_id}/views/{cam_id}/overlay.png"): (404, 409, 422),
    ("post", "/v1/demo"): (409, 429, 502),
    ("post", "/v1/rigs"): (400, 413, 422),
    ("get", "/v1/rigs"): (422,),
    ("get", "/v1/rigs/{rig_id}"): (404, 422),
    ("delete", "/v1/rigs/{rig_id}"): (404, 422),
    ("post", "/v1/rigs/{rig_id}/reset"): (404, 422),
}

#: What each status means on this API (the text of `schemas.ERROR_RESPONSES`, plus 500).
ERROR_TEXT: dict[int, str] = {
    **{int(code): str(v["description"]) for code, v in ERROR_RESPONSES.items()},
    500: "the job failed without a more specific status (see `detail.message`)",
}

_PAGINATED = ("/v1/instruments", "/v1/jobs", "/v1/rigs")
_LINK_HEADER = {
    "Link": {
        "description": 'the next page: `<URL>; rel="next"` (absent on the last page)',
        "schema": {"type": "string"},
    }
}
_LOCATION_HEADER = {
    "Location": {
        "description": "the URL to poll for the status (the body's `status_url`)",
        "schema": {"type": "string"},
    }
}


def _idempotency_parameter() -> dict[str, Any]:
    return {
        "name": IDEMPOTENCY_HEADER,
        "in": "header",
        "required": False,
        "description": "idempotency key (the request's `job_id` wins when both are sent): a "
        "retry with the same key and the same request is the same job (and, once done, its "
        "result), never a second one; the same key with another request is refused (409). "
        "Default: a new job id",
        "schema": {"type": "string", "pattern": JOB_ID.pattern, "maxLength": 128},
    }


def _error_response(code: int, existing: dict[str, Any] | None) -> dict[str, Any]:
    out = dict(existing or {})
    out.setdefault("description", ERROR_TEXT[code])
    out["content"] = {
        "application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}
    }
    if code in (429, 503):
        out["headers"] = {
            "Retry-After": {"description": "seconds to wait", "schema": {"type": "integer"}}
        }
    return out


def route_errors(method: str, path: str) -> set[int]:
    """Every error status of one route: its own, the auth statuses and 503."""
    codes = set(ROUTE_ERRORS.get((method, path), ()))
    if path.startswith("/v1/"):
        codes.add(503)
    if path not in PUBLIC_PATHS:
        codes.add(401)
        if required_scope(method.upper(), path.replace("{", "").replace("}", "")):
            codes.add(403)
    return codes


def _operation(method: str, path: str, op: dict[str, Any]) -> None:
    responses: dict[str, Any] = op.setdefault("responses", {})
    own = {int(c) for c in responses if c.isdigit() and int(c) >= 400}
    allowed = route_errors(method, path) | (own - {422})  # FastAPI adds 422 to every route
    for code in own - allowed:
        del responses[str(code)]
    for code in sorted(allowed):
        if path.startswith("/v1/"):  # the API's error shape (health probes answer their own)
            responses[str(code)] = _error_response(code, responses.get(str(code)))
    if path not in PUBLIC_PATHS:
        op["security"] = SECURITY
        scope = required_scope(method.upper(), path.replace("{", "").replace("}", ""))
        need = f"the `{scope}` scope" if scope else "any scope"
        note = f"Needs an API key with {need} when the gateway has keys configured."
        op["description"] = (op.get("description", "") + "\n\n" + note).strip()
    if method == "post" and path in ("/v1/estimate", "/v1/jobs/estimate"):
        params = op.setdefault("parameters", [])
        if not any(p.get("name") == IDEMPOTENCY_HEADER for p in params):
            params.append(_idempotency_parameter())
    if "202" in responses:
        responses["202"].setdefault("headers", {}).update(_LOCATION_HEADER)
    if method == "get" and path in _PAGINATED and "200" in responses:
        responses["200"].setdefault("headers", {}).update(_LINK_HEADER)


def install_openapi(app: FastAPI) -> None:
    """Complete `app.openapi()` as the module docstring says (once, then cached)."""
    base: Callable[[], dict[str, Any]] = app.openapi

    def openapi() -> dict[str, Any]:
        if getattr(app.state, "openapi_completed", False) and app.openapi_schema is not None:
            return app.openapi_schema
        doc = base()
        comps = doc.setdefault("components", {})
        comps.setdefault("securitySchemes", {}).update(SECURITY_SCHEMES)
        schemas = comps.setdefault("schemas", {})
        err = ErrorResponse.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(err.pop("$defs", {}))
        schemas["ErrorResponse"] = err
        for path, ops in doc.get("paths", {}).items():
            for method, op in ops.items():
                _operation(method, path, op)
        app.openapi_schema = doc
        app.state.openapi_completed = True
        return doc

    app.openapi = openapi  # type: ignore[method-assign]
