"""Settings of the contour refinement (`toolsight.pose.contour`)."""

from __future__ import annotations

from dataclasses import dataclass

from toolsight.config_checks import check_at_least, check_positive, check_range


@dataclass(frozen=True)
class ContourRefineConfig:
    """Settings of `refine_contour` (defaults follow docs/architecture.md step 6; see the module
    text).

    Attributes:
        iterations: LM iterations in total (accepted and rejected steps).
        rematch_every: re-render and re-match period, iterations.
        inner_rematch: also re-match (re-project the current model points, no render) after
            every accepted step in between ...
        rematch_window: ... searching this many model points either side of the current
            match along the contour.
        occlusion_filter: apply the normal-based occlusion filter.
        occlusion_min_cos: observed-vs-model outward normal agreement needed for a match.
        limb_min_cos: model side: projected surface normal vs rendered silhouette normal.
        limb_min_sin: model side: the limb test applies where |N x ray| exceeds this.
        l1_smoothing_px: scale c of the smoothed L1 loss, pixels.
        max_contour_points: observed contour points per view, spread evenly along the contour.
        max_model_points: rendered contour points per view, spread evenly along the contour.
        match_gate_frac: match gate as a fraction of the object's projected diameter.
        match_gate_min_px: lower bound of the match gate, pixels.
        gate_shrink: after each round a view's match gate becomes this times its median
            contour distance (0 = keep the initial gate) ...
        gate_floor_px: ... but at least this, pixels.
        score_cap_px: residual cap (and the cost of an unmatched point) in the round score.
        convergence_tol_mm: converged when a round moves every bounding-box corner less than
            this (mm), or the centre less than this while turning less than ...
        convergence_tol_deg: ... this (degrees).
        step_tol_frac: an LM step smaller than this fraction of the tolerances ends the
            round early (re-render).
        stall_rounds: stop after this many rounds without a better score.
        crop_margin_px: margin around the projected model bounding box in the render crop.
        crop_align_px: crop sizes are rounded up to a multiple of this (buffer reuse).
        blur_sigma_px: blur for contour normals and sub-pixel positions, pixels.
        mask_outset_px: how far the observed masks' boundaries lie outside the object's
            outline sampled at pixel centres (the renderer's convention), pixels; observed
            contour points are moved inwards by it (calibrate it for a segmenter) ...
        mask_supersample: ... plus the outset of masks that mark a pixel when any of s x s
            subsamples is covered, (s - 1) / (2 s) (|n_x| + |n_y|) for the contour normal n
            (the synthetic ground-truth masks of `toolsight.data.synth` use s = 3).
        depth_weight: weight of the optional depth term (0 = off); only views with depth.
        max_depth_points: depth pairs per view.
        lm_lambda_init: initial Marquardt damping.
        lm_ridge: isotropic ridge, relative to the mean curvature, on lever-arm-scaled
            variables (radians times half the diameter, mm).
    """

    iterations: int = 200
    rematch_every: int = 10
    inner_rematch: bool = True
    rematch_window: int = 6
    occlusion_filter: bool = True
    occlusion_min_cos: float = 0.5
    limb_min_cos: float = 0.0
    limb_min_sin: float = 0.9
    l1_smoothing_px: float = 0.5
    max_contour_points: int = 300
    max_model_points: int = 1200
    match_gate_frac: float = 0.25
    match_gate_min_px: float = 8.0
    gate_shrink: float = 4.0
    gate_floor_px: float = 2.0
    score_cap_px: float = 3.0
    convergence_tol_mm: float = 0.1
    convergence_tol_deg: float = 0.1
    step_tol_frac: float = 0.1
    stall_rounds: int = 3
    crop_margin_px: int = 8
    crop_align_px: int = 16
    blur_sigma_px: float = 1.0
    mask_outset_px: float = 0.0
    mask_supersample: int = 1
    depth_weight: float = 0.0
    max_depth_points: int = 200
    lm_lambda_init: float = 1e-3
    lm_ridge: float = 1e-2

    def __post_init__(self) -> None:
        check_at_least(self, 0, "iterations")
        check_at_least(self, 1, "rematch_every")
        check_positive(self, "l1_smoothing_px", "blur_sigma_px", "score_cap_px", "lm_lambda_init")
        counts = (
            "max_contour_points",
            "max_model_points",
            "max_depth_points",
            "stall_rounds",
            "crop_align_px",
            "rematch_window",
            "mask_supersample",
        )
        check_at_least(self, 1, *counts)
        check_range(self, "occlusion_min_cos", "limb_min_cos", lo=-1, hi=1, hi_open=True)
        check_range(self, "limb_min_sin", lo=0, hi=1, hi_open=True)
        check_positive(self, "match_gate_frac", "match_gate_min_px", "gate_floor_px")
        non_negative = (
            "convergence_tol_mm",
            "convergence_tol_deg",
            "crop_margin_px",
            "depth_weight",
            "lm_ridge",
            "gate_shrink",
        )
        check_at_least(self, 0, *non_negative)
