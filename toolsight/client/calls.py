"""The API calls as data (method, path, parts), shared by `Client` and `AsyncClient`, and the
reading of their answers; no I/O here except reading the mesh file to register."""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from toolsight.client.encoding import Camera, FilePart, estimate_parts, multipart_body, rig_cameras
from toolsight.client.errors import ApiError
from toolsight.client.retry import retry_after_s

IDEMPOTENCY_HEADER = "Idempotency-Key"
UNITS = ("mm", "cm", "m")


@dataclass
class Call:
    """One request; `idempotent`: repeating it is harmless (GET, DELETE, a POST carrying an
    idempotency key), so it is retried on 429/503 and on lost connections."""

    method: str
    path: str
    what: str
    idempotent: bool
    params: dict[str, Any] | None = None
    files: list[FilePart] | None = None
    data: dict[str, str] | None = None
    headers: dict[str, str] = field(default_factory=dict)

    def kwargs(self) -> dict[str, Any]:
        return {
            "params": self.params,
            "files": self.files,
            "data": self.data,
            "headers": self.headers or None,
        }


def check(resp: httpx.Response, what: str) -> Any:
    """The JSON of a success answer (None when empty); `ApiError` for an error status."""
    if resp.status_code >= 400:
        try:
            body = resp.json()
            detail = body.get("detail", body) if isinstance(body, dict) else body
        except ValueError:
            detail = resp.text
        raise ApiError(what, resp.status_code, detail, retry_after_s(resp))
    return resp.json() if resp.content else None


def next_url(resp: httpx.Response) -> str | None:
    """The `Link: <...>; rel="next"` page of a paginated list (None on the last page)."""
    nxt = resp.links.get("next")
    return nxt.get("url") if nxt else None


def register_call(
    mesh_path: str | Path,
    name: str,
    units: str,
    *,
    obj_id: int | None = None,
    center: bool = True,
    symmetries_discrete: Sequence[np.ndarray] = (),
    symmetries_continuous: Sequence[Mapping[str, Sequence[float]]] = (),
    mesh_file: str | None = None,
    check_extents: bool = True,
) -> Call:
    """`POST /v1/instruments`. A mesh with sibling files sharing its stem (BOP
    `obj_000001.ply` + its texture `obj_000001.png`, OBJ + MTL) is sent as a zip of them all,
    so textures travel with it; a `.zip` is sent as it is (`mesh_file` names the mesh in it)."""
    mesh = Path(mesh_path)
    if not mesh.is_file():
        raise FileNotFoundError(f"mesh_path: no file {mesh}")
    if units not in UNITS:
        raise ValueError(f"units must be one of {list(UNITS)}, got {units!r}")
    meta: dict[str, Any] = {"name": name, "units": units}  # the API's defaults for the rest
    if not center:
        meta["center"] = False
    if not check_extents:
        meta["check_extents"] = False
    if symmetries_discrete:
        meta["symmetries_discrete"] = [
            [float(v) for v in np.asarray(S, dtype=np.float64).reshape(16)]
            for S in symmetries_discrete
        ]
    if symmetries_continuous:
        meta["symmetries_continuous"] = [
            {
                "axis": [float(v) for v in s["axis"]],
                "offset": [float(v) for v in s.get("offset", (0.0, 0.0, 0.0))],
            }
            for s in symmetries_continuous
        ]
    if obj_id is not None:
        meta["obj_id"] = int(obj_id)
    siblings = sorted(p for p in mesh.parent.glob(f"{mesh.stem}.*") if p.is_file())
    if mesh.suffix.lower() != ".zip" and len(siblings) > 1:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            for f in siblings:
                z.write(f, f.name)
        filename, data = f"{mesh.stem}.zip", buf.getvalue()
        meta["mesh_file"] = mesh_file or mesh.name
    else:
        filename, data = mesh.name, mesh.read_bytes()
        if mesh_file is not None:
            meta["mesh_file"] = mesh_file
    return Call(
        "POST",
        "/v1/instruments",
        f"POST /v1/instruments ({mesh.name})",
        idempotent=False,  # a repeated registration would register the mesh twice
        files=[("mesh", (filename, data, "application/octet-stream"))],
        data={"metadata": json.dumps(meta)},
    )


def estimate_request(
    images: Mapping[int, np.ndarray],
    *,
    depths: Mapping[int, np.ndarray] | None = None,
    cameras: Mapping[int, Camera | Mapping[str, Any]] | None = None,
    rig: str | Path | Mapping[str, Any] | None = None,
    instrument_ids: Sequence[str] | None = None,
    options: Mapping[str, Any] | None = None,
    timestamps_us: Mapping[int, int] | None = None,
    timeout_s: float | None = None,
    deadline_s: float | None = None,
    track_id: str | None = None,
) -> tuple[dict[str, Any], list[FilePart]]:
    """(`EstimateRequest` JSON, image parts) of one frame set; the cameras come from
    `cameras` (cam_id -> `Camera` or its mapping) or from a `rig` file, not both."""
    if (cameras is None) == (rig is None):
        raise ValueError("give the cameras either as cameras= or as rig=, exactly one of them")
    cams: Mapping[int, Camera | Mapping[str, Any]] = (
        rig_cameras(rig) if rig is not None else cameras or {}
    )
    views, parts = estimate_parts(images, cams, depths, timestamps_us)
    opts = dict(options or {})
    if instrument_ids is not None:
        opts["instrument_ids"] = list(instrument_ids)
    if depths is None:
        opts.setdefault("use_depth", False)
    request: dict[str, Any] = {"views": views, "options": opts}
    for key, value in (
        ("timeout_s", timeout_s),
        ("deadline_s", deadline_s),
        ("track_id", track_id),
    ):
        if value is not None:
            request[key] = value
    return request, parts


def estimate_call(
    request: Mapping[str, Any], parts: Sequence[FilePart], idempotency_key: str, sync: bool
) -> Call:
    """`POST /v1/estimate` (sync) or `/v1/jobs/estimate` with an idempotency key: a retry of
    the call is the same job on the gateway, never a second one."""
    path = "/v1/estimate" if sync else "/v1/jobs/estimate"
    return Call(
        "POST",
        path,
        f"POST {path}",
        idempotent=True,
        files=multipart_body(request, list(parts)),
        headers={IDEMPOTENCY_HEADER: idempotency_key},
    )
