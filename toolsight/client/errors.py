"""Errors of the gateway client: an error answer of the API, or no answer at all."""

from __future__ import annotations

from typing import Any


class ApiError(RuntimeError):
    """The gateway answered with an error status.

    `status` is the HTTP status, `detail` the answer's `detail` (a dict with `field` and
    `message` for the gateway's own errors), `field` / `message` taken from it when present and
    `retry_after_s` the `Retry-After` of a 429/503 (None without one).
    """

    def __init__(
        self, what: str, status: int, detail: Any, retry_after_s: float | None = None
    ) -> None:
        super().__init__(f"{what}: HTTP {status}: {detail}")
        self.status = status
        self.detail = detail
        self.retry_after_s = retry_after_s
        d = detail if isinstance(detail, dict) else {}
        self.field: str | None = d.get("field")
        self.message: str | None = d.get("message")


class InstrumentFailedError(RuntimeError):
    """An instrument's registration ended `failed` (its `error` says why)."""

    def __init__(self, instrument_id: str, name: str, error: str | None) -> None:
        super().__init__(f"instrument {instrument_id} ({name}) failed to register: {error}")
        self.instrument_id = instrument_id
        self.error = error
