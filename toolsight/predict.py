"""Dataset-level prediction: every multi-view sample of a BOP dataset -> BOP19 poses (+ COCO
detections). The CLI's `toolsight predict` is a thin wrapper around `predict_dataset`."""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from toolsight.data.bop import BopMultiViewDataset, MultiViewSample
from toolsight.data.frameset import FrameSet
from toolsight.detection.types import Instance3D
from toolsight.estimator import DetectionMask, Estimator, EstimatorConfig, proposal_masks
from toolsight.eval.bop_results import PoseEstimate
from toolsight.eval.coco_results import Detection, bbox_from_mask
from toolsight.instruments.instrument import Instrument
from toolsight.instruments.loading import load_instrument
from toolsight.pose.acceptance import AnswerStatus, InstrumentAnswer
from toolsight.pose.pipeline import PipelineConfig, instances_from_labelled_masks
from toolsight.pose.types import PoseResult, PoseStatus
from toolsight.render.base import Renderer

MASK_SOURCES = ("gt", "pipeline")

if TYPE_CHECKING:
    from toolsight.calibration.check import CalibrationCheckConfig, CameraCheck
    from toolsight.calibration.self_calibration import (
        SelfCalibrationConfig,
        SelfCalibrationResult,
    )
    from toolsight.detection.pipeline import DetectionConfig


def load_dataset_instruments(dataset: BopMultiViewDataset) -> list[Instrument]:
    """The dataset's `models/` as instruments (mm, frames kept as stored: no re-centring, so
    GT poses stay valid), with the symmetries of `models_info.json`."""
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # size plausibility is the registration's concern
        for obj_id, info in sorted(dataset.models_info().items()):
            out.append(
                load_instrument(
                    dataset.model_path(obj_id),
                    units="mm",
                    obj_id=obj_id,
                    name=f"obj_{obj_id:06d}",
                    symmetries_discrete=info.symmetries_discrete,
                    symmetries_continuous=info.symmetries_continuous,
                    center=False,
                )
            )
    return out


@dataclass
class SampleResult:
    """Poses of one multi-view sample, and one answer per registered instrument."""

    sample: MultiViewSample
    poses: list[PoseResult]
    seconds: float
    answers: list[InstrumentAnswer] = field(default_factory=list)
    calibration_check: dict[int, CameraCheck] = field(default_factory=dict)


@dataclass
class PredictionRun:
    """Everything `predict_dataset` produced."""

    estimates: list[PoseEstimate] = field(default_factory=list)
    detections: list[Detection] = field(default_factory=list)
    samples: list[SampleResult] = field(default_factory=list)
    calibrations: dict[int, SelfCalibrationResult] = field(default_factory=dict)

    def answer_counts(self) -> dict[str, int]:
        """How many per-instrument answers of each status the run gave (all samples)."""
        return _counts(AnswerStatus, (a.status for s in self.samples for a in s.answers))

    def status_counts(self) -> dict[str, int]:
        return _counts(PoseStatus, (p.status for s in self.samples for p in s.poses))


def _counts(statuses: Iterable[Enum], seen: Iterable[Enum]) -> dict[str, int]:
    """status value -> how often it is in `seen` (every status of `statuses`, 0 if never)."""
    counts = {s.value: 0 for s in statuses}
    for status in seen:
        counts[status.value] += 1
    return counts


def gt_masks_of_sample(
    dataset: BopMultiViewDataset, sample: MultiViewSample
) -> dict[int, dict[int, np.ndarray]]:
    """GT modal masks (`mask_visib`) of a sample: obj_id -> cam_id -> (H, W) bool."""
    masks: dict[int, dict[int, np.ndarray]] = {}
    for cam_id, (scene_id, im_id) in sorted(sample.images.items()):
        for gt in dataset.gt(scene_id, im_id):
            m = dataset.load_mask(scene_id, im_id, gt.gt_idx, visible=True)
            if m is None:
                raise ValueError(
                    f"--masks gt needs mask_visib/ for scene {scene_id} image {im_id}, "
                    f"gt {gt.gt_idx}"
                )
            if m.any():
                masks.setdefault(gt.obj_id, {})[cam_id] = m
    return masks


def gt_instances(
    dataset: BopMultiViewDataset,
    sample: MultiViewSample,
    frameset: FrameSet,
    diameters: Mapping[int, float],
    min_mask_px: int,
) -> list[Instance3D]:
    """3D instances of the sample's GT modal masks (`gt_masks_of_sample`), the detections of
    the paper's pose protocol; diameters: obj_id -> mm."""
    labelled = gt_masks_of_sample(dataset, sample)
    return instances_from_labelled_masks(frameset, labelled, diameters, min_mask_px=min_mask_px)


def sample_pose_rows(
    sample: MultiViewSample,
    obj_id: int,
    score: float,
    T_cam_from_obj: Mapping[int, np.ndarray],
    seconds: float,
) -> list[PoseEstimate]:
    """One BOP19 row per image of the sample for one pose; T_cam_from_obj: cam_id -> (4, 4)
    float64, mm (the pose in that image's camera)."""
    return [
        PoseEstimate(scene_id, im_id, obj_id, float(score), T_cam_from_obj[cam_id], seconds)
        for cam_id, (scene_id, im_id) in sorted(sample.images.items())
    ]


def poses_to_estimates(
    sample: MultiViewSample, poses: Sequence[PoseResult], seconds: float
) -> list[PoseEstimate]:
    """One BOP19 row per estimated instance per image of the sample (pose in that camera),
    scored by the verified confidence (the final score when the pose was not verified)."""
    rows = []
    for p in poses:
        if p.status == PoseStatus.REJECTED or not np.all(np.isfinite(p.T_world_from_obj)):
            continue
        score = p.confidence if np.isfinite(p.confidence) else p.final_score
        rows += sample_pose_rows(sample, p.obj_id, score, p.T_cam_from_obj, seconds)
    return rows


def masks_to_detections(
    sample: MultiViewSample, masks: Sequence[DetectionMask], seconds: float
) -> list[Detection]:
    """BOP22 detections of `Estimator` masks (rendered for verified poses, the proposals'
    otherwise); the bbox is the mask's (modal) box in BOP convention."""
    out = []
    for d in masks:
        if d.cam_id not in sample.images:
            continue
        scene_id, im_id = sample.images[d.cam_id]
        out.append(
            Detection(
                scene_id, im_id, d.obj_id, float(d.score), bbox_from_mask(d.mask), d.mask, seconds
            )
        )
    return out


def predict_dataset(
    dataset: BopMultiViewDataset,
    renderer: Renderer,
    *,
    cams: Sequence[int] | None = None,
    masks: str = "gt",
    use_depth: bool = True,
    config: PipelineConfig | None = None,
    tol_us: int = 8000,
    min_views: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    limit: int | None = None,
    detection_config: DetectionConfig | None = None,
    cache_dir: str | Path | None = None,
    estimate_poses: bool = True,
    on_sample: Callable[[SampleResult, FrameSet, list[Instance3D]], None] | None = None,
    estimator_config: EstimatorConfig | None = None,
    self_calibrate: bool = False,
    self_calibration: SelfCalibrationConfig | None = None,
    calibrate_only: bool = False,
    calibration_check: CalibrationCheckConfig | None = None,
) -> PredictionRun:
    """Run the pipeline on every multi-view sample of `dataset` for cameras `cams`.

    Args:
        masks: "gt" (GT modal masks as the only detections: the paper's pose protocol) or
            "pipeline" (the detection stage).
        use_depth: False ignores depth (RGB only); datasets without depth are RGB only anyway.
        limit: process at most this many samples (None = all).
        min_views: None = complete multi-view samples only (every camera of `cams`); a
            number = also partial ones with at least that many views
            (`BopMultiViewDataset.multiview_grouping`).
        detection_config: detection-stage settings for masks="pipeline".
        cache_dir: template cache directory (None: templates are rebuilt in memory).
        estimate_poses: False runs detection only (for detection benchmarks).
        on_sample: called after each sample with its result, its frame set and the 3D
            instances (masklets per view) the poses came from, aligned with `result.poses`
            (`PosePipeline.select`; all instances when `estimate_poses` is False), e.g. to
            draw overlays without keeping every frame set in memory.
        estimator_config: verification and acceptance settings (`config` replaces its
            pipeline settings).
        self_calibrate: per recording, first estimate every sample, then correct the
            cameras' extrinsics from the `ok` instruments (`toolsight.calibration`), then
            estimate every sample again in the corrected cameras (poses in the corrected
            camera frames; `PredictionRun.calibrations` per recording). False: unchanged.
        self_calibration: its settings (None = `SelfCalibrationConfig()`).
        calibrate_only: with `self_calibrate`, stop after the calibration (no second pass).
        calibration_check: settings of the per-frame-set calibration check
            (`toolsight.calibration.check`; None = its defaults): every sample gets
            `SampleResult.calibration_check`, and a flagged camera's views are down-weighted
            in a second fusion of the accepted poses.
    """
    if masks not in MASK_SOURCES:
        raise ValueError(f"masks must be one of {MASK_SOURCES}, got {masks!r}")
    use_depth = use_depth and dataset.has_depth()
    detect = masks == "pipeline"
    cfg, instruments, estimator = dataset_estimator(
        dataset, renderer, config, use_depth, estimator_config, detection_config, cache_dir, detect
    )
    diameters = {ins.obj_id: ins.diameter for ins in instruments}
    samples = dataset.multiview_samples(cams, tol_us=tol_us, min_views=min_views)
    if limit is not None:
        samples = samples[:limit]
    run = PredictionRun()
    from toolsight.calibration.check import CalibrationCheckConfig

    check_cfg = calibration_check or CalibrationCheckConfig()

    def given_of(frameset: FrameSet, sample: MultiViewSample) -> list[Instance3D] | None:
        if detect:
            return None
        return gt_instances(dataset, sample, frameset, diameters, cfg.min_mask_px)

    ctx = _Samples(dataset, renderer, estimator, use_depth, given_of)
    try:
        if self_calibrate and estimate_poses:
            run.calibrations = _calibrate_recordings(ctx, samples, instruments, self_calibration)
            if calibrate_only:
                return run
        for i, sample in enumerate(samples):
            result, frameset, used, dets = _predict_sample(
                ctx, sample, run.calibrations, estimate_poses, check_cfg
            )
            run.samples.append(result)
            if on_sample is not None:
                on_sample(run.samples[-1], frameset, used)
            run.estimates.extend(poses_to_estimates(sample, result.poses, result.seconds))
            if detect:
                run.detections.extend(masks_to_detections(sample, dets, result.seconds))
            if progress is not None:
                progress(i + 1, len(samples))
    finally:
        estimator.close()  # the detector's view worker processes, if any
    return run


@dataclass(frozen=True)
class _Samples:
    """What estimating a dataset's samples needs: the dataset, its estimator and renderer,
    whether depth is loaded, and the given instances of a sample (None: detect them)."""

    dataset: BopMultiViewDataset
    renderer: Renderer
    estimator: Estimator
    use_depth: bool
    given_of: Callable[[FrameSet, MultiViewSample], list[Instance3D] | None]


def _predict_sample(
    ctx: _Samples,
    sample: MultiViewSample,
    calibrations: Mapping[int, SelfCalibrationResult],
    estimate_poses: bool,
    check_cfg: CalibrationCheckConfig,
) -> tuple[SampleResult, FrameSet, list[Instance3D], list[DetectionMask]]:
    """Poses (checked) or detections only of one sample, in its recording's corrected
    cameras if it has a calibration: (its timed result, its frame set, the instances the
    poses came from, its detection masks)."""
    estimator, renderer = ctx.estimator, ctx.renderer
    t0 = time.perf_counter()
    frameset: FrameSet = ctx.dataset.load_frameset(sample, depth=ctx.use_depth)
    if sample.recording in calibrations:
        from toolsight.calibration.targets import corrected_frameset

        frameset = corrected_frameset(frameset, calibrations[sample.recording])
    given = ctx.given_of(frameset, sample)
    checks: dict[int, CameraCheck] = {}
    if estimate_poses:
        est = estimator.estimate(frameset, given)
        poses, used, answers, dets = est.poses, est.posed, est.answers, est.detections
        poses, checks = _checked(frameset, poses, used, estimator, renderer, check_cfg)
    else:
        found = given if given is not None else estimator.detect(frameset)
        poses, used, answers = [], list(found), []
        dets = proposal_masks(found)
    seconds = time.perf_counter() - t0
    return SampleResult(sample, poses, seconds, answers, checks), frameset, used, dets


def dataset_estimator(
    dataset: BopMultiViewDataset,
    renderer: Renderer,
    config: PipelineConfig | None,
    use_depth: bool,
    estimator_config: EstimatorConfig | None,
    detection_config: DetectionConfig | None,
    cache_dir: str | Path | None,
    detect: bool,
) -> tuple[PipelineConfig, list[Instrument], Estimator]:
    """The full estimation of a dataset's samples: (pipeline settings with `use_depth`, the
    dataset's instruments (`load_dataset_instruments`), their estimator; detection stage
    settings, with `use_depth`, only when `detect`)."""
    cfg = replace(config or PipelineConfig(), use_depth=use_depth)
    est_cfg = replace(estimator_config or EstimatorConfig(), pipeline=cfg)
    instruments = load_dataset_instruments(dataset)
    det_cfg = None
    if detect:
        from toolsight.detection.pipeline import DetectionConfig

        det_cfg = replace(detection_config or DetectionConfig(), use_depth=use_depth)
    estimator = Estimator(
        instruments, renderer, est_cfg, detection=det_cfg, cache_dir=cache_dir, detect=detect
    )
    return cfg, instruments, estimator


def _checked(
    frameset: FrameSet,
    poses: list[PoseResult],
    posed: Sequence[Instance3D],
    estimator: Estimator,
    renderer: Renderer,
    config: CalibrationCheckConfig,
) -> tuple[list[PoseResult], dict[int, CameraCheck]]:
    """The calibration check of one frame set; poses fused again with a flagged camera's
    views down-weighted (`toolsight.calibration.check`)."""
    from toolsight.calibration.check import check_cameras, flagged_cameras, refuse_with_weights

    checks = check_cameras(poses, frameset.cam_ids, config)
    flagged = flagged_cameras(checks)
    if not flagged:
        return poses, checks
    instruments = estimator.pipeline.instruments
    views = [estimator.pipeline.pose_views(frameset, inst) for inst in posed]
    keys = {i: ins.render_key for i, ins in instruments.items()}
    weights = {c: config.weight for c in flagged}
    contour = estimator.pipeline.config.contour
    return refuse_with_weights(renderer, poses, views, instruments, keys, weights, contour), checks


def _calibrate_recordings(
    ctx: _Samples,
    samples: Sequence[MultiViewSample],
    instruments: Sequence[Instrument],
    config: SelfCalibrationConfig | None,
) -> dict[int, SelfCalibrationResult]:
    """Per recording: estimate its samples in the written cameras, then self-calibrate the
    rig from the `ok` instruments (`toolsight.calibration.self_calibrate`)."""
    from toolsight.calibration.self_calibration import self_calibrate
    from toolsight.calibration.targets import calibration_targets

    dataset, estimator, renderer = ctx.dataset, ctx.estimator, ctx.renderer
    by_id = {ins.obj_id: ins for ins in instruments}
    keys = {ins.obj_id: ins.render_key for ins in instruments}
    out = {}
    for rec in sorted({s.recording for s in samples}):
        targets = []
        cams: set[int] = set()
        for k, sample in enumerate(s for s in samples if s.recording == rec):
            frameset = dataset.load_frameset(sample, depth=ctx.use_depth)
            cams.update(frameset.cam_ids)
            est = estimator.estimate(frameset, ctx.given_of(frameset, sample))
            views = [estimator.pipeline.pose_views(frameset, inst) for inst in est.posed]
            targets += calibration_targets(k, est.poses, views, by_id, keys)
        out[rec] = self_calibrate(renderer, targets, sorted(cams), config)
    return out
