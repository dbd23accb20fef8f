"""`EstimateRunner`: one estimate job through the stages, its public result.

Order of calls = the in-process path (`Detector.detect` then `PosePipeline.estimate`), see
`services.worker.full_path`; in tracking mode the tracker first (`services.worker.tracking`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import httpx

from services.common.app import redis_client
from services.common.jobs import EstimateJob
from services.common.provenance import provenance
from services.common.settings import Settings
from services.common.tracks import TrackStore
from services.gateway.schemas import (
    EstimateResult,
    InstanceResult,
    LeftOutInstrument,
    TrackingInfo,
)
from services.rig_worker import rig_update
from services.worker.context import JobAborted, JobRun
from services.worker.full_path import FullPath, run_full_path
from services.worker.results import answers, full_result, tracked_result
from services.worker.stages import StageCalls
from services.worker.tracking import TrackingStep, begin_tracking, finish_tracking

__all__ = ["EstimateRunner", "JobAborted"]


class EstimateRunner:
    """Runs estimate jobs (as built by the gateway) through the stages."""

    def __init__(
        self,
        settings: Settings,
        client: httpx.Client,
        max_parallel: int = 16,
        track_store: TrackStore | None = None,
    ) -> None:
        """`track_store`: where tracking state lives (default: the settings' Redis, on first
        use)."""
        self.settings = settings
        self.stages = StageCalls(settings, client, max_parallel)
        self.track_store = track_store

    def run(self, job: EstimateJob, live: Callable[[], str | None] | None = None) -> EstimateResult:
        """The job's result. `live()` (None = go on, else why not) is asked before every
        stage; every stage call is capped by the job's deadline.

        With a `track_id` (tracking mode): the stored tracks (when they belong to the same
        instruments and cameras) are updated by `/v1/track`; the full path (detection of all
        instruments, then coarse + refinement) runs only for the instruments the tracker lost
        or does not track; their accepted poses (re)start tracks; the new state is stored.

        Raises:
            JobAborted: cancelled or expired. StageError: a stage failed (its status).
        """
        t_start = time.perf_counter()
        queue_wait_s = max(0.0, time.time() - (job.submitted_at or time.time()))
        run = JobRun(job, live)
        step: TrackingStep | None = None
        only: set[int] | None = None  # None: every instrument
        if job.track_id is not None:  # tracking mode: update the stored tracks first
            step = begin_tracking(self.stages, self._tracks(), run)
            only = step.full_objs(job.obj_ids)
        full = run_full_path(self.stages, run, only) if only is None or only else FullPath()
        results = self._full_results(job, full, step)
        tracked: dict[int, InstanceResult] = {}
        tracking: TrackingInfo | None = None
        if step is not None:
            tracked = self._tracked_results(job, step, results)
            tracking = finish_tracking(self.stages, self._tracks(), run, step, full, results)
        obj_of = dict(zip(job.instrument_ids, job.obj_ids, strict=True))
        answered = answers(
            [obj_of[i] for i in job.requested_ids or job.instrument_ids],
            full.poses,
            job.by_obj,
            tracked,
        )
        calibration = None
        if job.rig_id:  # the rig's corrections learn from this frame set
            calibration = rig_update(self.stages.refinement, self.settings.model_store, run, full)
        run.timings["total"] = time.perf_counter() - t_start
        return EstimateResult(
            job_id=job.job_id,
            instances=results,
            answers=answered,
            left_out=[LeftOutInstrument.model_validate(x) for x in job.left_out],
            timings_s=run.timings,
            diagnostics={
                "cam_ids": job.cam_ids,
                "masklets_per_view": {str(p.cam_id): len(p.masklets) for p in full.proposed},
                "instances_found": full.n_instances,
                "instances_posed": len(full.selected),
                "proposals_served_by": {str(p.cam_id): p.replica for p in full.proposed},
                "association_served_by": full.assoc.replica if full.assoc is not None else None,
                "queue_wait_s": queue_wait_s,
            },
            provenance=provenance(self.settings, job),
            tracking=tracking,
            calibration=calibration,
        )

    @staticmethod
    def _full_results(
        job: EstimateJob, full: FullPath, step: TrackingStep | None
    ) -> list[InstanceResult]:
        """The full path's instances' results (why the tracker let go, in tracking mode)."""
        lost_updates = step.lost_updates if step is not None else {}
        results = []
        for k, (inst, p, (c, r), pose) in enumerate(
            zip(full.selected, full.payloads, full.posed, full.poses, strict=True)
        ):
            assert full.verified is not None
            res = full_result(k, inst, p, c, r, full.verified, pose, job.by_obj, job.cam_ids)
            if inst.obj_id in lost_updates:  # why the tracker let go of it
                res.diagnostics["tracker_lost"] = lost_updates[inst.obj_id].message
            results.append(res)
        return results

    @staticmethod
    def _tracked_results(
        job: EstimateJob, step: TrackingStep, results: list[InstanceResult]
    ) -> dict[int, InstanceResult]:
        """Append the result of each instrument the tracker kept; obj_id -> its result."""
        replica = step.response.replica if step.response is not None else ""
        tracked: dict[int, InstanceResult] = {}
        for u in step.tracked:
            results.append(tracked_result(len(results), u, job.by_obj, job.cam_ids, replica))
            tracked[u.obj_id] = results[-1]
        return tracked

    def _tracks(self) -> TrackStore:
        if self.track_store is None:
            s = self.settings
            self.track_store = TrackStore(redis_client(s), s.namespace, s.track_ttl_s)
        return self.track_store

    def close(self) -> None:
        self.stages.close()
