"""One estimate job while it runs: the job, its deadline / cancellation check and its timings."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypedDict

from services.common.jobs import EstimateJob


class StageFields(TypedDict):
    """The fields of every stage request (`services.common.stage_api.StageRequest`)."""

    job_id: str
    frameset_key: str
    instrument_ids: list[str]


class JobAborted(RuntimeError):
    """The job was cancelled or passed its deadline; `reason` is `cancelled` or `expired`."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class JobRun:
    """A running job. `live()` (None = go on, else why not) is asked before every stage.

    Attributes:
        job: the job.
        live: the queue's check (cancelled / expired), or None.
        timings: stage -> wall seconds (the result's `timings_s`), filled as the stages run.
    """

    job: EstimateJob
    live: Callable[[], str | None] | None = None
    timings: dict[str, float] = field(default_factory=dict)

    def left(self) -> float | None:
        """Seconds to the deadline (None: none); JobAborted when cancelled or past it."""
        deadline = self.job.deadline
        reason = self.live() if self.live is not None else None
        if reason is None and deadline and time.time() >= deadline:
            reason = "expired"
        if reason is not None:
            raise JobAborted(reason)
        return deadline - time.time() if deadline else None

    @property
    def job_id(self) -> str:
        return self.job.job_id

    @property
    def frameset_key(self) -> str:
        return self.job.frameset_key

    @property
    def ids(self) -> list[str]:
        """The instruments to look for (the stages' order)."""
        return self.job.instrument_ids

    def stage_fields(self) -> StageFields:
        """The job's fields of a stage request: `XRequest(**run.stage_fields(), ...)`."""
        return StageFields(
            job_id=self.job_id, frameset_key=self.frameset_key, instrument_ids=self.ids
        )
