"""The pipeline worker's HTTP calls to the stage services, each capped by the job's deadline.

`detect` = proposals per view (in parallel) then association; `pose` = coarse pose per
instance (in parallel), the coarse gate, then refinement of the instances that pass (in
parallel); `verify` = one verification of every final pose; `track` = one tracking call.
"""

from __future__ import annotations

import contextvars
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

import httpx
from pydantic import BaseModel

from services.common.auth import internal_headers
from services.common.codec import InstancePayload, coarse_from_payload, pose_to_payload
from services.common.http import Endpoint, StageClient, StageError
from services.common.settings import Settings
from services.common.stage_api import (
    ASSOCIATE,
    COARSE,
    GATE,
    PROPOSE,
    REFINE,
    TRACK,
    VERIFY,
    AssociateRequest,
    AssociateResponse,
    CoarseRequest,
    CoarseResponse,
    GateRequest,
    ProposeRequest,
    ProposeResponse,
    RefineRequest,
    RefineResponse,
    TrackRequest,
    TrackResponse,
    VerifyRequest,
    VerifyResponse,
    ViewMasklets,
)
from services.common.tracks import TrackPayload, TrackStart
from services.worker.context import JobRun

T = TypeVar("T")
Q = TypeVar("Q", bound=BaseModel)
R = TypeVar("R", bound=BaseModel)

#: the coarse and refined pose of one instance (a gated one: its `gated_pose`, not refined).
Posed = tuple[CoarseResponse, RefineResponse]


class StageCalls:
    """Clients of the four stage services and the pool their parallel calls run on."""

    def __init__(self, settings: Settings, client: httpx.Client, max_parallel: int = 16) -> None:
        kw: dict[str, Any] = {
            "headers": internal_headers(settings),
            "retry_s": settings.stage_retry_s,
        }
        self.proposals = StageClient("proposals", settings.urls("proposals"), client, **kw)
        self.association = StageClient("association", settings.urls("association"), client, **kw)
        self.coarse = StageClient("coarse_pose", settings.urls("coarse_pose"), client, **kw)
        self.refinement = StageClient("refinement", settings.urls("refinement"), client, **kw)
        self.pool = ThreadPoolExecutor(max_workers=max_parallel, thread_name_prefix="stage-call")

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        """Run on the call pool with the caller's context (the job id in the logs)."""
        return self.pool.submit(contextvars.copy_context().run, fn, *args)

    def detect(self, run: JobRun) -> tuple[list[ProposeResponse], AssociateResponse]:
        """Proposals per view (in parallel), then association."""
        job, opts = run.job, run.job.options
        t0 = time.perf_counter()
        budget = run.left()
        futs = [
            self.submit(
                self.proposals.call,
                PROPOSE,
                ProposeRequest(
                    **run.stage_fields(),
                    cam_id=c,
                    proposer=opts.proposer,
                    descriptor=opts.descriptor,
                    use_depth=opts.use_depth,
                ),
                run.job_id,
                budget,
            )
            for c in job.cam_ids
        ]
        proposed = [f.result() for f in futs]
        run.timings["proposals"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        associate = AssociateRequest(
            **run.stage_fields(),
            descriptor=opts.descriptor,
            use_depth=opts.use_depth,
            views=[ViewMasklets(cam_id=p.cam_id, masklets=p.masklets) for p in proposed],
        )
        assoc = _post(self.association, ASSOCIATE, associate, run)
        run.timings["association"] = time.perf_counter() - t0
        run.timings["proposals_compute"] = sum(p.seconds for p in proposed)
        run.timings["association_compute"] = assoc.seconds
        return proposed, assoc

    def pose(self, run: JobRun, payloads: Sequence[InstancePayload]) -> list[Posed]:
        """Coarse pose per instance (in parallel), the coarse gate (`/v1/gate`, as
        `Estimator.estimate`), then refinement of the instances that pass (in parallel); a
        gated instance gets `toolsight.estimator.gated_pose` (rejected, not refined)."""
        from toolsight.estimator import gated_pose

        t0 = time.perf_counter()
        run.left()
        coarse = [f.result() for f in [self.submit(self._coarse, run, p) for p in payloads]]
        confidences, threshold = [1.0] * len(coarse), 0.0
        if coarse:
            confidences, threshold = self._gate(run, payloads, coarse)
        futs = {
            k: self.submit(self._refine, run, payloads[k], coarse[k])
            for k in range(len(coarse))
            if confidences[k] >= threshold
        }
        posed = []
        for k, c in enumerate(coarse):
            if k in futs:
                posed.append((c, futs[k].result()))
                continue
            pose = gated_pose(
                run.job.cam_ids, coarse_from_payload(c.coarse), confidences[k], threshold
            )
            posed.append((c, RefineResponse(pose=pose_to_payload(pose), seconds=0.0, replica="")))
        run.timings["pose"] = time.perf_counter() - t0
        run.timings["coarse_pose_compute"] = sum(c.seconds for c, _ in posed)
        run.timings["refinement_compute"] = sum(r.seconds for _, r in posed)
        return posed

    def _coarse(self, run: JobRun, p: InstancePayload) -> CoarseResponse:
        req = CoarseRequest(**run.stage_fields(), instance=p, options=run.job.options.pose)
        return _post(self.coarse, COARSE, req, run)

    def _gate(
        self, run: JobRun, payloads: Sequence[InstancePayload], coarse: list[CoarseResponse]
    ) -> tuple[list[float], float]:
        """(confidence per instance, the gate) of the coarse poses."""
        t1 = time.perf_counter()
        req = GateRequest(
            **run.stage_fields(),
            instances=list(payloads),
            coarse=[c.coarse for c in coarse],
            options=run.job.options.pose,
        )
        gate = _post(self.refinement, GATE, req, run)
        if len(gate.confidences) != len(coarse):
            raise _misaligned(GATE.path, f"{len(gate.confidences)} confidences", len(coarse))
        _timed(run, "gate", t1, gate.seconds)
        return gate.confidences, gate.gate

    def _refine(self, run: JobRun, p: InstancePayload, c: CoarseResponse) -> RefineResponse:
        opts = run.job.options.pose
        req = RefineRequest(**run.stage_fields(), instance=p, coarse=c.coarse, options=opts)
        return _post(self.refinement, REFINE, req, run)

    def verify(
        self, run: JobRun, payloads: Sequence[InstancePayload], posed: Sequence[Posed]
    ) -> VerifyResponse:
        """One `/v1/verify` of every posed instance of the full path (each is an occluder of
        the others, as in `Estimator.estimate`)."""
        t0 = time.perf_counter()
        req = VerifyRequest(
            **run.stage_fields(),
            instances=list(payloads),
            poses=[r.pose for _, r in posed],
            options=run.job.options.pose,
        )
        resp = _post(self.refinement, VERIFY, req, run)
        if len(resp.poses) != len(payloads) or len(resp.masks) != len(payloads):
            answered = f"{len(resp.poses)} poses and {len(resp.masks)} mask sets"
            raise _misaligned(VERIFY.path, answered, len(payloads))
        _timed(run, "verification", t0, resp.seconds)
        return resp

    def track(
        self,
        run: JobRun,
        tracks: list[TrackPayload],
        update: bool,
        start: list[TrackStart] | None = None,
    ) -> TrackResponse:
        """`POST /v1/track` on the refinement stage: restore `tracks`, one tracked update
        (`update`), then (re)start a track per `start` entry."""
        req = TrackRequest(
            **run.stage_fields(),
            tracks=tracks,
            update=update,
            start=start or [],
            use_depth=run.job.options.use_depth,
        )
        return _post(self.refinement, TRACK, req, run)

    def close(self) -> None:
        self.pool.shutdown(wait=False)


def _post(stage: StageClient, endpoint: Endpoint[Q, R], body: Q, run: JobRun) -> R:
    """`stage.call` of one stage request of `run`, capped by the job's deadline (`run.left()`,
    which raises `JobAborted` first when the job is cancelled or past it)."""
    return stage.call(endpoint, body, run.job_id, run.left())


def _misaligned(path: str, answered: str, instances: int) -> StageError:
    """The refinement stage's answer to `path` does not align with the request's instances."""
    return StageError("refinement", 502, f"{path} answered {answered} for {instances} instances")


def _timed(run: JobRun, stage: str, t0: float, compute_s: float) -> None:
    """`run.timings`: the stage's wall seconds since `t0`, then its compute seconds."""
    run.timings[stage] = time.perf_counter() - t0
    run.timings[f"{stage}_compute"] = compute_s
