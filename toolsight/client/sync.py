"""`Client`: the gateway's `/v1` API from Python, synchronously (httpx)."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from toolsight.client.calls import (
    Call,
    check,
    estimate_call,
    estimate_request,
    next_url,
    register_call,
)
from toolsight.client.encoding import Camera, FilePart
from toolsight.client.errors import ApiError, InstrumentFailedError
from toolsight.client.results import EstimateResult, Instrument, Job
from toolsight.client.retry import RETRYABLE_STATUS, RetryPolicy, retry_after_s, retryable_error


@dataclass(frozen=True)
class RawAnswer:
    """A successful estimate call as received: its JSON, the request's and the answer's
    sizes (bytes) and the wall time of the last attempt (s)."""

    json: dict[str, Any]
    request_bytes: int
    response_bytes: int
    seconds: float


def auth_headers(api_key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def new_idempotency_key() -> str:
    return uuid.uuid4().hex


class Client:
    """Calls of the gateway (`url`, e.g. `http://127.0.0.1:8000`); every error status raises
    `ApiError` (status, field, message). `api_key` is sent as `Authorization: Bearer`.

    429 and 503 answers and lost connections are retried up to `retry.max_retries` times,
    waiting `Retry-After` (capped at `retry.max_wait_s`); estimate calls carry an
    `Idempotency-Key` generated per call, so a retry is the same job, never a second one.
    Registration is retried only when the request never reached the gateway.
    """

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        *,
        timeout_s: float = 300.0,
        retry: RetryPolicy | None = None,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.url = url.rstrip("/")
        self.retry = retry or RetryPolicy()
        self._sleep = sleep
        self.http = httpx.Client(
            base_url=self.url,
            timeout=timeout_s,
            headers=auth_headers(api_key),
            transport=transport,
        )

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, call: Call) -> httpx.Response:
        """One call with the bounded retries; the last answer (any status)."""
        attempt = 0
        while True:
            try:
                resp = self.http.request(call.method, call.path, **call.kwargs())
            except httpx.TransportError as e:
                if attempt >= self.retry.max_retries or not retryable_error(e, call.idempotent):
                    raise
                wait = self.retry.wait_s(attempt)
            else:
                retry = call.idempotent and resp.status_code in RETRYABLE_STATUS
                if not retry or attempt >= self.retry.max_retries:
                    return resp
                wait = self.retry.wait_s(attempt, retry_after_s(resp))
            self._sleep(wait)
            attempt += 1

    def _json(self, call: Call) -> Any:
        return check(self.send(call), call.what)

    # -- instruments ------------------------------------------------------------------------
    def register(
        self,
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
    ) -> Instrument:
        """Register a mesh (OBJ/PLY/STL/GLB/GLTF or a zip) in `units` (mm, cm, m); its
        templates render in the background (`wait_ready`). `center`: move the origin to the
        bounding-box centre (false keeps the CAD frame, so poses refer to its origin);
        `symmetries_discrete`: (4, 4) transforms (mm); `symmetries_continuous`: `{axis,
        offset}`."""
        call = register_call(
            mesh_path,
            name,
            units,
            obj_id=obj_id,
            center=center,
            symmetries_discrete=symmetries_discrete,
            symmetries_continuous=symmetries_continuous,
            mesh_file=mesh_file,
            check_extents=check_extents,
        )
        accepted = self._json(call)
        return self.instrument(accepted["id"])

    def instrument(self, instrument_id: str) -> Instrument:
        call = Call(
            "GET", f"/v1/instruments/{instrument_id}", f"GET instrument {instrument_id}", True
        )
        return Instrument.from_json(self._json(call))

    def instruments(self, page_size: int = 100) -> list[Instrument]:
        """Every registered instrument (all pages of `GET /v1/instruments`), by obj_id."""
        out: list[Instrument] = []
        call: Call | None = Call(
            "GET", "/v1/instruments", "GET /v1/instruments", True, params={"limit": page_size}
        )
        while call is not None:
            resp = self.send(call)
            out += [Instrument.from_json(d) for d in check(resp, call.what)]
            url = next_url(resp)
            call = Call("GET", url, "GET /v1/instruments", True) if url else None
        return out

    def delete_instrument(self, instrument_id: str) -> None:
        path = f"/v1/instruments/{instrument_id}"
        self._json(Call("DELETE", path, f"DELETE instrument {instrument_id}", True))

    def wait_ready(
        self,
        ids: str | Instrument | Iterable[str | Instrument],
        timeout_s: float = 600.0,
        poll_s: float = 0.5,
    ) -> list[Instrument]:
        """Poll until every instrument is `ready` (in the order given);
        `InstrumentFailedError` when one failed, TimeoutError naming those still pending."""
        items = [ids] if isinstance(ids, (str, Instrument)) else list(ids)
        order = [i.id if isinstance(i, Instrument) else str(i) for i in items]
        done: dict[str, Instrument] = {}
        deadline = time.monotonic() + timeout_s
        while True:
            for iid in [i for i in order if i not in done]:
                info = self.instrument(iid)
                if info.status == "failed":
                    raise InstrumentFailedError(iid, info.name, info.error)
                if info.status == "ready":
                    done[iid] = info
            pending = [i for i in order if i not in done]
            if not pending:
                return [done[i] for i in order]
            if time.monotonic() > deadline:
                raise TimeoutError(f"instruments not ready after {timeout_s:g} s: {pending}")
            self._sleep(poll_s)

    # -- estimate ---------------------------------------------------------------------------
    def estimate(
        self,
        images: Mapping[int, np.ndarray],
        *,
        depths: Mapping[int, np.ndarray] | None = None,
        cameras: Mapping[int, Camera | Mapping[str, Any]] | None = None,
        rig: str | Path | Mapping[str, Any] | None = None,
        instrument_ids: Sequence[str] | None = None,
        options: Mapping[str, Any] | None = None,
        timestamps_us: Mapping[int, int] | None = None,
        timeout_s: float | None = None,
        track_id: str | None = None,
        idempotency_key: str | None = None,
    ) -> EstimateResult:
        """Poses of one synchronized frame set (`POST /v1/estimate`).

        `images`: cam_id -> (H, W, 3) uint8 RGB; `depths`: cam_id -> (H, W) uint16 (units of
        the camera's `depth_scale`) or float mm; the cameras as `cameras` (cam_id -> `Camera`)
        or a `rig` file (`toolsight rig import`). `options`: the request's `EstimateOptions`
        (`refine`, `use_depth`, `backends`, ...); `track_id`: tracking mode. A 504 (deadline
        passed) raises `ApiError` whose `detail['job_id']` can be given to `wait_job`.
        """
        request, parts = estimate_request(
            images,
            depths=depths,
            cameras=cameras,
            rig=rig,
            instrument_ids=instrument_ids,
            options=options,
            timestamps_us=timestamps_us,
            timeout_s=timeout_s,
            track_id=track_id,
        )
        raw = self.send_estimate(request, parts, idempotency_key=idempotency_key)
        return EstimateResult.from_json(raw.json)

    def send_estimate(
        self,
        request: Mapping[str, Any],
        parts: Sequence[FilePart],
        *,
        idempotency_key: str | None = None,
    ) -> RawAnswer:
        """`POST /v1/estimate` of an `EstimateRequest` JSON and its encoded image parts."""
        call = estimate_call(request, parts, idempotency_key or new_idempotency_key(), sync=True)
        t0 = time.perf_counter()
        resp = self.send(call)
        seconds = time.perf_counter() - t0
        out: dict[str, Any] = check(resp, call.what)
        size = int(resp.request.headers.get("content-length", 0))
        return RawAnswer(out, size, len(resp.content), seconds)

    def submit(
        self,
        images: Mapping[int, np.ndarray],
        *,
        depths: Mapping[int, np.ndarray] | None = None,
        cameras: Mapping[int, Camera | Mapping[str, Any]] | None = None,
        rig: str | Path | Mapping[str, Any] | None = None,
        instrument_ids: Sequence[str] | None = None,
        options: Mapping[str, Any] | None = None,
        timestamps_us: Mapping[int, int] | None = None,
        deadline_s: float | None = None,
        track_id: str | None = None,
        idempotency_key: str | None = None,
    ) -> Job:
        """Queue the same request as `estimate` (`POST /v1/jobs/estimate` -> 202); then
        `wait_job(job.job_id)`."""
        request, parts = estimate_request(
            images,
            depths=depths,
            cameras=cameras,
            rig=rig,
            instrument_ids=instrument_ids,
            options=options,
            timestamps_us=timestamps_us,
            deadline_s=deadline_s,
            track_id=track_id,
        )
        return self.submit_parts(request, parts, idempotency_key=idempotency_key)

    def submit_parts(
        self,
        request: Mapping[str, Any],
        parts: Sequence[FilePart],
        *,
        idempotency_key: str | None = None,
    ) -> Job:
        """`POST /v1/jobs/estimate` of an `EstimateRequest` JSON and its image parts."""
        call = estimate_call(request, parts, idempotency_key or new_idempotency_key(), sync=False)
        d = self._json(call)
        return Job(str(d["job_id"]), str(d["status"]), str(d["status_url"]))

    def job(self, job_id: str) -> dict[str, Any]:
        """`GET /v1/jobs/{job_id}` -> the `JobStatus` JSON."""
        out: dict[str, Any] = self._json(
            Call("GET", f"/v1/jobs/{job_id}", f"GET job {job_id}", True)
        )
        return out

    def wait_job(
        self, job_id: str, timeout_s: float = 300.0, poll_s: float = 0.5
    ) -> EstimateResult:
        """Poll a job until `done` -> its result; `ApiError` (the job's `error_code`) when it
        ends failed / cancelled / expired, TimeoutError after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            status = self.job(job_id)
            if status["status"] == "done":
                return EstimateResult.from_json(status["result"])
            if status["status"] in ("failed", "cancelled", "expired"):
                code = int(status.get("error_code") or 500)
                raise ApiError(f"job {job_id} {status['status']}", code, status.get("error"))
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {status['status']} after {timeout_s:g} s")
            self._sleep(poll_s)

    def cancel_job(self, job_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(
            Call("DELETE", f"/v1/jobs/{job_id}", f"DELETE job {job_id}", True)
        )
        return out

    def overlay_png(self, job_id: str, cam_id: int, coarse: bool = False) -> bytes:
        """PNG bytes of one camera's overlay of a done job (`coarse`: with the coarse pose)."""
        call = Call(
            "GET",
            f"/v1/jobs/{job_id}/views/{cam_id}/overlay.png",
            f"GET overlay of job {job_id} camera {cam_id}",
            True,
            params={"coarse": "true"} if coarse else None,
        )
        resp = self.send(call)
        if resp.status_code >= 400:
            check(resp, call.what)
        return resp.content
