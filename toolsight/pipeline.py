"""The whole method as one call: frame set (+ masklets) + instruments -> pose estimates.

`PosePipeline` runs ARCHITECTURE steps 5-6 (coarse pose, contour refinement) on 3D instances;
`instances_from_labelled_masks` builds those instances from masks whose class is known (the GT
modal masks of the paper's pose protocol), triangulating their centres like step 4.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from toolsight.data.frameset import FrameSet
from toolsight.detection.types import Instance3D, Masklet
from toolsight.geometry.triangulation import closest_points_of_rays
from toolsight.instruments.instrument import Instrument
from toolsight.pose.coarse import CoarsePoseConfig, CoarsePoseEstimator
from toolsight.pose.contour import ContourRefineConfig, refine_contour
from toolsight.pose.types import PoseResult, PoseStatus, PoseView
from toolsight.render.base import Renderer


@dataclass(frozen=True)
class PoseAcceptance:
    """When a refined pose is reported `ok` (else `not_converged` or `rejected`).

    Measured on the tuning split (contour refinement, GT masks): correct poses had mask
    coverage >= 0.98, matched fraction >= 0.78 and median residual <= 0.3 px even when heavily
    occluded (mask IoU as low as 0.35, so IoU is not used); wrong poses had coverage 0.54-0.79.

    Attributes:
        reject_coverage: below this mean mask coverage the pose is `rejected`.
        min_coverage, min_matched_fraction, max_residual_px: all must hold for `ok`.
    """

    reject_coverage: float = 0.6
    min_coverage: float = 0.9
    min_matched_fraction: float = 0.6
    max_residual_px: float = 1.0


@dataclass(frozen=True)
class PipelineConfig:
    """Pose-pipeline settings (frozen; defaults are the project's measured defaults).

    Attributes:
        max_instances_per_class: pose only the best-scored instances of each class (None: all).
        min_instance_score: pose only instances scoring at least this (detection score).
        coarse: coarse-pose settings (backend, hypotheses, iterations).
        contour: contour-refinement settings.
        refine: run the contour refinement after the coarse pose.
        use_depth: use depth where the frame set has it (False = RGB only).
        min_mask_px: masks with fewer pixels are not used as views.
        acceptance: thresholds for the reported status.
    """

    max_instances_per_class: int | None = 1
    min_instance_score: float = 0.0
    coarse: CoarsePoseConfig = field(default_factory=CoarsePoseConfig)
    contour: ContourRefineConfig = field(default_factory=ContourRefineConfig)
    refine: bool = True
    use_depth: bool = True
    min_mask_px: int = 20
    acceptance: PoseAcceptance = field(default_factory=PoseAcceptance)


def _mesh_key(instrument: Instrument) -> str:
    return f"obj{instrument.obj_id}:{instrument.mesh_hash[:16]}"


def triangulate_center(
    masklets: Sequence[Masklet], frameset: FrameSet, diameter: float
) -> tuple[np.ndarray, list[float]]:
    """Centre (3,) mm of one instance from its masklets' bbox-centre rays (ARCHITECTURE step 4):
    the median of the pairwise ray midpoints, with the pairs' miss distances. A single view
    falls back to the median masked depth, or to the distance at which the object's diameter
    would span the mask's bbox diagonal."""
    cams = {v.cam_id: v for v in frameset.views}
    rays = []
    for m in masklets:
        o, d = cams[m.cam_id].camera.rays_world(m.bbox_center[None])
        rays.append((o[0], d[0]))
    if len(rays) >= 2:
        mids, misses = [], []
        for (o1, d1), (o2, d2) in combinations(rays, 2):
            mid, miss = closest_points_of_rays(o1, d1, o2, d2)
            mids.append(mid)
            misses.append(float(miss))
        return np.median(np.stack(mids), axis=0), misses
    m = masklets[0]
    view = cams[m.cam_id]
    o, d = rays[0]
    dist = None
    if view.depth is not None:
        z = view.depth[m.mask]
        z = z[z > 0]
        if z.size:
            dist = float(np.median(z))
    if dist is None:
        _, _, w, h = m.bbox_xywh
        f = float(view.camera.K[0, 0])
        dist = f * 0.8 * diameter / max(float(np.hypot(w, h)), 1.0)
    # the ray through the bbox centre: z along the optical axis -> distance along the ray
    cos = float(d @ view.camera.T_world_from_cam[:3, 2])
    return o + d * dist / max(cos, 1e-3), []


def instances_from_labelled_masks(
    frameset: FrameSet,
    masks: Mapping[int, Mapping[int, np.ndarray]],
    diameters: Mapping[int, float],
    min_mask_px: int = 20,
) -> list[Instance3D]:
    """3D instances from masks of known class: `masks[obj_id][cam_id]` = (H, W) bool.

    Used by the paper's pose protocol (GT modal masks as the only detections); predictions never
    see GT poses. Views whose mask has fewer than `min_mask_px` pixels are skipped.
    """
    out = []
    for obj_id in sorted(masks):
        masklets = [
            Masklet.from_mask(cam_id, m)
            for cam_id, m in sorted(masks[obj_id].items())
            if int(np.count_nonzero(m)) >= min_mask_px
        ]
        if not masklets:
            continue
        center, misses = triangulate_center(masklets, frameset, diameters[obj_id])
        out.append(Instance3D(obj_id, center, 1.0, {m.cam_id: m for m in masklets}, misses))
    return out


class PosePipeline:
    """Coarse pose + contour refinement for 3D instances of registered instruments.

    Holds one renderer (one GL context: use one pipeline per thread) with every instrument's
    render mesh uploaded once.
    """

    def __init__(
        self,
        instruments: Sequence[Instrument],
        renderer: Renderer,
        config: PipelineConfig | None = None,
    ) -> None:
        self.config = config or PipelineConfig()
        self.renderer = renderer
        self.instruments = {ins.obj_id: ins for ins in instruments}
        if len(self.instruments) != len(instruments):
            raise ValueError("instruments: obj_ids must be unique")
        for ins in instruments:
            key = _mesh_key(ins)
            if not renderer.has_mesh(key):
                renderer.add_mesh(key, ins.render_mesh)
        coarse_cfg = self.config.coarse
        if not self.config.use_depth and coarse_cfg.use_depth:
            from dataclasses import replace

            coarse_cfg = replace(coarse_cfg, use_depth=False)
        self._coarse = CoarsePoseEstimator(renderer, coarse_cfg)

    def pose_views(self, frameset: FrameSet, instance: Instance3D) -> list[PoseView]:
        use_depth = self.config.use_depth
        views = []
        for v in frameset.views:
            m = instance.masklets.get(v.cam_id)
            if m is None or int(np.count_nonzero(m.mask)) < self.config.min_mask_px:
                continue
            views.append(
                PoseView(v.cam_id, v.camera, m.mask, v.rgb, v.depth if use_depth else None)
            )
        return views

    def estimate_instance(self, frameset: FrameSet, instance: Instance3D) -> PoseResult:
        """Pose of one instance; the status says whether to trust it."""
        t0 = time.perf_counter()
        ins = self.instruments.get(instance.obj_id)
        if ins is None:
            raise ValueError(f"instance obj_id {instance.obj_id} is not a registered instrument")
        views = self.pose_views(frameset, instance)
        if not views:
            return self._failed(frameset, instance, "no view with a usable mask")
        key = _mesh_key(ins)
        coarse = self._coarse.estimate(key, ins, views, instance.center_world)
        t1 = time.perf_counter()
        T = coarse.T_world_from_obj
        residual: dict[int, float] = {}
        final_score = coarse.score
        status, message = PoseStatus.OK, ""
        acc = self.config.acceptance
        if self.config.refine:
            ref = refine_contour(self.renderer, key, ins.info, views, T, self.config.contour)
            T = ref.T_world_from_obj
            residual = {k: float(v) for k, v in ref.residual_px.items()}
            cov, matched = ref.mean_mask_coverage, ref.matched_fraction
            final_score = cov * matched
            med = ref.median_residual_px
            if cov < acc.reject_coverage:
                status = PoseStatus.REJECTED
                message = f"mean mask coverage {cov:.2f} < {acc.reject_coverage}"
            elif (
                cov < acc.min_coverage
                or matched < acc.min_matched_fraction
                or not (np.isfinite(med) and med <= acc.max_residual_px)
            ):
                status = PoseStatus.NOT_CONVERGED
                message = (
                    f"coverage {cov:.2f} (min {acc.min_coverage}), matched {matched:.2f} "
                    f"(min {acc.min_matched_fraction}), median residual {med:.2f} px "
                    f"(max {acc.max_residual_px}), stop: {ref.stop_reason}"
                )
        t2 = time.perf_counter()
        return PoseResult(
            obj_id=ins.obj_id,
            T_world_from_obj=T,
            T_cam_from_obj={v.cam_id: v.camera.T_cam_from_world @ T for v in frameset.views},
            coarse_score=float(coarse.score),
            final_score=float(final_score),
            score_margin=float(coarse.runner_up_margin),
            contour_residual_px=residual,
            n_views=len(views),
            status=status,
            message=message,
            timings_s={"coarse": t1 - t0, "refine": t2 - t1, "total": t2 - t0},
        )

    def select(self, instances: Sequence[Instance3D]) -> list[Instance3D]:
        """The instances worth a pose: score >= min_instance_score, best per class first, at
        most `max_instances_per_class` each."""
        cfg = self.config
        kept: list[Instance3D] = []
        per_class: dict[int, int] = {}
        for inst in sorted(instances, key=lambda i: -i.score):
            if inst.score < cfg.min_instance_score:
                continue
            n = per_class.get(inst.obj_id, 0)
            if cfg.max_instances_per_class is not None and n >= cfg.max_instances_per_class:
                continue
            per_class[inst.obj_id] = n + 1
            kept.append(inst)
        return kept

    def estimate(self, frameset: FrameSet, instances: Sequence[Instance3D]) -> list[PoseResult]:
        """Poses of the selected instances (`select`)."""
        return [self.estimate_instance(frameset, inst) for inst in self.select(instances)]

    def _failed(self, frameset: FrameSet, instance: Instance3D, why: str) -> PoseResult:
        T = np.full((4, 4), np.nan)
        return PoseResult(
            obj_id=instance.obj_id,
            T_world_from_obj=T,
            T_cam_from_obj={v.cam_id: T.copy() for v in frameset.views},
            coarse_score=float("nan"),
            final_score=float("nan"),
            score_margin=float("nan"),
            contour_residual_px={},
            n_views=0,
            status=PoseStatus.REJECTED,
            message=why,
        )


__all__ = [
    "PipelineConfig",
    "PoseAcceptance",
    "PosePipeline",
    "instances_from_labelled_masks",
    "triangulate_center",
]
