"""Checks of client input the pydantic models cannot express, and the shape of every error.

- JSON parts (`request`, `metadata`) are bounded in size and nesting depth *before* they are
  parsed (a 10 000-deep array would overflow the parser's recursion: a 500).
- Values echoed in error bodies are shortened (`shorten`): a 50 MB job id is not sent back.
- Symmetries must be rigid transforms (rotation with det +1, last row `[0, 0, 0, 1]`) and
  continuous axes non-zero; names must not hold control characters.
- `install_error_shapes`: every 4xx of the gateway has `detail = {field, message, ...}` (FastAPI's
  own query/form validation errors included) with its strings bounded.
"""

from __future__ import annotations

import json
import re
import unicodedata
from typing import Any, TypeVar

import numpy as np
from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

#: deepest nesting of a JSON part (the deepest valid request, a view's 4x4 matrix, has 5).
MAX_JSON_DEPTH = 16
#: bytes of a JSON part (`request` of an estimate, `metadata` of a registration).
MAX_JSON_BYTES = 1 << 20
#: characters of one echoed value / field name / message in an error body.
MAX_ECHO_CHARS = 80
_MAX_FIELD_CHARS = 200
_MAX_MESSAGE_CHARS = 1000

M = TypeVar("M", bound=BaseModel)

_STRINGS = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_BRACKETS = re.compile(rb"[\[\]{}]")


class InputError(ValueError):
    """Bad client input; `field` names it, `status` is the HTTP status (422 unless said)."""

    def __init__(self, field: str, message: str, status: int = 422) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message
        self.status = status

    def http(self) -> HTTPException:
        return field_error(self.status, self.field, self.message)


def field_error(status: int, field: str, message: str) -> HTTPException:
    """The gateway's error shape: `{"detail": {"field": ..., "message": ...}}`."""
    return HTTPException(status, detail={"field": field, "message": message})


def shorten(value: object, n: int = MAX_ECHO_CHARS) -> str:
    """`repr(value)`, cut to about `n` characters (the total length said when cut)."""
    text = repr(value) if not isinstance(value, str) or len(value) <= n else repr(value[:n])
    if isinstance(value, str) and len(value) > n:
        return f"{text[:-1]}...' ({len(value)} characters)"
    return text if len(text) <= n + 2 else text[:n] + "..."


def json_depth(data: bytes) -> int:
    """Deepest nesting of arrays/objects in JSON text (strings skipped), without parsing it."""
    depth = best = 0
    for m in _BRACKETS.finditer(_STRINGS.sub(b'""', data)):
        if m.group() in (b"[", b"{"):
            depth += 1
            best = max(best, depth)
        else:
            depth -= 1
    return best


def parse_json_part(
    raw: str | bytes, field: str, max_bytes: int = MAX_JSON_BYTES, max_depth: int = MAX_JSON_DEPTH
) -> Any:
    """Parse a JSON form part, refusing oversized (413) or too deeply nested (422) text.

    Raises:
        InputError: naming `field`: over `max_bytes`, nested deeper than `max_depth`, not JSON.
    """
    data = raw.encode("utf-8", "surrogatepass") if isinstance(raw, str) else raw
    if len(data) > max_bytes:
        raise InputError(field, f"{len(data)} bytes of JSON, the limit is {max_bytes}", 413)
    depth = json_depth(data)
    if depth > max_depth:
        raise InputError(field, f"JSON nested {depth} deep, the limit is {max_depth}")
    try:
        return json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(field, f"not valid JSON: {shorten(str(e), 200)}") from None
    except RecursionError:  # unreachable below MAX_JSON_DEPTH; kept as a 422, never a 500
        raise InputError(field, "JSON nested too deep") from None


def parse_model_part(model: type[M], raw: str | bytes, field: str) -> M:
    """`model` validated from the JSON form part `field` (`parse_json_part`).

    Raises:
        HTTPException: 413/422 naming `field` (`InputError`), 422 with the validation errors
            under `field`, without the input echoed (it may hold NaN/Inf or be huge).
    """
    try:
        return model.model_validate(parse_json_part(raw, field))
    except InputError as e:
        raise e.http() from None
    except ValidationError as e:
        raise HTTPException(
            422, detail=validation_detail(e.errors(include_url=False), field)
        ) from None


def control_characters(text: str) -> list[str]:
    """The control / format characters in `text` (NUL, ESC, CR, LF, bidi overrides, ...)."""
    return sorted({f"U+{ord(c):04X}" for c in text if unicodedata.category(c) in ("Cc", "Cf")})


def check_printable(text: str, field: str) -> str:
    """`text` unless it holds control characters (InputError naming them)."""
    bad = control_characters(text)
    if bad:
        raise InputError(field, f"must not contain control characters ({', '.join(bad[:5])})")
    return text


#: largest translation of a discrete symmetry, mm (instruments are < 1 m).
MAX_SYMMETRY_OFFSET_MM = 10_000.0


def check_symmetries(discrete: list[list[float]], continuous: list[Any], where: str) -> None:
    """Discrete symmetries are rigid (4, 4) transforms; continuous axes are non-zero.

    `continuous` holds objects with `axis` and `offset` (3 finite floats each).

    Raises:
        InputError: naming `where.symmetries_discrete[i]` / `where.symmetries_continuous[i]`.
    """
    for i, values in enumerate(discrete):
        field = f"{where}.symmetries_discrete[{i}]"
        S = np.asarray(values, dtype=np.float64)
        if S.size != 16:
            raise InputError(field, f"needs 16 values (4x4 row-major), got {S.size}")
        S = S.reshape(4, 4)
        R = S[:3, :3]
        if not np.allclose(S[3], [0.0, 0.0, 0.0, 1.0]):
            raise InputError(field, "last row must be [0, 0, 0, 1]")
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        if err > 1e-4 or float(np.linalg.det(R)) <= 0:
            raise InputError(
                field, f"rotation part is not a rotation (|R R^T - I| = {err:.2g}, det > 0 needed)"
            )
        if float(np.abs(S[:3, 3]).max()) > MAX_SYMMETRY_OFFSET_MM:
            raise InputError(field, f"translation over {MAX_SYMMETRY_OFFSET_MM:g} mm")
    for i, sym in enumerate(continuous):
        field = f"{where}.symmetries_continuous[{i}]"
        axis = np.asarray(sym.axis, dtype=np.float64)
        if float(np.linalg.norm(axis)) < 1e-6:
            raise InputError(f"{field}.axis", "must be a non-zero direction")
        if float(np.abs(np.asarray(sym.offset, dtype=np.float64)).max()) > MAX_SYMMETRY_OFFSET_MM:
            raise InputError(f"{field}.offset", f"over {MAX_SYMMETRY_OFFSET_MM:g} mm")


def _bounded(detail: Any) -> Any:
    """`detail` with its field / message strings and nested error lists cut to bounded size."""
    if isinstance(detail, str):
        return detail[:_MAX_MESSAGE_CHARS]
    if isinstance(detail, dict):
        out: dict[str, Any] = {}
        for k, v in detail.items():
            if isinstance(v, str):
                out[k] = v[: _MAX_FIELD_CHARS if k == "field" else _MAX_MESSAGE_CHARS]
            elif k == "errors" and isinstance(v, list):
                out[k] = [_bounded(e) for e in v[:10]]
            elif k == "loc" and isinstance(v, list | tuple):
                out[k] = [str(p)[:_MAX_FIELD_CHARS] if isinstance(p, str) else p for p in v]
            else:
                out[k] = v
        return out
    return detail


def validation_detail(errors: list[Any], prefix: str = "") -> dict[str, Any]:
    """`{field, message, errors}` of pydantic errors (inputs and URLs never echoed)."""
    first = errors[0] if errors else {"loc": (), "msg": "invalid"}
    loc = [str(p) for p in first.get("loc", ())]
    field = ".".join(([prefix] if prefix else []) + loc)
    clean = [
        {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": e.get("type", "")}
        for e in errors
    ]
    return {
        "field": field or prefix or "request",
        "message": str(first.get("msg", "")),
        "errors": clean,
    }


def install_error_shapes(app: FastAPI) -> None:
    """Every HTTP error of the gateway in the documented `{detail: {field, message}}` shape with
    bounded strings; FastAPI's request validation (query, path, form fields) included."""

    @app.exception_handler(RequestValidationError)
    async def _request_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = list(exc.errors())
        detail = validation_detail(
            [{**e, "loc": tuple(e.get("loc", ()))[1:] or tuple(e.get("loc", ()))} for e in errors]
        )
        return JSONResponse({"detail": _bounded(detail)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse(
            {"detail": _bounded(exc.detail)},
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )


async def refuse_duplicate_parts(request: Request, names: tuple[str, ...]) -> None:
    """422 when a multipart part named in `names` was sent more than once (the form is
    already parsed and cached by then)."""
    form = await request.form()
    for name in names:
        if len(form.getlist(name)) > 1:
            raise InputError(name, "part sent more than once").http()
