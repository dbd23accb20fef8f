"""`AsyncClient`: the twin of `Client` for asyncio (httpx.AsyncClient); the same calls,
retries and idempotency keys (all built and read by `toolsight.client.calls`), as
coroutines."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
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
    check,
    delete_instrument_call,
    estimate_call,
    estimate_request,
    instrument_call,
    instruments_call,
    job_call,
    new_idempotency_key,
    next_page_call,
    raw_answer,
    register_call,
    registered_id,
)
from toolsight.client.encoding import FilePart
from toolsight.client.results import EstimateResult, Instrument, Job, RawAnswer
from toolsight.client.retry import Attempts, RetryPolicy

if TYPE_CHECKING:
    from typing_extensions import Unpack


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
        attempts = Attempts(self.retry, call.idempotent)
        while True:
            try:
                resp = await self.http.request(call.method, call.path, **call.kwargs())
            except httpx.TransportError as e:
                if (wait := attempts.after_error(e)) is None:
                    raise
            else:
                if (wait := attempts.after_answer(resp)) is None:
                    return resp
            await self._sleep(wait)

    async def _json(self, call: Call) -> Any:
        return check(await self.send(call), call.what)

    async def register(
        self, mesh_path: str | Path, name: str, units: str, **options: Unpack[RegisterOptions]
    ) -> Instrument:
        accepted = await self._json(register_call(mesh_path, name, units, **options))
        return await self.instrument(registered_id(accepted))

    async def instrument(self, instrument_id: str) -> Instrument:
        return Instrument.from_json(await self._json(instrument_call(instrument_id)))

    async def instruments(self, page_size: int = 100) -> list[Instrument]:
        out: list[Instrument] = []
        call: Call | None = instruments_call(page_size)
        while call is not None:
            resp = await self.send(call)
            out += [Instrument.from_json(d) for d in check(resp, call.what)]
            call = next_page_call(resp)
        return out

    async def delete_instrument(self, instrument_id: str) -> None:
        await self._json(delete_instrument_call(instrument_id))

    async def wait_ready(
        self,
        ids: str | Instrument | Iterable[str | Instrument],
        timeout_s: float = 600.0,
        poll_s: float = 0.5,
    ) -> list[Instrument]:
        wait = ReadyWait(ids, timeout_s)
        while True:
            for iid in wait.pending():
                wait.record(iid, await self.instrument(iid))
            if (ready := wait.finished()) is not None:
                return ready
            await self._sleep(poll_s)

    async def estimate(
        self,
        images: Mapping[int, np.ndarray],
        *,
        timeout_s: float | None = None,
        idempotency_key: str | None = None,
        **frame_set: Unpack[FrameSetOptions],
    ) -> EstimateResult:
        request, parts = estimate_request(images, timeout_s=timeout_s, **frame_set)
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
        return raw_answer(resp, call.what, time.perf_counter() - t0)

    async def submit(
        self,
        images: Mapping[int, np.ndarray],
        *,
        deadline_s: float | None = None,
        idempotency_key: str | None = None,
        **frame_set: Unpack[FrameSetOptions],
    ) -> Job:
        request, parts = estimate_request(images, deadline_s=deadline_s, **frame_set)
        return await self.submit_parts(request, parts, idempotency_key=idempotency_key)

    async def submit_parts(
        self,
        request: Mapping[str, Any],
        parts: Sequence[FilePart],
        *,
        idempotency_key: str | None = None,
    ) -> Job:
        call = estimate_call(request, parts, idempotency_key or new_idempotency_key(), sync=False)
        return accepted_job(await self._json(call))

    async def job(self, job_id: str) -> dict[str, Any]:
        out: dict[str, Any] = await self._json(job_call(job_id))
        return out

    async def wait_job(
        self, job_id: str, timeout_s: float = 300.0, poll_s: float = 0.5
    ) -> EstimateResult:
        wait = JobWait(job_id, timeout_s)
        while (result := wait.outcome(await self.job(job_id))) is None:
            await self._sleep(poll_s)
        return result
