"""The end-to-end entry point: one frame set -> one answer per registered instrument.

`Estimator.estimate` runs detection (or takes given 3D instances), poses the selected
instances (`PosePipeline`), verifies every final pose against the images
(`toolsight.pose.verify`), decides what is reported `ok` (`toolsight.pose.acceptance`) and
renders each verified pose's visible part as its detection mask in every view. `predict`, the
demo and the tracking fallback use it, so that this decision exists once.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from toolsight.config_checks import check_range
from toolsight.data.frameset import FrameSet, View
from toolsight.detection.types import Instance3D
from toolsight.instruments.appearance import is_textured
from toolsight.instruments.instrument import Instrument
from toolsight.pose.acceptance import (
    InstrumentAnswer,
    VerifiedAcceptance,
    accept_poses,
    answers,
    confidence,
)
from toolsight.pose.pipeline import PipelineConfig, PosePipeline
from toolsight.pose.types import CoarseEstimate, PoseResult, PoseStatus
from toolsight.pose.verify import (
    FrameSetObservation,
    PosedInstance,
    PoseEvidence,
    Verification,
    VerificationConfig,
    observe_frameset,
    verify_poses,
)
from toolsight.render.base import Renderer, RenderItem

if TYPE_CHECKING:
    from toolsight.detection.pipeline import DetectionConfig, Detector


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of `Estimator` (frozen; defaults are the measured defaults).

    Attributes:
        pipeline: pose-pipeline settings (selection, coarse pose, refinement).
        verification: image-evidence settings.
        acceptance: the calibrated `ok` rule.
        verify: False reports the pose pipeline's own status (the contour-fit acceptance)
            and skips verification and pose-rendered detections.
        rendered_detections: the detection masks of `ok` poses are their rendered visible
            parts (other `ok` poses occlude); False keeps the proposals' masks.
        coarse_gate: an instance whose coarse pose verifies below this confidence (the same
            rule as the final poses) is rejected without contour refinement (0 = refine
            every instance). Measured on tuning seeds 21, 23, 25 (`gate_confidence` of
            `benchmarks/verify_features.py`): at 0.05, 75 of 216 instances are refined, and
            4 of the 43 answers the final rule gets right are stopped; end to end on seed 21
            (`benchmarks/answers_table.py`) F1 0.84 with the gate vs 0.82 without, 3.4 vs 8.0
            refinements per frame set. Most instances of a frame set are classes that are not
            there, and refinement is the costly part.
    """

    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    acceptance: VerifiedAcceptance = field(default_factory=VerifiedAcceptance)
    verify: bool = True
    rendered_detections: bool = True
    coarse_gate: float = 0.05

    def __post_init__(self) -> None:
        check_range(self, "coarse_gate", lo=0, hi=1, hi_open=True)


@dataclass
class DetectionMask:
    """One 2D detection of a frame set: an instance's mask in one view.

    Attributes:
        cam_id: the view; obj_id: the instrument.
        mask: (H, W) bool on the image grid; score: detection score in [0, 1].
        instance: index into `FrameSetEstimate.instances`.
    """

    cam_id: int
    obj_id: int
    mask: np.ndarray
    score: float
    instance: int


@dataclass
class FrameSetEstimate:
    """What `Estimator.estimate` found in one frame set.

    Attributes:
        answers: one per registered instrument, in obj_id order.
        poses: the posed instances' results (verified status and confidence), aligned with
            `posed`.
        posed: the 3D instances that were posed (`PosePipeline.select`).
        instances: every 3D instance the detection produced (or that was given).
        evidence: the verification figures of each pose (empty without verification).
        detections: 2D detections: rendered masks of `ok` poses, proposals' masks otherwise.
        timings_s: "detection", "pose", "verification", "total".
    """

    answers: list[InstrumentAnswer]
    poses: list[PoseResult]
    posed: list[Instance3D]
    instances: list[Instance3D]
    evidence: list[PoseEvidence] = field(default_factory=list)
    detections: list[DetectionMask] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)

    def ok_poses(self) -> list[PoseResult]:
        """The poses reported `ok`, one per present instrument."""
        return [p for p in self.poses if p.status == PoseStatus.OK]


class Estimator:
    """Frame sets -> answers for a fixed set of registered instruments (one GL context: one
    estimator per thread). `close` ends the detector's worker processes, if any."""

    def __init__(
        self,
        instruments: Sequence[Instrument],
        renderer: Renderer,
        config: EstimatorConfig | None = None,
        *,
        detection: DetectionConfig | None = None,
        cache_dir: str | Path | None = None,
        detect: bool = True,
    ) -> None:
        """`detection`: detection-stage settings (`detect` False: `estimate` needs instances,
        e.g. from GT masks, and no templates are built)."""
        self.config = config or EstimatorConfig()
        self.renderer = renderer
        self.instruments = {ins.obj_id: ins for ins in instruments}
        self.pipeline = PosePipeline(instruments, renderer, self.config.pipeline)
        self.detector: Detector | None = None
        if detect:
            from toolsight.detection.pipeline import DetectionConfig, Detector

            det = detection or DetectionConfig()
            det = replace(det, use_depth=det.use_depth and self.config.pipeline.use_depth)
            self.detector = Detector(instruments, renderer, det, cache_dir=cache_dir)

    def close(self) -> None:
        if self.detector is not None:
            self.detector.close()

    def __enter__(self) -> Estimator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def detect(self, frameset: FrameSet) -> list[Instance3D]:
        """The detection stage alone: 3D instances of `frameset`."""
        if self.detector is None:
            raise ValueError("instances: required when the estimator was built with detect=False")
        return self.detector.detect(frameset).instances

    def estimate(
        self, frameset: FrameSet, instances: Sequence[Instance3D] | None = None
    ) -> FrameSetEstimate:
        """Answers for `frameset`; `instances` replaces the detection stage when given."""
        t0 = time.perf_counter()
        if not self.config.pipeline.use_depth:
            frameset = frameset.without_depth()  # RGB only: neither stage may see depth
        instances = list(self.detect(frameset) if instances is None else instances)
        t1 = time.perf_counter()
        posed = self.pipeline.select(instances)
        coarse = [self.pipeline.coarse_instance(frameset, inst) for inst in posed]
        gate = [1.0] * len(posed)
        # the images' side of the verification, shared by the coarse gate and the final check
        seen = observe_frameset(frameset, self.config.verification) if self.config.verify else None
        if self.config.verify and self.config.coarse_gate > 0:
            gate = coarse_confidence(
                self.renderer, frameset, self.instruments, posed, coarse, self.config, seen
            )
        poses = [
            self.pipeline.refine_instance(frameset, inst, c)
            if g >= self.config.coarse_gate
            else gated_pose(frameset.cam_ids, c, g, self.config.coarse_gate)
            for inst, c, g in zip(posed, coarse, gate, strict=True)
        ]
        t2 = time.perf_counter()
        verified = None
        if self.config.verify:
            verified = verify_answers(
                self.renderer, frameset, self.instruments, posed, poses, self.config, seen
            )
            poses = verified.poses
        t3 = time.perf_counter()
        dets = detection_masks(instances, posed, verified)
        t4 = time.perf_counter()
        return FrameSetEstimate(
            answers=answers(sorted(self.instruments), poses),
            poses=poses,
            posed=posed,
            instances=instances,
            evidence=verified.evidence if verified is not None else [],
            detections=dets,
            timings_s={
                "detection": t1 - t0,
                "pose": t2 - t1,
                "verification": t3 - t2,
                "detections": t4 - t3,
                "total": t4 - t0,
            },
        )


def verify_instance_poses(
    renderer: Renderer,
    frameset: FrameSet,
    instruments: Mapping[int, Instrument],
    poses: Sequence[tuple[Instance3D, np.ndarray]],
    config: EstimatorConfig,
    observation: FrameSetObservation | None = None,
) -> Verification:
    """`verify_poses` of (instance, T_world_from_obj (4, 4) mm) pairs: each instrument's render
    key, the instance's masklets, whether the model is textured (`observation`: see
    `verify_poses`)."""
    items = []
    for inst, T in poses:
        ins = instruments[inst.obj_id]
        items.append(
            PosedInstance(
                ins.render_key,
                T,
                {c: m.mask for c, m in inst.masklets.items()},
                is_textured(ins.render_mesh, ins.mesh_hash),
            )
        )
    return verify_poses(renderer, frameset, items, config.verification, observation)


def coarse_confidence(
    renderer: Renderer,
    frameset: FrameSet,
    instruments: Mapping[int, Instrument],
    posed: Sequence[Instance3D],
    coarse: Sequence[CoarseEstimate],
    config: EstimatorConfig,
    observation: FrameSetObservation | None = None,
) -> list[float]:
    """The verified confidence of each instance's coarse pose (0 without one), for
    `EstimatorConfig.coarse_gate` (`observation`: see `verify_poses`)."""
    finite = [i for i, c in enumerate(coarse) if c.ok]
    out = [0.0] * len(coarse)
    if not finite:
        return out
    ver = verify_instance_poses(
        renderer,
        frameset,
        instruments,
        [(posed[i], coarse[i].T_world_from_obj) for i in finite],
        config,
        observation,
    )
    for k, i in enumerate(finite):
        c = coarse[i]
        stand_in = PoseResult(
            c.obj_id,
            c.T_world_from_obj,
            {},
            c.score,
            c.score,
            c.runner_up_margin,
            {},
            c.n_views,
            PoseStatus.OK,
        )
        out[i] = confidence(stand_in, ver.evidence[k], len(frameset.views), config.acceptance)[0]
    return out


def gated_pose(
    cam_ids: Sequence[int], coarse: CoarseEstimate, conf: float, gate: float
) -> PoseResult:
    """The `rejected` result of an instance the coarse gate stopped (its frame set's cameras
    `cam_ids`): no pose (nan), the coarse pose kept in `T_world_from_obj_coarse`."""
    T = np.full((4, 4), np.nan)
    msg = (
        f"verification at the coarse pose: confidence {conf:.3f} < {gate} (not refined)"
        if coarse.ok
        else coarse.message or "no coarse pose"
    )
    return PoseResult(
        obj_id=coarse.obj_id,
        T_world_from_obj=T,
        T_cam_from_obj={int(c): T.copy() for c in cam_ids},
        coarse_score=float(coarse.score),
        final_score=float("nan"),
        score_margin=float(coarse.runner_up_margin),
        contour_residual_px={},
        n_views=int(coarse.n_views),
        status=PoseStatus.REJECTED,
        message=msg,
        timings_s={"coarse": coarse.seconds, "refine": 0.0, "total": coarse.seconds},
        T_world_from_obj_coarse=coarse.T_world_from_obj.copy() if coarse.ok else None,
        confidence=float(conf),
    )


@dataclass
class VerifiedPoses:
    """What `verify_answers` decided.

    Attributes:
        poses: the poses with verified status, confidence and message (same order as given).
        evidence: their image evidence (n_seeing 0 and nan figures for non-finite poses).
        masks: per pose, cam_id -> its rendered visible mask (H, W) bool on the image grid, for
            `ok` poses (other `ok` poses occlude; views showing under `min_mask_px` pixels are
            left out); empty for the others.
    """

    poses: list[PoseResult]
    evidence: list[PoseEvidence]
    masks: list[dict[int, np.ndarray]]


def verify_answers(
    renderer: Renderer,
    frameset: FrameSet,
    instruments: Mapping[int, Instrument],
    posed: Sequence[Instance3D],
    poses: Sequence[PoseResult],
    config: EstimatorConfig,
    observation: FrameSetObservation | None = None,
) -> VerifiedPoses:
    """Verify `poses` (of the instances `posed`, aligned) against `frameset`, decide which are
    `ok` (`accept_poses`) and render the `ok` ones' visible masks. The renderer must hold each
    instrument's mesh under `toolsight.pose.pipeline` render keys (a `PosePipeline` uploads
    them; `observation`: see `verify_poses`)."""
    if len(posed) != len(poses):
        raise ValueError(f"{len(posed)} instances but {len(poses)} poses")
    finite = [i for i, p in enumerate(poses) if np.all(np.isfinite(p.T_world_from_obj))]
    ver = verify_instance_poses(
        renderer,
        frameset,
        instruments,
        [(posed[i], poses[i].T_world_from_obj) for i in finite],
        config,
        observation,
    )
    accepted = accept_poses(
        [poses[i] for i in finite],
        ver.evidence,
        ver.overlap,
        len(frameset.views),
        config.acceptance,
    )
    out = list(poses)
    nan = float("nan")
    evidence = [PoseEvidence(0, nan, nan, nan, nan, nan, nan)] * len(poses)
    for k, i in enumerate(finite):
        out[i] = accepted[k]
        evidence[i] = ver.evidence[k]
    masks: list[dict[int, np.ndarray]] = [{} for _ in poses]
    ok = [i for i, p in enumerate(out) if p.status == PoseStatus.OK]
    if config.rendered_detections and ok:
        visible = render_visible_masks(
            renderer, frameset, instruments, [out[i] for i in ok], config.pipeline.min_mask_px
        )
        for i, m in zip(ok, visible, strict=True):
            masks[i] = m
    return VerifiedPoses(out, evidence, masks)


def render_visible_masks(
    renderer: Renderer,
    frameset: FrameSet,
    instruments: Mapping[int, Instrument],
    poses: Sequence[PoseResult],
    min_px: int,
) -> list[dict[int, np.ndarray]]:
    """Per pose, cam_id -> its visible rendered mask (H, W) bool on the image grid (views
    showing fewer than `min_px` pixels of it are left out); the poses occlude each other."""
    out: list[dict[int, np.ndarray]] = [{} for _ in poses]
    for view in frameset.views:
        items = [
            RenderItem(
                instruments[p.obj_id].render_key,
                view.camera.T_cam_from_world @ p.T_world_from_obj,
                instance_id=i + 1,
            )
            for i, p in enumerate(poses)
        ]
        ideal = renderer.render(items, view.camera.undistorted(), rgb=False).instance
        labels = _to_image_grid(ideal.astype(np.uint16), view)
        for i in range(len(poses)):
            m = labels == i + 1
            if int(np.count_nonzero(m)) >= min_px:
                out[i][view.cam_id] = m
    return out


def ranked_detection_score(detection_score: float, confidence: float, ok: bool) -> float:
    """Score of a 2D detection (in [0, 1]): 0.5 + 0.5 x detection score x confidence for the
    rendered mask of an `ok` pose (in (0.5, 1]), 0.5 x detection score for any other, so that
    verified detections rank first and the others keep their order. (Lowering a rejected
    pose's proposals by its confidence too cost 0.04 mask AP on tuning seeds 21 and 25: a
    right instrument the verification misses then falls behind other places' proposals.)"""
    if ok:
        return 0.5 + 0.5 * detection_score * (confidence if np.isfinite(confidence) else 1.0)
    return 0.5 * detection_score


def detection_masks(
    instances: Sequence[Instance3D],
    posed: Sequence[Instance3D],
    verified: VerifiedPoses | None,
    max_iou: float = 0.5,
) -> list[DetectionMask]:
    """2D detections of a frame set (scores in [0, 1]).

    The rendered visible masks of `ok` poses come first (`ranked_detection_score`, in
    (0.5, 1]). Every other instance keeps its proposals' masks (in [0, 0.5]), except a mask
    that overlaps a verified mask of its view by IoU > `max_iou`: that object is explained (a
    lower-ranked duplicate would only be a false positive). Without verification (`verified`
    None) the proposals' masks with their detection scores.
    """
    if verified is None:
        return proposal_masks(instances)
    by_id = {id(inst): k for k, inst in enumerate(posed)}
    out: list[DetectionMask] = []
    rest: list[DetectionMask] = []
    for k, inst in enumerate(instances):
        j = by_id.get(id(inst))
        conf = verified.poses[j].confidence if j is not None else float("nan")
        if j is not None and verified.masks[j]:
            out += [
                DetectionMask(
                    c,
                    inst.obj_id,
                    m,
                    ranked_detection_score(inst.detection_score(c), conf, True),
                    k,
                )
                for c, m in verified.masks[j].items()
            ]
            continue
        rest += [
            DetectionMask(
                c,
                inst.obj_id,
                m.mask,
                ranked_detection_score(inst.detection_score(c), conf, False),
                k,
            )
            for c, m in inst.masklets.items()
        ]
    by_view: dict[int, list[np.ndarray]] = {}
    for d in out:
        by_view.setdefault(d.cam_id, []).append(d.mask)
    for d in rest:
        area = int(np.count_nonzero(d.mask))
        explained = False
        for m in by_view.get(d.cam_id, []):
            inter = int(np.count_nonzero(d.mask & m))
            union = area + int(np.count_nonzero(m)) - inter
            if union and inter / union > max_iou:
                explained = True
                break
        if not explained:
            out.append(d)
    return out


def proposal_masks(instances: Sequence[Instance3D]) -> list[DetectionMask]:
    """The detections of `instances` as they are: each masklet with its detection score."""
    return [
        DetectionMask(c, inst.obj_id, m.mask, inst.detection_score(c), k)
        for k, inst in enumerate(instances)
        for c, m in inst.masklets.items()
    ]


_grid_maps: dict[tuple[bytes, bytes, int, int], tuple[np.ndarray, np.ndarray]] = {}


def _to_image_grid(ideal: np.ndarray, view: View) -> np.ndarray:
    """An (H, W) label image on the ideal (undistorted) grid -> the view's image grid."""
    cam = view.camera
    if not cam.has_distortion:
        return ideal
    key = (cam.K.tobytes(), np.asarray(cam.dist).tobytes(), cam.width, cam.height)
    maps = _grid_maps.get(key)
    if maps is None:
        h, w = cam.height, cam.width
        ys, xs = np.mgrid[0:h, 0:w]
        uv = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
        ideal_uv = cam.undistort_points(uv).astype(np.float32)
        maps = (ideal_uv[:, 0].reshape(h, w), ideal_uv[:, 1].reshape(h, w))
        if len(_grid_maps) > 64:  # a few rigs' cameras; never grows without bound
            _grid_maps.clear()
        _grid_maps[key] = maps
    return cv2.remap(ideal, maps[0], maps[1], cv2.INTER_NEAREST, borderValue=0)


__all__ = [
    "DetectionMask",
    "Estimator",
    "EstimatorConfig",
    "FrameSetEstimate",
    "VerifiedPoses",
    "coarse_confidence",
    "detection_masks",
    "gated_pose",
    "proposal_masks",
    "ranked_detection_score",
    "render_visible_masks",
    "verify_answers",
    "verify_instance_poses",
]
