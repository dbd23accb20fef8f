"""HTTP calls from the pipeline worker to the stages: round-robin over a stage's replicas,
failing over to the next replica when one cannot be reached, retrying unreachable stages for
`retry_s` (stage calls are idempotent: pure functions of stored frames), then 503."""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import httpx
from pydantic import BaseModel

Q = TypeVar("Q", bound=BaseModel)
R = TypeVar("R", bound=BaseModel)


@dataclass(frozen=True)
class Endpoint(Generic[Q, R]):
    """One `POST` endpoint of a stage service: its path, the body's model and the answer's
    (the stage app serves it, `StageClient.call` calls it)."""

    path: str
    request: type[Q]
    response: type[R]


class StageError(RuntimeError):
    """A stage answered with an error (`status` is its HTTP status)."""

    def __init__(self, stage: str, status: int, detail: str) -> None:
        super().__init__(f"{stage} failed ({status}): {detail}")
        self.stage = stage
        self.status = status
        self.detail = detail


class StageClient:
    """POSTs pydantic requests to `path` of one stage, spread over its replica URLs."""

    def __init__(
        self,
        stage: str,
        urls: list[str],
        client: httpx.Client,
        *,
        headers: dict[str, str] | None = None,
        retry_s: float = 0.0,
    ) -> None:
        self.stage = stage
        self.urls = urls
        self.client = client
        self.headers = dict(headers or {})
        self.retry_s = float(retry_s)
        self._next = itertools.cycle(range(len(urls)))
        self._lock = threading.Lock()

    def post(
        self,
        path: str,
        body: BaseModel,
        response: type[R],
        job_id: str = "",
        timeout_s: float | None = None,
    ) -> R:
        """POST `body`; `timeout_s` caps the whole call including retries (the job's deadline).

        Raises:
            StageError: the stage answered non-200 (its status), or no replica could be
                reached within the retry window / deadline (503).
        """
        with self._lock:
            first = next(self._next)
        data = body.model_dump_json()
        headers = {"content-type": "application/json", "x-job-id": job_id, **self.headers}
        t0 = time.monotonic()
        budget = self.retry_s if timeout_s is None else min(self.retry_s, timeout_s)
        last: Exception | None = None
        pause = 0.1
        while True:
            for k in range(len(self.urls)):
                url = self.urls[(first + k) % len(self.urls)] + path
                kw: dict[str, Any] = {}
                if timeout_s is not None:
                    left = timeout_s - (time.monotonic() - t0)
                    if left <= 0:
                        raise StageError(self.stage, 504, "the job's deadline passed")
                    kw["timeout"] = httpx.Timeout(
                        min(left, self.client.timeout.read or left),
                        connect=min(left, self.client.timeout.connect or left),
                    )
                try:
                    r = self.client.post(url, content=data, headers=headers, **kw)
                except httpx.TimeoutException as e:
                    if isinstance(e, httpx.ConnectTimeout):
                        last = e
                        continue
                    raise StageError(self.stage, 504, f"{type(e).__name__} at {url}") from e
                except httpx.TransportError as e:  # unreachable replica: try the next one
                    last = e
                    continue
                if r.status_code != 200:
                    detail: Any
                    try:
                        detail = r.json().get("detail", r.text)
                    except ValueError:
                        detail = r.text
                    raise StageError(self.stage, r.status_code, str(detail))
                return response.model_validate_json(r.content)
            if time.monotonic() - t0 + pause > budget:
                break
            time.sleep(pause)
            pause = min(pause * 2, 1.0)
        raise StageError(self.stage, 503, f"no replica reachable ({self.urls}): {last}")

    def call(
        self, endpoint: Endpoint[Q, R], body: Q, job_id: str = "", timeout_s: float | None = None
    ) -> R:
        """`post` of `body` to `endpoint` -> its answer model."""
        return self.post(endpoint.path, body, endpoint.response, job_id, timeout_s)
