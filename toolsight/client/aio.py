"""`AsyncClient`: the twin of `Client` for asyncio (httpx.AsyncClient); the same calls,
retries and idempotency keys, as coroutines."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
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
from toolsight.client.sync import RawAnswer, auth_headers, new_idempotency_key


class AsyncClient:
    """`Client` for asyncio: `async with AsyncClient(url, api_key) as c: await c.estimate(...)`
    (see `Client` for the arguments, the retries and the errors)."""

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        *,
        timeout_s: float = 300.0,
        retry: RetryPolicy | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        self.url = url.rstrip("/")
        self.retry = retry or RetryPolicy()
        self._sleep = sleep
        self.http = httpx.AsyncClient(
            base_url=self.url, timeout=timeout_s, headers=auth_headers(api_key), transport=transport
        )

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def send(self, call: Call) -> httpx.Response:
        """One call with the bounded retries; the last answer (any status)."""
        attempt = 0
        while True:
            try:
                resp = await self.http.request(call.method, call.path, **call.kwargs())
            except httpx.TransportError as e:
                if attempt >= self.retry.max_retries or not retryable_error(e, call.idempotent):
                    raise
                wait = self.retry.wait_s(attempt)
            else:
                retry = call.idempotent and resp.status_code in RETRYABLE_STATUS
                if not retry or attempt >= self.retry.max_retries:
                    return resp
                wait = self.retry.wait_s(attempt, retry_after_s(resp))
            await self._sleep(wait)
            attempt += 1

    async def _json(self, call: Call) -> Any:
        return check(await self.send(call), call.what)

    async def register(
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
        accepted = await self._json(call)
        return await self.instrument(accepted["id"])

    async def instrument(self, instrument_id: str) -> Instrument:
        call = Call(
            "GET", f"/v1/instruments/{instrument_id}", f"GET instrument {instrument_id}", True
        )
        return Instrument.from_json(await self._json(call))

    async def instruments(self, page_size: int = 100) -> list[Instrument]:
        out: list[Instrument] = []
        call: Call | None = Call(
            "GET", "/v1/instruments", "GET /v1/instruments", True, params={"limit": page_size}
        )
        while call is not None:
            resp = await self.send(call)
            out += [Instrument.from_json(d) for d in check(resp, call.what)]
            url = next_url(resp)
            call = Call("GET", url, "GET /v1/instruments", True) if url else None
        return out

    async def delete_instrument(self, instrument_id: str) -> None:
        path = f"/v1/instruments/{instrument_id}"
        await self._json(Call("DELETE", path, f"DELETE instrument {instrument_id}", True))

    async def wait_ready(
        self,
        ids: str | Instrument | Iterable[str | Instrument],
        timeout_s: float = 600.0,
        poll_s: float = 0.5,
    ) -> list[Instrument]:
        items = [ids] if isinstance(ids, (str, Instrument)) else list(ids)
        order = [i.id if isinstance(i, Instrument) else str(i) for i in items]
        done: dict[str, Instrument] = {}
        deadline = time.monotonic() + timeout_s
        while True:
            for iid in [i for i in order if i not in done]:
                info = await self.instrument(iid)
                if info.status == "failed":
                    raise InstrumentFailedError(iid, info.name, info.error)
                if info.status == "ready":
                    done[iid] = info
            pending = [i for i in order if i not in done]
            if not pending:
                return [done[i] for i in order]
            if time.monotonic() > deadline:
                raise TimeoutError(f"instruments not ready after {timeout_s:g} s: {pending}")
            await self._sleep(poll_s)

    async def estimate(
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
        raw = await self.send_estimate(request, parts, idempotency_key=idempotency_key)
        return EstimateResult.from_json(raw.json)

    async def send_estimate(
        self,
        request: Mapping[str, Any],
        parts: Sequence[FilePart],
        *,
        idempotency_key: str | None = None,
    ) -> RawAnswer:
        call = estimate_call(request, parts, idempotency_key or new_idempotency_key(), sync=True)
        t0 = time.perf_counter()
        resp = await self.send(call)
        seconds = time.perf_counter() - t0
        out: dict[str, Any] = check(resp, call.what)
        size = int(resp.request.headers.get("content-length", 0))
        return RawAnswer(out, size, len(resp.content), seconds)

    async def submit(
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
        return await self.submit_parts(request, parts, idempotency_key=idempotency_key)

    async def submit_parts(
        self,
        request: Mapping[str, Any],
        parts: Sequence[FilePart],
        *,
        idempotency_key: str | None = None,
    ) -> Job:
        call = estimate_call(request, parts, idempotency_key or new_idempotency_key(), sync=False)
        d = await self._json(call)
        return Job(str(d["job_id"]), str(d["status"]), str(d["status_url"]))

    async def job(self, job_id: str) -> dict[str, Any]:
        call = Call("GET", f"/v1/jobs/{job_id}", f"GET job {job_id}", True)
        out: dict[str, Any] = await self._json(call)
        return out

    async def wait_job(
        self, job_id: str, timeout_s: float = 300.0, poll_s: float = 0.5
    ) -> EstimateResult:
        deadline = time.monotonic() + timeout_s
        while True:
            status = await self.job(job_id)
            if status["status"] == "done":
                return EstimateResult.from_json(status["result"])
            if status["status"] in ("failed", "cancelled", "expired"):
                code = int(status.get("error_code") or 500)
                raise ApiError(f"job {job_id} {status['status']}", code, status.get("error"))
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {status['status']} after {timeout_s:g} s")
            await self._sleep(poll_s)
