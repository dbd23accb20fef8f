"""The whole method as one call: frame set (+ masklets) + instruments -> pose estimates.

`PosePipeline` runs docs/architecture.md steps 5-6 (coarse pose, contour refinement) on 3D
instances;
`instances_from_labelled_masks` builds those instances from masks whose class is known (the GT
modal masks of the paper's pose protocol), triangulating their centres like step 4.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from itertools import combinations

import numpy as np

from toolsight.config_checks import check_at_least, check_fraction, check_range
from toolsight.data.frameset import FrameSet
from toolsight.detection.types import Instance3D, Masklet
from toolsight.geometry.triangulation import closest_points_of_rays
from toolsight.instruments.instrument import Instrument
from toolsight.pose.axis_center import model_axis_extent
from toolsight.pose.coarse import CoarsePoseConfig, CoarsePoseEstimator
from toolsight.pose.contour import ContourRefineConfig, ContourRefineResult, refine_contour
from toolsight.pose.residual_error import expected_error_mm
from toolsight.pose.types import CoarseEstimate, PoseResult, PoseStatus, PoseView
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
class CandidateSelection:
    """Which coarse candidates the contour refinement starts from, and which result wins.

    With few views the coarse score cannot always tell a pose from its end-for-end or
    about-axis flip (scores within a few hundredths); the refined silhouettes can: a flipped
    elongated instrument leaves part of the observed masks uncovered. So the best candidate is
    refined first; unless that result is already clean, every other coarse candidate whose
    coarse score is within `score_gap` of the best is refined too, and the result with the
    highest `mask_coverage ** 2 * matched_fraction` wins (the earlier candidate unless another
    is better by more than `tie_eps`).

    Measured on the tuning split (seeds 5-13, 2 views {1, 2}, GT masks, 443 targets): 16
    ADD(-S) >= 0.1 d failures with the best coarse candidate alone, 6 with this selection, at
    1.6 refinements per instance (1.3 with 5 views). Coverage weighs more than the matched
    fraction: occlusion lowers the matched fraction of correct poses too.

    Attributes:
        max_candidates: most coarse candidates refined (1 = only the best).
        score_gap: refine a candidate only when its coarse score is at most this below the
            best's (the classical backend's score scale; 0 = never, inf = always).
        clean_coverage, clean_matched: the best candidate's refinement counts as clean (no
            other is tried) when its mean mask coverage and matched fraction reach these.
        tie_eps: a later candidate must beat the earlier by more than this.
        flip_max_views, flip_min_elongation: an instance seen in at most `flip_max_views`
            views of a thin instrument (model elongation, `toolsight.pose.axis_center.
            model_axis_extent`, at least `flip_min_elongation`) whose best refinement is not
            clean also gets the best coarse candidate turned end for end (180 degrees about
            each of the model's two short principal axes, through its centroid) refined: with
            two views every coarse candidate can be the same end-for-end flip of a
            half-occluded scalpel (0 = never). A flip wins only with a better selection score
            and at least the mask coverage of the result it replaces (in hard mode, flipped
            awls matched more of their contour at lower coverage).
    """

    max_candidates: int = 3
    score_gap: float = 0.08
    clean_coverage: float = 0.995
    clean_matched: float = 0.99
    tie_eps: float = 0.005
    flip_max_views: int = 2
    flip_min_elongation: float = 8.0

    def __post_init__(self) -> None:
        check_at_least(self, 0, "flip_max_views")
        check_at_least(self, 1, "max_candidates")
        check_at_least(self, 0, "score_gap", "tie_eps")

    @staticmethod
    def quality(mask_coverage: float, matched_fraction: float) -> float:
        """Selection score of a refined pose (higher is better)."""
        return float(mask_coverage) ** 2 * float(matched_fraction)


@dataclass(frozen=True)
class PipelineConfig:
    """Pose-pipeline settings (frozen; defaults are the project's measured defaults).

    Attributes:
        max_instances_per_class: pose only the best-scored instances of each class (None: all).
        min_instance_score: pose only instances scoring at least this (detection score).
        min_relative_score: pose only instances scoring at least this fraction of the frame
            set's best instance (0 = all). Without it every registered instrument's best
            instance is posed wherever it lies (mostly on clutter), so the pose stage's cost
            grows with the number registered.
        max_classes_per_place: pose at most this many classes at one place (instances whose
            masks overlap, `same_place`), the best-scored first, counting the classes posed
            there (None: no limit). A place holds one physical object: the classes competing
            for it beyond the first few are answered `rejected` anyway, and a tray's colour
            and size variants all compete for the same place.
            Both chosen on tuning seeds 21 (standard) / 25 (hard), 9 frame sets each,
            `benchmarks/answers_table.py`: F1 of `ok` 0.84 / 0.67 with neither, 0.86 / 0.67
            with 2 classes per place and a floor of 0.5 (1 class: 0.89 / 0.62; 3: 0.84 / 0.67;
            a floor of 0.6 or 0.7: 0.86 / 0.62, a right answer of the hard seed lost).
            Instances posed on a 2-instrument scene with 6 / 12 / 24 registered (seed 1003):
            6 / 11.5 / 22 with neither, 5.5 / 7 / 9 with both.
        place_overlap: two instances are at the same place when, in the views both have,
            the median intersection over the smaller mask is at least this.
        coarse: coarse-pose settings (backend, hypotheses, iterations).
        contour: contour-refinement settings.
        refine: run the contour refinement after the coarse pose.
        use_depth: use depth where the frame set has it (False = RGB only).
        min_mask_px: masks with fewer pixels are not used as views.
        acceptance: thresholds for the reported status.
        candidates: which coarse candidates are refined and which result is kept.
        few_views, few_views_depth_weight: an instance seen in at most `few_views` views
            (with depth) is refined with the contour refinement's depth term at this weight
            (`ContourRefineConfig.depth_weight`; 0 = never). Silhouettes from one or two
            views barely constrain the distance along the viewing rays: on the tuning split
            (2 views, GT masks) instances with a vanishing mask in one view drifted 15-75 mm
            along the other view's ray from a correct coarse pose. With the depth term, 2-view
            recall(0.1 d) rose from 93.4 to 96.7 % on seeds 5, 8, 11, 12 (normal, 331
            targets) and from 95.3 to 97.6 % on seed 7 (hard), but the hard-mode median
            got worse (0.81 -> 1.43 mm, biased metal depth). With more views the silhouettes
            suffice and the term stays off (see `toolsight.pose.contour`).
    """

    max_instances_per_class: int | None = 1
    min_instance_score: float = 0.0
    min_relative_score: float = 0.5
    max_classes_per_place: int | None = 2
    place_overlap: float = 0.5
    coarse: CoarsePoseConfig = field(default_factory=CoarsePoseConfig)
    contour: ContourRefineConfig = field(default_factory=ContourRefineConfig)
    refine: bool = True
    use_depth: bool = True
    min_mask_px: int = 20
    acceptance: PoseAcceptance = field(default_factory=PoseAcceptance)
    candidates: CandidateSelection = field(default_factory=CandidateSelection)
    few_views: int = 2
    few_views_depth_weight: float = 1.0

    def __post_init__(self) -> None:
        check_at_least(self, 0, "few_views")
        check_at_least(self, 1, "max_classes_per_place", allow_none=True)
        check_fraction(self, "min_relative_score")
        check_range(self, "place_overlap", lo=0, hi=1, lo_open=True)
        check_at_least(self, 0, "few_views_depth_weight")


def triangulate_center(
    masklets: Sequence[Masklet], frameset: FrameSet, diameter: float
) -> tuple[np.ndarray, list[float]]:
    """Centre (3,) mm of one instance from its masklets' bbox-centre rays (docs/architecture.md
    step 4): the median of the pairwise ray midpoints, with the pairs' miss distances. A single view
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


def select_instances(instances: Sequence[Instance3D], config: PipelineConfig) -> list[Instance3D]:
    """The instances worth a pose: score >= `config.min_instance_score` and >=
    `config.min_relative_score` x the best instance's, best first, at most
    `config.max_instances_per_class` per class and `config.max_classes_per_place` classes per
    place (counting the classes posed there; needs no renderer, e.g. in a service)."""
    ranked = sorted(instances, key=lambda i: -i.score)
    if not ranked:
        return []
    floor = max(config.min_instance_score, config.min_relative_score * ranked[0].score)
    kept: list[Instance3D] = []
    per_class: dict[int, int] = {}
    places: list[list[Instance3D]] = []  # the posed instances of each place, best first
    limit = config.max_classes_per_place
    for inst in ranked:
        if inst.score < floor:
            break
        n = per_class.get(inst.obj_id, 0)
        if config.max_instances_per_class is not None and n >= config.max_instances_per_class:
            continue
        if limit is not None:
            place = next((p for p in places if same_place(p[0], inst, config.place_overlap)), None)
            if place is None:
                places.append([inst])
            elif len({i.obj_id for i in place} | {inst.obj_id}) > limit:
                continue
            else:
                place.append(inst)
        per_class[inst.obj_id] = n + 1
        kept.append(inst)
    return kept


def same_place(a: Instance3D, b: Instance3D, min_overlap: float) -> bool:
    """Whether `a` and `b` show one object: in the views both have, the median of their
    masks' intersection over the smaller mask is >= `min_overlap` (False without a shared
    view)."""
    shared = sorted(set(a.masklets) & set(b.masklets))
    if not shared:
        return False
    overlaps = [_overlap_of_smaller(a.masklets[c], b.masklets[c]) for c in shared]
    return float(np.median(overlaps)) >= min_overlap


def _overlap_of_smaller(a: Masklet, b: Masklet) -> float:
    """|a & b| / min(|a|, |b|) of two masklets of one view, computed inside their boxes."""
    ax, ay, aw, ah = a.bbox_xywh
    bx, by, bw, bh = b.bbox_xywh
    x0, y0 = max(ax, bx), max(ay, by)
    x1, y1 = min(ax + aw, bx + bw), min(ay + ah, by + bh)
    if x1 <= x0 or y1 <= y0:
        return 0.0
    inter = int(np.count_nonzero(a.mask[y0:y1, x0:x1] & b.mask[y0:y1, x0:x1]))
    if inter == 0:
        return 0.0
    na = int(np.count_nonzero(a.mask[ay : ay + ah, ax : ax + aw]))
    nb = int(np.count_nonzero(b.mask[by : by + bh, bx : bx + bw]))
    return inter / max(min(na, nb), 1)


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
            key = ins.render_key
            if not renderer.has_mesh(key):
                renderer.add_mesh(key, ins.render_mesh)
        self._coarse = CoarsePoseEstimator(
            renderer, self.config.coarse, use_depth=self.config.use_depth
        )
        self._flips: dict[str, list[np.ndarray]] = {}

    def prepare(self) -> None:
        """Build every instrument's coarse-pose caches now (hypotheses; the classical
        backend's distance field, ~0.3-3 s each), e.g. when a service starts; otherwise the
        first instance of each instrument pays for them."""
        for ins in self.instruments.values():
            self._coarse.prepare(ins)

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

    def _instrument_of(self, instance: Instance3D) -> Instrument:
        ins = self.instruments.get(instance.obj_id)
        if ins is None:
            raise ValueError(f"instance obj_id {instance.obj_id} is not a registered instrument")
        return ins

    def coarse_instance(self, frameset: FrameSet, instance: Instance3D) -> CoarseEstimate:
        """Coarse pose of one instance (docs/architecture.md step 5), the input of
        `refine_instance`.

        Returns a `CoarseEstimate` (frozen, arrays and floats only); without a usable view its
        `n_views` is 0, its pose nan and `message` says why.
        """
        t0 = time.perf_counter()
        ins = self._instrument_of(instance)
        views = self.pose_views(frameset, instance)
        if not views:
            nan = float("nan")
            return CoarseEstimate(
                obj_id=ins.obj_id,
                T_world_from_obj=np.full((4, 4), np.nan),
                score=nan,
                runner_up_margin=nan,
                candidates_T_world_from_obj=np.zeros((0, 4, 4)),
                candidate_scores=np.zeros(0),
                cam_ids=np.zeros(0, dtype=np.int64),
                n_views=0,
                seconds=time.perf_counter() - t0,
                message="no view with a usable mask",
            )
        coarse = self._coarse.estimate(ins.render_key, ins, views, instance.center_world)
        return CoarseEstimate(
            obj_id=ins.obj_id,
            T_world_from_obj=coarse.T_world_from_obj,
            score=coarse.score,
            runner_up_margin=coarse.runner_up_margin,
            candidates_T_world_from_obj=coarse.candidates_T_world_from_obj,
            candidate_scores=coarse.candidate_scores,
            cam_ids=np.asarray(coarse.cam_ids, dtype=np.int64),
            n_views=len(coarse.cam_ids),
            seconds=time.perf_counter() - t0,
        )

    def refine_instance(
        self, frameset: FrameSet, instance: Instance3D, coarse: CoarseEstimate
    ) -> PoseResult:
        """Contour refinement (docs/architecture.md step 6) of `coarse` = `coarse_instance(frameset,
        instance)`, and the reported status; with `config.refine` False, the coarse pose."""
        t1 = time.perf_counter()
        ins = self._instrument_of(instance)
        if coarse.obj_id != ins.obj_id:
            raise ValueError(
                f"coarse.obj_id {coarse.obj_id} does not match instance obj_id {ins.obj_id}"
            )
        if not coarse.ok:
            return self._failed(frameset, instance, coarse.message or "no coarse pose")
        views = self.pose_views(frameset, instance)
        if not views:
            return self._failed(frameset, instance, "no view with a usable mask")
        key = ins.render_key
        T = coarse.T_world_from_obj
        residual: dict[int, float] = {}
        final_score = coarse.score
        status, message = PoseStatus.OK, ""
        acc = self.config.acceptance
        chosen, n_refined = 0, 0
        if self.config.refine:
            ref, chosen, n_refined = self._refine_candidates(key, ins, views, coarse)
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
        T_cam = {v.cam_id: v.camera.T_cam_from_world @ T for v in frameset.views}
        return PoseResult(
            obj_id=ins.obj_id,
            T_world_from_obj=T,
            T_cam_from_obj=T_cam,
            coarse_score=float(coarse.score),
            final_score=float(final_score),
            score_margin=float(coarse.runner_up_margin),
            contour_residual_px=residual,
            n_views=len(views),
            status=status,
            message=message,
            candidate=chosen,
            n_refined=n_refined,
            expected_error_mm=expected_error_mm(residual, T_cam, views),
            timings_s={
                "coarse": coarse.seconds,
                "refine": t2 - t1,
                "total": coarse.seconds + (t2 - t1),
            },
            T_world_from_obj_coarse=(
                coarse.candidates_T_world_from_obj[chosen].copy()
                if chosen < len(coarse.candidates_T_world_from_obj)
                else coarse.T_world_from_obj.copy()
            ),
        )

    def _refine_candidates(
        self,
        key: str,
        ins: Instrument,
        views: Sequence[PoseView],
        coarse: CoarseEstimate,
    ) -> tuple[ContourRefineResult, int, int]:
        """(best refinement, index of its coarse candidate, refinements run); see
        `CandidateSelection`."""
        sel = self.config.candidates
        cands = coarse.candidates_T_world_from_obj
        scores = coarse.candidate_scores
        if len(cands) == 0:  # a hand-made estimate without candidates
            cands, scores = coarse.T_world_from_obj[None], np.array([coarse.score])
        cfg = self.config.contour
        if (
            self.config.few_views_depth_weight > 0
            and len(views) <= self.config.few_views
            and any(v.depth is not None for v in views)
        ):
            cfg = replace(cfg, depth_weight=self.config.few_views_depth_weight)

        def run_T(T: np.ndarray) -> ContourRefineResult:
            return refine_contour(self.renderer, key, ins.info, views, T, cfg)

        best = run_T(cands[0])
        best_i, best_q, n = 0, sel.quality(best.mean_mask_coverage, best.matched_fraction), 1
        if best.mean_mask_coverage >= sel.clean_coverage and best.matched_fraction >= (
            sel.clean_matched
        ):
            return best, 0, 1
        for i in range(1, min(sel.max_candidates, len(cands))):
            if not scores[0] - scores[i] <= sel.score_gap:
                continue
            ref = run_T(cands[i])
            n += 1
            q = sel.quality(ref.mean_mask_coverage, ref.matched_fraction)
            if q > best_q + sel.tie_eps:
                best, best_i, best_q = ref, i, q
        if len(views) <= sel.flip_max_views:
            for F in self._end_for_end_flips(ins):
                ref = run_T(cands[0] @ F)
                n += 1
                q = sel.quality(ref.mean_mask_coverage, ref.matched_fraction)
                # a flip must explain the masks at least as fully (the wrong end leaves part
                # of them uncovered), not just match more of its own contour
                if q > best_q + sel.tie_eps and ref.mean_mask_coverage >= best.mean_mask_coverage:
                    best, best_i, best_q = ref, 0, q  # reported as a refinement of candidate 0
        return best, best_i, n

    def _end_for_end_flips(self, ins: Instrument) -> list[np.ndarray]:
        """(4, 4) object-frame turns by 180 degrees about the model's two short principal
        axes through its centroid, for thin instruments (`CandidateSelection`); else []."""
        hit = self._flips.get(ins.mesh_hash)
        if hit is None:
            pts = ins.points(500, np.random.default_rng(0))
            elong = model_axis_extent(pts)[3]
            hit = []
            if elong >= self.config.candidates.flip_min_elongation:
                c = pts.mean(axis=0)
                Q = pts - c
                _, vecs = np.linalg.eigh(Q.T @ Q)
                for b in (vecs[:, 1], vecs[:, 0]):
                    R = 2.0 * np.outer(b, b) - np.eye(3)
                    F = np.eye(4)
                    F[:3, :3] = R
                    F[:3, 3] = c - R @ c
                    hit.append(F)
            self._flips[ins.mesh_hash] = hit
        return hit

    def estimate_instance(self, frameset: FrameSet, instance: Instance3D) -> PoseResult:
        """Pose of one instance = `refine_instance(coarse_instance(...))`; the status says
        whether to trust it."""
        return self.refine_instance(frameset, instance, self.coarse_instance(frameset, instance))

    def select(self, instances: Sequence[Instance3D]) -> list[Instance3D]:
        """The instances worth a pose: score >= min_instance_score, best per class first, at
        most `max_instances_per_class` each (`select_instances` with this pipeline's config)."""
        return select_instances(instances, self.config)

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
    "CandidateSelection",
    "CoarseEstimate",
    "PipelineConfig",
    "PoseAcceptance",
    "PosePipeline",
    "instances_from_labelled_masks",
    "select_instances",
    "triangulate_center",
]
