"""The API calls as data, shared by `Client` and `AsyncClient` (sans-I/O): functions that
build a request description (`Call`) and functions and small state objects that read the
answers, so the two clients only send, await and sleep. No I/O here except reading the mesh
file to register."""

from __future__ import annotations

import io
import json
import time
import uuid
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

import httpx
import numpy as np

from toolsight.client.encoding import Camera, FilePart, estimate_parts, multipart_body, rig_cameras
from toolsight.client.errors import ApiError, InstrumentFailedError
from toolsight.client.results import EstimateResult, Instrument, Job, RawAnswer
from toolsight.client.retry import retry_after_s

if TYPE_CHECKING:  # typing.Unpack is Python >= 3.11; only the type checker needs it
    from typing_extensions import Unpack

IDEMPOTENCY_HEADER = "Idempotency-Key"
UNITS = ("mm", "cm", "m")


class RegisterOptions(TypedDict, total=False):
    """The optional keywords of a registration (`Client.register`, `register_call`), with
    their defaults: `obj_id` (None: the gateway picks one), `center` (True: move the origin
    to the bounding-box centre; False keeps the CAD frame), `symmetries_discrete` ((4, 4)
    transforms, mm; none), `symmetries_continuous` (`{axis, offset}` mappings; none),
    `mesh_file` (the mesh's name inside a zip; None), `check_extents` (True)."""

    obj_id: int | None
    center: bool
    symmetries_discrete: Sequence[np.ndarray]
    symmetries_continuous: Sequence[Mapping[str, Sequence[float]]]
    mesh_file: str | None
    check_extents: bool


class FrameSetOptions(TypedDict, total=False):
    """The optional keywords of one frame set (`Client.estimate`, `Client.submit`,
    `estimate_request`), all None by default: `depths` (cam_id -> (H, W) uint16 in units of
    the camera's `depth_scale`, or float mm), the cameras as `cameras` (cam_id -> `Camera`
    or its mapping) or a `rig` file (`toolsight rig import`), exactly one of them;
    `instrument_ids` (None: every ready instrument), `options` (the request's
    `EstimateOptions`: `refine`, `use_depth`, `backends`, ...), `timestamps_us` (cam_id ->
    capture time), `track_id` (tracking mode)."""

    depths: Mapping[int, np.ndarray] | None
    cameras: Mapping[int, Camera | Mapping[str, Any]] | None
    rig: str | Path | Mapping[str, Any] | None
    instrument_ids: Sequence[str] | None
    options: Mapping[str, Any] | None
    timestamps_us: Mapping[int, int] | None
    track_id: str | None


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


def auth_headers(api_key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def new_idempotency_key() -> str:
    return uuid.uuid4().hex


# -- reading answers ------------------------------------------------------------------------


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


def raw_answer(resp: httpx.Response, what: str, seconds: float) -> RawAnswer:
    """A successful estimate answer with the request's and the answer's sizes (bytes)."""
    out: dict[str, Any] = check(resp, what)
    size = int(resp.request.headers.get("content-length", 0))
    return RawAnswer(out, size, len(resp.content), seconds)


def accepted_job(resp_json: Mapping[str, Any]) -> Job:
    """The `JobAccepted` answer of `POST /v1/jobs/estimate`."""
    d = resp_json
    return Job(str(d["job_id"]), str(d["status"]), str(d["status_url"]))


def png_content(resp: httpx.Response, what: str) -> bytes:
    """The body of a PNG answer; `ApiError` for an error status."""
    if resp.status_code >= 400:
        check(resp, what)
    return resp.content


# -- polling --------------------------------------------------------------------------------


class ReadyWait:
    """Waiting for instruments to be `ready` (in the order given): `pending()` to query,
    `record` each answer, then `finished()`."""

    def __init__(self, ids: str | Instrument | Iterable[str | Instrument], timeout_s: float):
        items = [ids] if isinstance(ids, (str, Instrument)) else list(ids)
        self.order = [i.id if isinstance(i, Instrument) else str(i) for i in items]
        self.done: dict[str, Instrument] = {}
        self.timeout_s = timeout_s
        self.deadline = time.monotonic() + timeout_s

    def pending(self) -> list[str]:
        return [i for i in self.order if i not in self.done]

    def record(self, instrument_id: str, info: Instrument) -> None:
        """One instrument's state; `InstrumentFailedError` when it failed."""
        if info.status == "failed":
            raise InstrumentFailedError(instrument_id, info.name, info.error)
        if info.status == "ready":
            self.done[instrument_id] = info

    def finished(self) -> list[Instrument] | None:
        """All ready -> the instruments; None -> poll again; TimeoutError naming those still
        pending past the deadline."""
        pending = self.pending()
        if not pending:
            return [self.done[i] for i in self.order]
        if time.monotonic() > self.deadline:
            raise TimeoutError(f"instruments not ready after {self.timeout_s:g} s: {pending}")
        return None


class JobWait:
    """Waiting for a job to end: `outcome` of each `JobStatus` polled."""

    def __init__(self, job_id: str, timeout_s: float):
        self.job_id = job_id
        self.timeout_s = timeout_s
        self.deadline = time.monotonic() + timeout_s

    def outcome(self, status: Mapping[str, Any]) -> EstimateResult | None:
        """`done` -> its result; None -> poll again; `ApiError` (the job's `error_code`) when
        it ended failed / cancelled / expired, TimeoutError past the deadline."""
        job_id = self.job_id
        if status["status"] == "done":
            return EstimateResult.from_json(status["result"])
        if status["status"] in ("failed", "cancelled", "expired"):
            code = int(status.get("error_code") or 500)
            raise ApiError(f"job {job_id} {status['status']}", code, status.get("error"))
        if time.monotonic() > self.deadline:
            raise TimeoutError(f"job {job_id} still {status['status']} after {self.timeout_s:g} s")
        return None


# -- building requests ----------------------------------------------------------------------


def instrument_call(instrument_id: str) -> Call:
    return Call("GET", f"/v1/instruments/{instrument_id}", f"GET instrument {instrument_id}", True)


def instruments_call(page_size: int) -> Call:
    """The first page of `GET /v1/instruments`; `next_page_call` gives the following ones."""
    return Call("GET", "/v1/instruments", "GET /v1/instruments", True, params={"limit": page_size})


def next_page_call(resp: httpx.Response) -> Call | None:
    url = next_url(resp)
    return Call("GET", url, "GET /v1/instruments", True) if url else None


def delete_instrument_call(instrument_id: str) -> Call:
    path = f"/v1/instruments/{instrument_id}"
    return Call("DELETE", path, f"DELETE instrument {instrument_id}", True)


def job_call(job_id: str) -> Call:
    return Call("GET", f"/v1/jobs/{job_id}", f"GET job {job_id}", True)


def cancel_job_call(job_id: str) -> Call:
    return Call("DELETE", f"/v1/jobs/{job_id}", f"DELETE job {job_id}", True)


def overlay_call(job_id: str, cam_id: int, coarse: bool) -> Call:
    return Call(
        "GET",
        f"/v1/jobs/{job_id}/views/{cam_id}/overlay.png",
        f"GET overlay of job {job_id} camera {cam_id}",
        True,
        params={"coarse": "true"} if coarse else None,
    )


def register_call(
    mesh_path: str | Path, name: str, units: str, **options: Unpack[RegisterOptions]
) -> Call:
    """`POST /v1/instruments` (`options`: see `RegisterOptions`). A mesh with sibling files
    sharing its stem (BOP `obj_000001.ply` + its texture `obj_000001.png`, OBJ + MTL) is sent
    as a zip of them all, so textures travel with it; a `.zip` is sent as it is (`mesh_file`
    names the mesh in it)."""
    mesh = Path(mesh_path)
    if not mesh.is_file():
        raise FileNotFoundError(f"mesh_path: no file {mesh}")
    if units not in UNITS:
        raise ValueError(f"units must be one of {list(UNITS)}, got {units!r}")
    obj_id = options.get("obj_id")
    mesh_file = options.get("mesh_file")
    meta: dict[str, Any] = {"name": name, "units": units}  # the API's defaults for the rest
    if not options.get("center", True):
        meta["center"] = False
    if not options.get("check_extents", True):
        meta["check_extents"] = False
    if symmetries_discrete := options.get("symmetries_discrete", ()):
        meta["symmetries_discrete"] = [
            [float(v) for v in np.asarray(S, dtype=np.float64).reshape(16)]
            for S in symmetries_discrete
        ]
    if symmetries_continuous := options.get("symmetries_continuous", ()):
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


def registered_id(resp_json: Mapping[str, Any]) -> str:
    """The new instrument's id in the `InstrumentAccepted` answer."""
    return str(resp_json["id"])


def estimate_request(
    images: Mapping[int, np.ndarray],
    *,
    timeout_s: float | None = None,
    deadline_s: float | None = None,
    **frame_set: Unpack[FrameSetOptions],
) -> tuple[dict[str, Any], list[FilePart]]:
    """(`EstimateRequest` JSON, image parts) of one frame set (`frame_set`: see
    `FrameSetOptions`); the cameras come from `cameras` or from a `rig` file, not both."""
    cameras, rig = frame_set.get("cameras"), frame_set.get("rig")
    if (cameras is None) == (rig is None):
        raise ValueError("give the cameras either as cameras= or as rig=, exactly one of them")
    cams: Mapping[int, Camera | Mapping[str, Any]] = (
        rig_cameras(rig) if rig is not None else cameras or {}
    )
    depths = frame_set.get("depths")
    views, parts = estimate_parts(images, cams, depths, frame_set.get("timestamps_us"))
    opts = dict(frame_set.get("options") or {})
    instrument_ids = frame_set.get("instrument_ids")
    if instrument_ids is not None:
        opts["instrument_ids"] = list(instrument_ids)
    if depths is None:
        opts.setdefault("use_depth", False)
    request: dict[str, Any] = {"views": views, "options": opts}
    for key, value in (
        ("timeout_s", timeout_s),
        ("deadline_s", deadline_s),
        ("track_id", frame_set.get("track_id")),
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
