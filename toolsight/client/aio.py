"""`AsyncClient`: the twin of `Client` for asyncio (httpx.AsyncClient); the same methods, the
flows of `toolsight.client.flows` (the same calls, retries and idempotency keys), awaited."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TypeVar

import httpx

from toolsight.client import flows
from toolsight.client.calls import auth_headers
from toolsight.client.flows import Flow, Pause, Steps, awaitable
from toolsight.client.retry import RetryPolicy

T = TypeVar("T")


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

    async def _run(self, flow: Flow[T]) -> T:
        """`flow` to its value: each call sent (with the retries), each pause awaited."""
        steps = Steps(flow, self.retry)
        while (step := steps.next()) is not None:
            if isinstance(step, Pause):
                await self._sleep(step.seconds)
                continue
            try:
                steps.answered(await self.http.request(step.method, step.path, **step.kwargs()))
            except httpx.TransportError as e:
                steps.failed(e)
        return steps.value

    send = awaitable(flows.send)
    register = awaitable(flows.register)
    instrument = awaitable(flows.instrument)
    instruments = awaitable(flows.instruments)
    delete_instrument = awaitable(flows.delete_instrument)
    wait_ready = awaitable(flows.wait_ready)
    estimate = awaitable(flows.estimate)
    send_estimate = awaitable(flows.send_estimate)
    submit = awaitable(flows.submit)
    submit_parts = awaitable(flows.submit_parts)
    job = awaitable(flows.job)
    wait_job = awaitable(flows.wait_job)
