"""The decisions of one tracking step, written once for every caller.

A tracking step (one frame set) is: the tracked update of every track, then the full estimation
(detection or labelled masks + pose pipeline) of the instruments it must serve, then a track
(re)started from each accepted full-estimation pose. Three callers run it: `Tracker.update`
(the fallback, in process), `toolsight.tracking.dataset.track_dataset` (the start from a full
estimation) and the services' worker (services/worker/tracking.py, whose full path runs
through the stage services). This module holds what they decide the same way:

* `full_path_objs`: which instruments go to the full path (the lost ones; with the registered
  ids given, also the registered ones no track follows);
* `restarts_track` / `refusal`: which full-estimation poses (re)start a track, and why not;
* `serve_from_full` / `start_update`: the FULL / LOST update of an instrument the full
  estimation served (pose, status, message, confidence);
* `path_counts`: how many instruments each path served.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol

import numpy as np

from toolsight.data.frameset import FrameSet
from toolsight.pose.types import PoseResult, PoseStatus

__all__ = [
    "Fallback",
    "FullEstimate",
    "TrackPath",
    "TrackUpdate",
    "full_confidence",
    "full_path_objs",
    "path_counts",
    "refusal",
    "restarts_track",
    "serve_from_full",
    "start_update",
]


class TrackPath(str, Enum):
    """Which path produced a track's pose in a frame."""

    TRACKED = "tracked"  # refined from the previous pose against image-segmented masks
    FULL = "full"  # the tracker lost it; the fallback (full estimation) found it again
    LOST = "lost"  # neither: no pose this frame


@dataclass(frozen=True)
class FullEstimate:
    """What a fallback (full estimation) returns for one instrument.

    Attributes:
        pose: the pipeline's result (only `ok` / `not_converged` poses with a finite
            `T_world_from_obj` restart the track).
        masks: cam_id -> (H, W) bool masks the pose came from (teach the colour models), or
            None (the rendered silhouette is used instead).
    """

    pose: PoseResult
    masks: Mapping[int, np.ndarray] | None = None


#: fallback(frameset, obj_ids) -> obj_id -> FullEstimate for the instruments it found.
Fallback = Callable[[FrameSet, Sequence[int]], Mapping[int, FullEstimate]]


@dataclass
class TrackUpdate:
    """One track in one frame set.

    Attributes:
        track_id, obj_id: the track and its instrument.
        path: which path produced the pose (`TrackPath`).
        T_world_from_obj: (4, 4) float64 mm (all nan when `path` is LOST).
        T_cam_from_obj: cam_id -> (4, 4) mm for every view of the frame set (empty when LOST).
        confidence: in [0, 1]; "sparse": the region score mapped from [0.5, 0.9] to [0, 1]
            x the depth agreement; "render": mean mask coverage x matched contour fraction
            (the fallback's pose's score when `path` is FULL; 0 when LOST).
        status: `PoseStatus` (OK for accepted tracked poses; the fallback's own status).
        message: why the tracker let go (empty when tracked).
        coverage, matched_fraction, residual_px, n_views: the tracked refinement's figures
            (nan / 0 when it did not run); "sparse": region score, usable contour lines over
            projected ones, median line offset (px), cameras with usable lines.
        timings_s: stage -> seconds ("predict_render" / "predict", "segment", "refine",
            "update", "fallback", "total": this track's share of the frame).
    """

    track_id: str
    obj_id: int
    path: TrackPath
    T_world_from_obj: np.ndarray
    T_cam_from_obj: dict[int, np.ndarray]
    confidence: float
    status: PoseStatus
    message: str = ""
    coverage: float = float("nan")
    matched_fraction: float = float("nan")
    residual_px: float = float("nan")
    n_views: int = 0
    timings_s: dict[str, float] = field(default_factory=dict)


class PathOf(Protocol):
    """An instrument's update in a step: a `TrackUpdate`, or its services payload (whose
    `path` is the `TrackPath` value)."""

    @property
    def obj_id(self) -> int: ...

    @property
    def path(self) -> str: ...


def full_path_objs(
    updates: Iterable[PathOf], registered: Collection[int] | None = None
) -> list[int]:
    """The obj_ids (sorted) the full path must pose after the tracked update `updates`.

    Without `registered` (`Tracker.update`'s fallback): the instruments of the updates the
    tracker did not keep. With it (the services): every registered instrument no update
    kept, so the lost ones and those no track follows yet.
    """
    if registered is None:
        return sorted({u.obj_id for u in updates if u.path != TrackPath.TRACKED})
    return sorted(set(registered) - {u.obj_id for u in updates if u.path == TrackPath.TRACKED})


def restarts_track(pose: PoseResult) -> bool:
    """Whether a full estimation's pose (re)starts a track: not rejected, with a finite
    `T_world_from_obj`."""
    return pose.status != PoseStatus.REJECTED and bool(np.all(np.isfinite(pose.T_world_from_obj)))


def refusal(found: FullEstimate | None) -> str:
    """Why the full estimation of a lost instrument does not restart its track ("" when it
    does): "not found", or the pose's status and message."""
    if found is None:
        return "not found"
    p = found.pose
    return "" if restarts_track(p) else f"{p.status.value} ({p.message})"


def full_confidence(pose: PoseResult) -> float:
    """The confidence of a full-estimation pose: its final score clipped to [0, 1] (0 when
    not finite)."""
    s = float(pose.final_score)
    return float(np.clip(s, 0.0, 1.0)) if np.isfinite(s) else 0.0


def serve_from_full(
    update: TrackUpdate, pose: PoseResult, T_cam_from_obj: dict[int, np.ndarray]
) -> None:
    """Rewrite `update` as served by the full path at `pose` (a pose that `restarts_track`;
    `T_cam_from_obj`: cam_id -> (4, 4) mm): path FULL, its pose, status and confidence (the
    message and the tracked refinement's figures are kept)."""
    update.path = TrackPath.FULL
    update.T_world_from_obj = np.asarray(pose.T_world_from_obj, dtype=np.float64).copy()
    update.T_cam_from_obj = T_cam_from_obj
    update.status = pose.status
    update.confidence = full_confidence(pose)


def start_update(obj_id: int, pose: PoseResult) -> TrackUpdate:
    """The update of a track started from a full estimation's `pose` (track id `str(obj_id)`):
    FULL at the pose when it `restarts_track`, else LOST; the pose's status and message."""
    update = TrackUpdate(
        str(obj_id), obj_id, TrackPath.LOST, np.full((4, 4), np.nan), {}, 0.0, pose.status,
        pose.message,
    )  # fmt: skip
    if restarts_track(pose):
        serve_from_full(update, pose, dict(pose.T_cam_from_obj))
    return update


def path_counts(paths: Iterable[str]) -> dict[str, int]:
    """How many of `paths` (`TrackPath` values) each path served, every path listed."""
    counts = {p.value: 0 for p in TrackPath}
    for p in paths:
        counts[TrackPath(p).value] += 1
    return counts
