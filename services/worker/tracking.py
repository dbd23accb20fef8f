"""Tracking mode of an estimate job (a request `track_id`).

`begin_tracking`: the stored tracks (when they belong to the same instruments and cameras) are
updated by `/v1/track` (no fallback there); the full path then runs only for the instruments
the tracker lost or does not track. `finish_tracking`: the full path's accepted poses
(re)start tracks (a second `/v1/track`), the new state is stored, and the result's
`tracking` block says which path served each instrument.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from services.common.codec import encode_array
from services.common.stage_api import TrackResponse
from services.common.tracks import (
    CamMask,
    TrackPayload,
    TrackStart,
    TrackStateRecord,
    TrackStore,
    TrackUpdatePayload,
    state_matches,
)
from services.gateway.schemas import InstanceResult, TrackingInfo
from services.worker.context import JobRun
from services.worker.full_path import FullPath
from services.worker.results import lost_instruments
from services.worker.stages import StageCalls
from toolsight.tracking import full_path_objs, path_counts, restarts_track


@dataclass
class TrackingStep:
    """The stored state of a track id and the tracker's update of it.

    Attributes:
        track_id: the request's track id.
        state: the stored state, or None (none stored, or it belongs to other instruments or
            cameras: restarted).
        kind: `started` (no state), `restarted` (a state for other instruments / cameras) or
            `continued`.
        message: why it restarted (empty otherwise).
        response: the tracked update (None when no track was stored).
    """

    track_id: str
    state: TrackStateRecord | None
    kind: Literal["continued", "started", "restarted"]
    message: str = ""
    response: TrackResponse | None = None

    @property
    def updates(self) -> list[TrackUpdatePayload]:
        """The tracked update of every stored track (none when no track was stored)."""
        return self.response.updates if self.response is not None else []

    @property
    def tracked(self) -> list[TrackUpdatePayload]:
        """The updates the tracker kept."""
        return [u for u in self.updates if u.path == "tracked"]

    @property
    def lost_updates(self) -> dict[int, TrackUpdatePayload]:
        """obj_id -> the update of a track the tracker let go of."""
        return {u.obj_id: u for u in self.updates if u.path != "tracked"}

    def full_objs(self, obj_ids: list[int]) -> set[int]:
        """The instruments of `obj_ids` the full path must pose: lost or not tracked
        (`toolsight.tracking.full_path_objs` with the registered ids)."""
        return set(full_path_objs(self.updates, registered=obj_ids))

    def tracks_before_starts(self) -> list[TrackPayload]:
        """The tracks after the update (the stored ones when no update ran)."""
        if self.response is not None:
            return self.response.tracks
        return self.state.tracks if self.state is not None else []


def begin_tracking(stages: StageCalls, store: TrackStore, run: JobRun) -> TrackingStep:
    """Load the track id's state and run the tracked update of its tracks."""
    job = run.job
    assert job.track_id is not None
    t0 = time.perf_counter()
    state = store.get(job.track_id)
    run.timings["track_state"] = time.perf_counter() - t0
    why = None if state is None else state_matches(state, run.ids, job.cam_ids, job.cam_sizes)
    step = TrackingStep(job.track_id, state, "started")
    if state is not None and why is not None:
        step = TrackingStep(job.track_id, None, "restarted", why)
    elif state is not None:
        step.kind = "continued"
        if state.tracks:
            t0 = time.perf_counter()
            step.response = stages.track(run, state.tracks, update=True)
            run.timings["track"] = time.perf_counter() - t0
            run.timings["track_compute"] = step.response.seconds
    return step


def track_starts(full: FullPath) -> list[TrackStart]:
    """A track start per full-path pose that restarts a track (`toolsight.tracking.
    restarts_track`, the rule of `Tracker.update`'s fallback and `Tracker.start_from`),
    taught the colours by its instance's masklets."""
    starts: list[TrackStart] = []
    for inst, p, pose in zip(full.selected, full.payloads, full.poses, strict=True):
        if not restarts_track(pose):
            continue
        starts.append(
            TrackStart(
                obj_id=inst.obj_id,
                T_world_from_obj=encode_array(np.asarray(pose.T_world_from_obj, np.float64)),
                masks=[CamMask(cam_id=m.cam_id, mask=m.mask) for m in p.masklets],
            )
        )
    return starts


def finish_tracking(
    stages: StageCalls,
    store: TrackStore,
    run: JobRun,
    step: TrackingStep,
    full: FullPath,
    results: list[InstanceResult],
) -> TrackingInfo:
    """(Re)start tracks from the accepted full-path poses, store the state, summarise."""
    job = run.job
    tracks = step.tracks_before_starts()
    starts = track_starts(full)
    if starts:
        t0 = time.perf_counter()
        started = stages.track(run, tracks, update=False, start=starts)
        run.timings["track_start"] = time.perf_counter() - t0
        run.timings["track_start_compute"] = started.seconds
        tracks = started.tracks
    t0 = time.perf_counter()
    frames = (step.state.frames if step.state is not None else 0) + 1
    store.put(
        step.track_id,
        TrackStateRecord(
            instrument_ids=run.ids,
            cam_ids=job.cam_ids,
            cam_sizes=job.cam_sizes,
            tracks=tracks,
            frames=frames,
        ),
    )
    run.timings["track_state"] = run.timings.get("track_state", 0.0) + time.perf_counter() - t0
    lost = lost_instruments(job.by_obj, results, step.lost_updates)
    return TrackingInfo(
        track_id=step.track_id,
        state=step.kind,
        message=step.message,
        paths=path_counts([r.path for r in results] + ["lost"] * len(lost)),
        lost=lost,
        tracks=len(tracks),
        frames=frames,
    )
