"""Bounded retries: which answers are retried and how long to wait before the next attempt.

429 (queue full) and 503 (no worker, Redis or a stage unavailable) are the gateway's retryable
answers; both carry `Retry-After` (RFC 9110 section 10.2.3: delay-seconds or an HTTP-date),
which is honoured up to `max_wait_s`. Without it the wait grows exponentially from `backoff_s`.
"""

from __future__ import annotations

import email.utils
import time
from dataclasses import dataclass

import httpx

RETRYABLE_STATUS = frozenset({429, 503})


@dataclass(frozen=True)
class RetryPolicy:
    """`max_retries` further attempts after the first (0 = never retry); waits in seconds."""

    max_retries: int = 3
    backoff_s: float = 0.5
    max_wait_s: float = 30.0

    def __post_init__(self) -> None:
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.backoff_s < 0 or self.max_wait_s < 0:
            raise ValueError("backoff_s and max_wait_s must be >= 0")

    def wait_s(self, attempt: int, retry_after_s: float | None = None) -> float:
        """Seconds to wait before attempt `attempt + 1` (`attempt` counts from 0)."""
        wait = retry_after_s if retry_after_s is not None else self.backoff_s * 2.0**attempt
        return min(max(wait, 0.0), self.max_wait_s)


def retry_after_s(resp: httpx.Response, now: float | None = None) -> float | None:
    """The `Retry-After` of an answer in seconds (None when absent or unreadable)."""
    value = resp.headers.get("retry-after")
    if value is None:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(when.timestamp() - (time.time() if now is None else now), 0.0)


def retryable_error(e: httpx.TransportError, idempotent: bool) -> bool:
    """Whether a transport failure may be retried: a request that never reached the server
    always; one that may have reached it only when repeating it is harmless (`idempotent`)."""
    if isinstance(e, (httpx.ConnectError, httpx.ConnectTimeout)):
        return True
    return idempotent and isinstance(
        e, (httpx.ReadError, httpx.WriteError, httpx.RemoteProtocolError, httpx.PoolTimeout)
    )


class Attempts:
    """The retry decisions of one call (sans-I/O): after each failed attempt, the seconds to
    wait before the next one, or None when the call ends there."""

    def __init__(self, policy: RetryPolicy, idempotent: bool) -> None:
        self.policy = policy
        self.idempotent = idempotent
        self.attempt = 0

    def _next(self, wait: float) -> float:
        self.attempt += 1
        return wait

    def after_error(self, e: httpx.TransportError) -> float | None:
        """A lost connection: the wait, or None when the error is to be raised."""
        if self.attempt >= self.policy.max_retries or not retryable_error(e, self.idempotent):
            return None
        return self._next(self.policy.wait_s(self.attempt))

    def after_answer(self, resp: httpx.Response) -> float | None:
        """An answer: the wait before repeating a retryable one, or None to return it."""
        retry = self.idempotent and resp.status_code in RETRYABLE_STATUS
        if not retry or self.attempt >= self.policy.max_retries:
            return None
        return self._next(self.policy.wait_s(self.attempt, retry_after_s(resp)))
