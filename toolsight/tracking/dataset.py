"""Tracking mode over a BOP sequence dataset: `toolsight track` is a thin wrapper around
`track_dataset`.

Per recording, the first multi-view sample is estimated in full (GT modal masks as detections,
`masks="gt"`, the paper's pose protocol; or the detection stage, `masks="pipeline"`) and every
accepted instrument starts a track; every later sample is tracked (`toolsight.tracking`), with
the same full estimation as the fallback for the instruments the tracker loses. Instruments that
first appear after the first sample are not picked up (only lost tracks are re-detected).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from toolsight.data.bop import BopMultiViewDataset, MultiViewSample
from toolsight.data.frameset import FrameSet
from toolsight.estimator import Estimator
from toolsight.eval.bop_results import PoseEstimate
from toolsight.instruments.instrument import Instrument
from toolsight.pose.pipeline import PipelineConfig
from toolsight.predict import MASK_SOURCES, dataset_estimator, gt_instances, sample_pose_rows
from toolsight.render.base import Renderer
from toolsight.tracking import FullEstimate, Tracker, TrackingConfig, TrackPath, TrackUpdate
from toolsight.tracking.sparse_model import SparseModelStore
from toolsight.tracking.step import path_counts

if TYPE_CHECKING:
    from toolsight.detection.pipeline import DetectionConfig

__all__ = ["TrackedSample", "TrackingRun", "track_dataset"]


@dataclass
class TrackedSample:
    """One multi-view sample of a tracking run.

    Attributes:
        sample: the sample.
        updates: one per track (for the first sample of a recording: the full estimation's
            poses, path FULL).
        seconds: wall time of the sample (loading excluded), s.
        cpu_seconds: process CPU time of the sample (all threads, incl. the renderer's), s.
        initial: whether this is the recording's first (fully estimated) sample.
    """

    sample: MultiViewSample
    updates: list[TrackUpdate]
    seconds: float
    cpu_seconds: float
    initial: bool


@dataclass
class TrackingRun:
    """Everything `track_dataset` produced."""

    estimates: list[PoseEstimate] = field(default_factory=list)
    samples: list[TrackedSample] = field(default_factory=list)

    def path_counts(self) -> dict[str, int]:
        """Updates per path (`TrackPath` values) over the non-initial samples."""
        return path_counts(u.path for s in self.samples if not s.initial for u in s.updates)


def updates_to_estimates(
    sample: MultiViewSample, updates: Sequence[TrackUpdate], seconds: float
) -> list[PoseEstimate]:
    """BOP19 rows (one per posed track per image of the sample, pose in that camera; score =
    the update's confidence); LOST updates give none."""
    rows = []
    for u in updates:
        if u.path == TrackPath.LOST or not np.all(np.isfinite(u.T_world_from_obj)):
            continue
        rows += sample_pose_rows(sample, u.obj_id, u.confidence, u.T_cam_from_obj, seconds)
    return rows


def track_dataset(
    dataset: BopMultiViewDataset,
    renderer: Renderer,
    *,
    cams: Sequence[int] | None = None,
    masks: str = "gt",
    use_depth: bool = True,
    config: TrackingConfig | None = None,
    pipeline_config: PipelineConfig | None = None,
    detection_config: DetectionConfig | None = None,
    cache_dir: str | None = None,
    tol_us: int = 8000,
    limit: int | None = None,
    on_sample: Callable[[TrackedSample], None] | None = None,
    min_views: int | None = None,
    models: SparseModelStore | None = None,
) -> TrackingRun:
    """Track the instruments of every recording of `dataset` (see the module docstring).

    Args:
        cams: camera ids to use (default: all).
        masks: "gt" or "pipeline": what the full estimation (first sample, fallback) uses.
        use_depth: False ignores depth (segmentation gate and pipeline).
        config: tracking settings (its `use_depth` is and-ed with `use_depth`).
        pipeline_config: full-estimation settings.
        detection_config, cache_dir: detection stage settings for masks="pipeline".
        limit: at most this many samples per recording (None = all).
        min_views: None = complete multi-view samples only; a number = also partial ones
            with at least that many views (`BopMultiViewDataset.multiview_grouping`).
        on_sample: called after every sample (e.g. to print which path ran).
        models: the sparse viewpoint models (default: one store for the whole run, cached
            under `cache_dir` next to the templates when given).

    Raises:
        ValueError: bad `masks`, or a dataset the full estimation cannot read (named).
    """
    if masks not in MASK_SOURCES:
        raise ValueError(f"masks must be one of {MASK_SOURCES}, got {masks!r}")
    use_depth = use_depth and dataset.has_depth()
    tcfg = config or TrackingConfig()
    tcfg = replace(tcfg, use_depth=tcfg.use_depth and use_depth)
    # the full estimation is the product's: verified answers (`toolsight.estimator`)
    pcfg, instruments, estimator = dataset_estimator(
        dataset, renderer, pipeline_config, use_depth, None, detection_config, cache_dir,
        masks == "pipeline",
    )  # fmt: skip
    if models is None:
        models = SparseModelStore(cache_dir, tcfg.sparse_model)
    current: list[MultiViewSample] = []
    full = _full_estimation(dataset, estimator, masks, instruments, pcfg, current)
    samples = dataset.multiview_samples(cams, tol_us=tol_us, min_views=min_views)
    run = TrackingRun()
    try:
        tracker: Tracker | None = None
        rec, n_in_rec = None, 0
        for sample in samples:
            if sample.recording != rec:
                rec, n_in_rec = sample.recording, 0
                tracker = None
            if limit is not None and n_in_rec >= limit:
                continue
            n_in_rec += 1
            frameset = dataset.load_frameset(sample, depth=use_depth)
            current[:] = [sample]
            t0, c0 = time.perf_counter(), time.process_time()
            if tracker is None or not tracker.track_ids:  # (re)start from a full estimation
                tracker = Tracker(instruments, renderer, tcfg, fallback=full, models=models)
                updates = tracker.start_from(frameset, full(frameset, None))
                initial = True
            else:
                updates, initial = tracker.update(frameset), False
            seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
            ts = TrackedSample(sample, updates, seconds, cpu, initial)
            run.samples.append(ts)
            run.estimates.extend(updates_to_estimates(sample, updates, seconds))
            if on_sample is not None:
                on_sample(ts)
    finally:
        estimator.close()  # the detector's view worker processes, if any
    return run


def _full_estimation(
    dataset: BopMultiViewDataset,
    estimator: Estimator,
    masks: str,
    instruments: Sequence[Instrument],
    pcfg: PipelineConfig,
    current: Sequence[MultiViewSample],
) -> Callable[[FrameSet, Sequence[int] | None], dict[int, FullEstimate]]:
    """The tracker's fallback: the verified full estimation of a frame set (of the sample
    `current[0]`; GT masks unless masks="pipeline"), obj_id -> pose and masks of the
    instruments it accepted (those of `obj_ids` only, unless None)."""
    diameters = {ins.obj_id: ins.diameter for ins in instruments}

    def full(frameset: FrameSet, obj_ids: Sequence[int] | None) -> dict[int, FullEstimate]:
        given = None
        if masks != "pipeline":
            given = gt_instances(dataset, current[0], frameset, diameters, pcfg.min_mask_px)
        est = estimator.estimate(frameset, given)
        out: dict[int, FullEstimate] = {}
        for a in est.answers:
            if a.pose is None or (obj_ids is not None and a.obj_id not in set(obj_ids)):
                continue
            inst = est.posed[a.pose]
            ms: Mapping[int, np.ndarray] = {c: m.mask for c, m in inst.masklets.items()}
            out[a.obj_id] = FullEstimate(est.poses[a.pose], ms)
        return out

    return full
