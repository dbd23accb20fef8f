"""`Client`: the gateway's `/v1` API from Python, synchronously (httpx). Its methods are the
flows of `toolsight.client.flows` (shared with `AsyncClient`), run here: each call sent with
`httpx.Client`, each pause slept."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

import httpx

from toolsight.client import flows
from toolsight.client.calls import auth_headers, new_idempotency_key
from toolsight.client.flows import Flow, Pause, Steps, blocking
from toolsight.client.results import RawAnswer
from toolsight.client.retry import RetryPolicy

__all__ = ["Client", "RawAnswer", "auth_headers", "new_idempotency_key"]

T = TypeVar("T")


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

    def _run(self, flow: Flow[T]) -> T:
        """`flow` to its value: each call sent (with the retries), each pause slept."""
        steps = Steps(flow, self.retry)
        while (step := steps.next()) is not None:
            if isinstance(step, Pause):
                self._sleep(step.seconds)
                continue
            try:
                steps.answered(self.http.request(step.method, step.path, **step.kwargs()))
            except httpx.TransportError as e:
                steps.failed(e)
        return steps.value

    send = blocking(flows.send)
    # -- instruments ------------------------------------------------------------------------
    register = blocking(flows.register)
    instrument = blocking(flows.instrument)
    instruments = blocking(flows.instruments)
    delete_instrument = blocking(flows.delete_instrument)
    wait_ready = blocking(flows.wait_ready)
    # -- estimate ---------------------------------------------------------------------------
    estimate = blocking(flows.estimate)
    send_estimate = blocking(flows.send_estimate)
    submit = blocking(flows.submit)
    submit_parts = blocking(flows.submit_parts)
    job = blocking(flows.job)
    wait_job = blocking(flows.wait_job)
    cancel_job = blocking(flows.cancel_job)
    overlay_png = blocking(flows.overlay_png)
