"""`Client`: the gateway's `/v1` API from Python, synchronously (httpx). The requests and the
reading of their answers are in `toolsight.client.calls`, shared with `AsyncClient`."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np

from toolsight.client.calls import (
    Call,
    FrameSetOptions,
    JobWait,
    ReadyWait,
    RegisterOptions,
    accepted_job,
    auth_headers,
    cancel_job_call,
    check,
    delete_instrument_call,
    estimate_call,
    estimate_request,
    instrument_call,
    instruments_call,
    job_call,
    new_idempotency_key,
    next_page_call,
    overlay_call,
    png_content,
    raw_answer,
    register_call,
    registered_id,
)
from toolsight.client.encoding import FilePart
from toolsight.client.results import EstimateResult, Instrument, Job, RawAnswer
from toolsight.client.retry import Attempts, RetryPolicy

if TYPE_CHECKING:
    from typing_extensions import Unpack

__all__ = ["Client", "RawAnswer", "auth_headers", "new_idempotency_key"]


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
        attempts = Attempts(self.retry, call.idempotent)
        while True:
            try:
                resp = self.http.request(call.method, call.path, **call.kwargs())
            except httpx.TransportError as e:
                if (wait := attempts.after_error(e)) is None:
                    raise
            else:
                if (wait := attempts.after_answer(resp)) is None:
                    return resp
            self._sleep(wait)

    def _json(self, call: Call) -> Any:
        return check(self.send(call), call.what)

    # -- instruments ------------------------------------------------------------------------
    def register(
        self, mesh_path: str | Path, name: str, units: str, **options: Unpack[RegisterOptions]
    ) -> Instrument:
        """Register a mesh (OBJ/PLY/STL/GLB/GLTF or a zip) in `units` (mm, cm, m); its
        templates render in the background (`wait_ready`). `options` (`RegisterOptions`):
        `obj_id`, `center` (move the origin to the bounding-box centre; false keeps the CAD
        frame, so poses refer to its origin), `symmetries_discrete` ((4, 4) transforms, mm),
        `symmetries_continuous` (`{axis, offset}`), `mesh_file`, `check_extents`."""
        accepted = self._json(register_call(mesh_path, name, units, **options))
        return self.instrument(registered_id(accepted))

    def instrument(self, instrument_id: str) -> Instrument:
        return Instrument.from_json(self._json(instrument_call(instrument_id)))

    def instruments(self, page_size: int = 100) -> list[Instrument]:
        """Every registered instrument (all pages of `GET /v1/instruments`), by obj_id."""
        out: list[Instrument] = []
        call: Call | None = instruments_call(page_size)
        while call is not None:
            resp = self.send(call)
            out += [Instrument.from_json(d) for d in check(resp, call.what)]
            call = next_page_call(resp)
        return out

    def delete_instrument(self, instrument_id: str) -> None:
        self._json(delete_instrument_call(instrument_id))

    def wait_ready(
        self,
        ids: str | Instrument | Iterable[str | Instrument],
        timeout_s: float = 600.0,
        poll_s: float = 0.5,
    ) -> list[Instrument]:
        """Poll until every instrument is `ready` (in the order given);
        `InstrumentFailedError` when one failed, TimeoutError naming those still pending."""
        wait = ReadyWait(ids, timeout_s)
        while True:
            for iid in wait.pending():
                wait.record(iid, self.instrument(iid))
            if (ready := wait.finished()) is not None:
                return ready
            self._sleep(poll_s)

    # -- estimate ---------------------------------------------------------------------------
    def estimate(
        self,
        images: Mapping[int, np.ndarray],
        *,
        timeout_s: float | None = None,
        idempotency_key: str | None = None,
        **frame_set: Unpack[FrameSetOptions],
    ) -> EstimateResult:
        """Poses of one synchronized frame set (`POST /v1/estimate`).

        `images`: cam_id -> (H, W, 3) uint8 RGB; `frame_set` (`FrameSetOptions`): `depths`
        (cam_id -> (H, W) uint16 in units of the camera's `depth_scale`, or float mm), the
        cameras as `cameras` (cam_id -> `Camera`) or a `rig` file (`toolsight rig import`),
        `instrument_ids`, `options` (the request's `EstimateOptions`: `refine`, `use_depth`,
        `backends`, ...), `timestamps_us`, `track_id` (tracking mode). A 504 (deadline
        passed) raises `ApiError` whose `detail['job_id']` can be given to `wait_job`.
        """
        request, parts = estimate_request(images, timeout_s=timeout_s, **frame_set)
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
        return raw_answer(resp, call.what, time.perf_counter() - t0)

    def submit(
        self,
        images: Mapping[int, np.ndarray],
        *,
        deadline_s: float | None = None,
        idempotency_key: str | None = None,
        **frame_set: Unpack[FrameSetOptions],
    ) -> Job:
        """Queue the same request as `estimate` (`POST /v1/jobs/estimate` -> 202); then
        `wait_job(job.job_id)`."""
        request, parts = estimate_request(images, deadline_s=deadline_s, **frame_set)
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
        return accepted_job(self._json(call))

    def job(self, job_id: str) -> dict[str, Any]:
        """`GET /v1/jobs/{job_id}` -> the `JobStatus` JSON."""
        out: dict[str, Any] = self._json(job_call(job_id))
        return out

    def wait_job(
        self, job_id: str, timeout_s: float = 300.0, poll_s: float = 0.5
    ) -> EstimateResult:
        """Poll a job until `done` -> its result; `ApiError` (the job's `error_code`) when it
        ends failed / cancelled / expired, TimeoutError after `timeout_s`."""
        wait = JobWait(job_id, timeout_s)
        while (result := wait.outcome(self.job(job_id))) is None:
            self._sleep(poll_s)
        return result

    def cancel_job(self, job_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(cancel_job_call(job_id))
        return out

    def overlay_png(self, job_id: str, cam_id: int, coarse: bool = False) -> bytes:
        """PNG bytes of one camera's overlay of a done job (`coarse`: with the coarse pose)."""
        call = overlay_call(job_id, cam_id, coarse)
        return png_content(self.send(call), call.what)
