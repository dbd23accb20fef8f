"""Tracking mode: a frame set whose instruments were posed in the previous one is refined from
the prediction instead of detected again. `Tracker` (tracker.py) keeps the tracks; the default
update is the sparse one (sparse_model.py: contour and surface points precomputed per viewpoint
at registration; sparse_tracking.py: correspondence lines and depth points, Gauss-Newton over
all cameras, no rendering in the loop); step.py holds the decisions of one tracking step that
the tracker, dataset.py (which runs it over a BOP sequence) and the services' worker share.
docs/architecture.md."""

from toolsight.tracking.step import (
    FullEstimate,
    TrackPath,
    TrackUpdate,
    full_path_objs,
    path_counts,
    restarts_track,
)
from toolsight.tracking.tracker import Tracker, TrackingConfig, TrackingError, TrackState

__all__ = [
    "FullEstimate",
    "TrackPath",
    "TrackState",
    "TrackUpdate",
    "Tracker",
    "TrackingConfig",
    "TrackingError",
    "full_path_objs",
    "path_counts",
    "restarts_track",
]
