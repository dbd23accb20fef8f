"""Occlusion-aware multi-view contour refinement of one instance (docs/architecture.md step 6).

Per view, at the current pose, the object's silhouette is rendered (mask + depth + normals) in a
full-resolution crop around its projection (all views in one `render_many` pass). Rendered
contour pixels are back-projected with the rendered depth to object-frame model points `X_mask`;
observed contour points come from the masklet boundary. The pose minimises, over all views,

    sum_v sum_{observed x_v} rho( min_m dist(x_v, Pi_v(T, X_m)) )

with a robust (smoothed L1) rho, by Levenberg-Marquardt on a 6-DoF update about the object
centre, re-rendering and re-matching every `rematch_every` iterations (at most; see Schedule).

What is implemented, precisely:

* Contours: `contour_points.mask_contour_samples` on both the observed and the rendered mask (same
  code, so identical masks give identical samples): boundary pixels (all outer and hole
  boundaries, `cv2.findContours`), outward normals from the blurred mask, a sub-pixel position
  on its 0.5 level. Observed points are undistorted (`Camera.undistort_points`), optionally
  moved inwards by the mask convention's outset (`mask_outset_px`, `mask_supersample`), and
  subsampled evenly along the contour; rendering uses the ideal camera. Boundary pixels on the
  image border are dropped on both sides (the image cuts the mask there).
* Occlusion filter (when `occlusion_filter`), the normal test `n_mask . n_proj <= cos -> drop`:
  - observed side (the part that handles occluders): each observed contour point takes its
    nearest projected model contour point (within the gate); it is dropped when the two outward
    normals disagree, `n_obs . n_model <= occlusion_min_cos`: a boundary that an occluder cuts
    into the mask faces another way than the object's own outline nearby. The default is
    cos 60 deg rather than 0: where an occluder crosses a thin instrument the normals are
    perpendicular and a dot product of ~0 has a random sign. The same test stops an edge of a
    thin instrument from being matched to the opposite edge while the pose is still off.
  - model side (limb test): a rendered contour point is dropped when its projected 3D surface
    normal (rendered normals pass) points into the rendered silhouette, `n_mask . n_proj /
    |n_proj| <= limb_min_cos`, but only where the surface is grazing (`|N x ray| > limb_min_sin`).
    On the render of the object alone every contour point is a true outline point; the literal
    test (any normal) dropped 1-9 % of them on the bundled instruments, at creases where the
    smoothed vertex normals face the camera, and toggled them between renders (limit cycles);
    `limb_min_sin=0` restores it.
  Without the filter every rendered point is kept and every observed point keeps its nearest
  projected model point.
* Direction: observed -> model only (the architecture's sum over observed points). Contour-to-
  contour distances penalise a too small and a too large silhouette alike, so there is no
  degenerate shrinking to guard against; the model -> observed direction would pull the hidden
  parts of an occluded outline onto the occluder's edge.
* Match gate: initially `match_gate_frac` of the projected diameter; after each round a view's
  gate shrinks to `gate_shrink` times its median contour distance (at least `gate_floor_px`), so
  occluder edges that happen to run parallel to a hidden part of the outline (which no normal
  test can tell from a pose error) stop pulling once the pose is close.
* Residual: the distance of the observed point to the model contour, linearised at the matched
  point, `n_model . (x_obs - Pi(T, X_m))` in pixels; this is `min_m |x_obs - Pi(T, X_m)|` for a
  densely sampled contour and, unlike point-to-point pairs, does not pin the model tangentially
  between re-matches (point-to-point pairs, the literal per-component L1 of the architecture
  text, measured 2-4x worse).
* Loss: the smoothed L1 (pseudo-Huber) `rho(r) = 2 c^2 (sqrt(1 + (r/c)^2) - 1)` with
  `c = l1_smoothing_px`: L1 beyond c, quadratic inside (a pure L1 has its minimum at a median of
  quantised pixel residuals, i.e. up to half a pixel off). Minimised by our own LM (numpy,
  analytic Jacobians, IRLS weights `1 / sqrt(1 + (r/c)^2)`, Marquardt damping plus a small
  isotropic ridge on lever-arm-scaled variables that keeps unobservable spins of thin or
  symmetric instruments from drifting; a step is accepted only when the robust cost drops).
* Update: `delta = (omega, upsilon)`; `R <- Exp(omega) R`, the object centre (model bbox centre)
  moves by `upsilon`, both in the world frame.
* Schedule: a round is one render + full match (per-view KD-trees), then up to
  `rematch_every` LM iterations; with `inner_rematch` every accepted step re-matches against
  the same render (the current pairs searched `rematch_window` points either way along the
  model contour: no render, no KD-tree), and a step below `step_tol_frac` of the tolerances
  ends the round early. Every round is scored right after its render (mean capped robust
  contour cost per observed point) and the best scored pose is returned. Stops when a round
  moves the pose less than the tolerances ("tolerance"), when `stall_rounds` rounds in a row
  do not improve the best score ("stalled": re-render jitter), or when `iterations` are used
  up ("iterations"); typically 3-4 renders per instance.
* Optional depth term for views with depth (`depth_weight > 0`): rendered surface points of the
  eroded mask interior are paired with the observed depth at the same pixel (projective
  association), point-to-plane distance along the rendered normal, converted to pixel-equivalent
  units (f / z) and scaled by sqrt(depth_weight), same robust loss. Off by default: it gained
  little with clean depth and hurt with the hard mode's biased metal depth. Never required.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from toolsight.instruments.model_info import ModelInfo
from toolsight.pose.contour_config import ContourRefineConfig
from toolsight.pose.contour_solver import (
    Problem,
    Rig,
    Round,
    apply_update,
    is_small,
    robust,
    round_score,
    shrunk_gates,
)
from toolsight.pose.contour_views import (
    ModelView,
    bbox_corners,
    check_views,
    mask_overlap,
    model_view,
    prepare_observed,
    render_all,
)
from toolsight.pose.types import PoseView
from toolsight.render.base import Renderer, RenderOutput

__all__ = [
    "STOP_REASONS",
    "ContourRefineConfig",
    "ContourRefineResult",
    "ContourRender",
    "ContourViewStats",
    "refine_contour",
]

STOP_REASONS = ("tolerance", "stalled", "iterations", "no_points")


@dataclass
class ContourViewStats:
    """Quality figures of one view at the final pose.

    Attributes:
        residual_px: median |contour residual| over matched observed contour points, pixels
            (nan if none matched).
        n_points: observed contour points matched within the final (shrunk) gate.
        n_observed: observed contour points considered (after subsampling).
        n_outliers: observed points matched within the initial gate but beyond the final one.
        n_dropped: observed points with a model point within the initial gate that the
            occlusion filter drops (normals disagree).
        mask_iou: IoU of the rendered and the observed mask (0 when nothing is rendered); the
            observed masklet is modal, so occlusion lowers it even at the right pose.
        mask_coverage: fraction of the observed mask within 1 px of the rendered one (~1 at the
            right pose, occluded or not).
        dropped_uv: (n_dropped, 2) float64 ideal (undistorted) pixels of the dropped points.
    """

    residual_px: float
    n_points: int
    n_observed: int
    n_outliers: int
    n_dropped: int
    mask_iou: float
    mask_coverage: float
    dropped_uv: np.ndarray


@dataclass
class ContourRender:
    """One render round of `refine_contour`: the crop renders of every view at one pose.

    A later `refine_contour` of the same instance in the same cameras (same `cam_ids`, same
    `crop_margin_px` / `crop_align_px`) that starts exactly at `T_world_from_obj` may use it as
    its first round instead of rendering again (`initial_render`); the observed masks may differ.

    Attributes:
        T_world_from_obj: (4, 4) float64 pose the views were rendered at, mm.
        cam_ids: the views' cam_ids, in the order of `rendered`.
        rendered: per view, (render output with mask / depth mm / normals of the crop, crop left,
            crop top) in ideal pixels of the full image, or None (the object was not in view).
        crop_margin_px, crop_align_px: the crop settings the windows were made with.
    """

    T_world_from_obj: np.ndarray
    cam_ids: tuple[int, ...]
    rendered: list[tuple[RenderOutput, int, int] | None]
    crop_margin_px: int
    crop_align_px: int


@dataclass
class ContourRefineResult:
    """Outcome of `refine_contour`.

    Attributes:
        T_world_from_obj: (4, 4) float64 refined pose, mm.
        residual_px: cam_id -> median |contour residual| at the final pose, pixels (nan when the
            view had no matched point).
        n_points: cam_id -> matched observed contour points at the final pose.
        iterations: LM iterations used.
        converged: the pose became stationary ("tolerance" or "stalled"). It says nothing about
            correctness: judge that by `residual_px`, `mean_mask_coverage` and
            `matched_fraction` (`mean_mask_iou` also drops with occlusion).
        stop_reason: one of `STOP_REASONS`.
        views: cam_id -> per-view figures.
        history: per round: (iterations before it, score after its render, matched residuals).
        final_render: the render the final figures come from (at the final pose, or within the
            convergence tolerances of it when `stop_reason` is "tolerance"); see `ContourRender`.
    """

    T_world_from_obj: np.ndarray
    residual_px: dict[int, float]
    n_points: dict[int, int]
    iterations: int
    converged: bool
    stop_reason: str = ""
    views: dict[int, ContourViewStats] = field(default_factory=dict)
    history: list[tuple[int, float, int]] = field(default_factory=list)
    final_render: ContourRender | None = None

    @property
    def median_residual_px(self) -> float:
        """Median over views of `residual_px` (nan when no view matched)."""
        vals = [v for v in self.residual_px.values() if np.isfinite(v)]
        return float(np.median(vals)) if vals else float("nan")

    @property
    def mean_mask_iou(self) -> float:
        """Mean over views of the rendered/observed mask IoU at the final pose."""
        vals = [s.mask_iou for s in self.views.values()]
        return float(np.mean(vals)) if vals else 0.0

    @property
    def mean_mask_coverage(self) -> float:
        """Mean over views of the fraction of the observed mask within 1 px of the render."""
        vals = [s.mask_coverage for s in self.views.values()]
        return float(np.mean(vals)) if vals else 0.0

    @property
    def matched_fraction(self) -> float:
        """Matched over considered observed contour points, all views (0 when none)."""
        n_obs = sum(s.n_observed for s in self.views.values())
        return sum(s.n_points for s in self.views.values()) / n_obs if n_obs else 0.0


_Rendered = list[tuple[RenderOutput, int, int] | None]


@dataclass
class _Best:
    """The best-scored round so far: its score, pose, render round and model views, and the
    pose and renders it was scored on (for `ContourRender`)."""

    score: float
    T: np.ndarray
    rnd: Round
    models: list[ModelView | None]
    T_render: np.ndarray
    rendered: _Rendered


def _lm_step(
    J: np.ndarray, w: np.ndarray, r: np.ndarray, lam: float, inv_scale: np.ndarray, ridge: float
) -> np.ndarray:
    """The (6,) damped Gauss-Newton update of residuals r (R,) with Jacobian J (R, 6) and IRLS
    weights w (R,), solved on lever-arm-scaled variables (Marquardt damping plus ridge)."""
    Js = J * inv_scale
    H = Js.T @ (w[:, None] * Js)
    g = Js.T @ (w * r)
    A = H + lam * np.diag(np.diag(H)) + ridge * np.trace(H) / 6.0 * np.eye(6)
    return -np.linalg.solve(A, g) * inv_scale


def _reusable(
    render: ContourRender | None,
    cam_ids: tuple[int, ...],
    cfg: ContourRefineConfig,
    T0: np.ndarray,
) -> bool:
    """Whether `render` was made at T0 for these cameras and crop settings."""
    return render is not None and (
        render.cam_ids == cam_ids
        and render.crop_margin_px == cfg.crop_margin_px
        and render.crop_align_px == cfg.crop_align_px
        and np.array_equal(render.T_world_from_obj, T0)
    )


class _Refinement:
    """One `refine_contour` call: the fixed inputs (observed views, rig, model box) and its
    steps (render round, LM iterations, final figures)."""

    def __init__(
        self,
        renderer: Renderer,
        mesh_key: str,
        model_info: ModelInfo,
        views: Sequence[PoseView],
        cfg: ContourRefineConfig,
        T0: np.ndarray,
        initial_render: ContourRender | None,
    ) -> None:
        self.renderer, self.mesh_key, self.cfg = renderer, mesh_key, cfg
        self.corners, self.center_obj = bbox_corners(model_info)
        self.diameter = float(model_info.diameter)
        self.observed = [prepare_observed(v, cfg) for v in views]
        self.rig = Rig(self.observed)
        self.n_obs = int(self.rig.uv.shape[0])
        # LM variables scaled to mm of motion at the lever arm, so the ridge is isotropic
        self.inv_scale = np.array([2.0 / self.diameter] * 3 + [1.0] * 3)
        self.cam_ids = tuple(ov.cam_id for ov in self.observed)
        reusable = _reusable(initial_render, self.cam_ids, cfg, T0)
        self.reuse = initial_render if reusable else None

    def render_round(self, T_at: np.ndarray) -> tuple[Round, list[ModelView | None], _Rendered]:
        """Render (or take the reusable initial render) at T_at and extract the model views."""
        if self.reuse is not None:
            rendered, self.reuse = self.reuse.rendered, None
        else:
            rendered = render_all(
                self.renderer, self.mesh_key, self.observed, T_at, self.corners, self.cfg
            )
        mvs = [
            model_view(rd, ov, T_at, self.diameter, self.cfg)
            for rd, ov in zip(rendered, self.observed, strict=True)
        ]
        return Round(self.rig, mvs, self.cfg), mvs, rendered

    def run(
        self, T0: np.ndarray
    ) -> tuple[_Best, np.ndarray, int, str, list[tuple[int, float, int]]]:
        """Rounds until a stop: (best round, last gates, iterations, stop reason, history)."""
        cfg = self.cfg
        T = T0.copy()
        it = 0
        lam = cfg.lm_lambda_init
        history: list[tuple[int, float, int]] = []
        best: _Best | None = None
        stall = 0
        stop = ""
        gates = np.full(len(self.observed), np.inf)
        while True:
            rnd, models, rendered = self.render_round(T)
            obs_idx, mod_idx, _ = rnd.match_full(T, gates)
            problem = Problem(rnd, obs_idx, mod_idx, self.center_obj)
            r, J = problem(T)
            if r.size < 6:
                stop = "no_points"
                if best is None:
                    best = _Best(float("inf"), T.copy(), rnd, models, T.copy(), rendered)
                break
            score = round_score(self.n_obs, problem.contour_distance(r), cfg)
            history.append((it, score, int(r.size)))
            if best is None or score < best.score * (1.0 - 1e-4):
                best = _Best(score, T.copy(), rnd, models, T.copy(), rendered)
                stall = 0
            else:
                stall += 1
                if stall >= cfg.stall_rounds:
                    stop = "stalled"
                    break
            if it >= cfg.iterations:
                stop = "iterations"
                break
            T_start = T.copy()
            n_iter = min(cfg.rematch_every, cfg.iterations - it)
            T, problem, r, lam, used = self.lm_iterations(
                rnd, problem, T, r, J, lam, n_iter, obs_idx, mod_idx, gates
            )
            it += used
            if cfg.gate_shrink > 0 and problem.n_contour:
                gates = shrunk_gates(
                    problem.contour_distance(r), problem.view, len(self.observed), cfg
                )
            if is_small(T_start, T, self.corners, self.center_obj, cfg):
                stop = "tolerance"
                assert best is not None
                if np.array_equal(best.T, T_start):
                    # the renders of this round are within the tolerance of T
                    best.T = T.copy()
                break
        assert best is not None
        return best, gates, it, stop, history

    def lm_iterations(
        self,
        rnd: Round,
        problem: Problem,
        T: np.ndarray,
        r: np.ndarray,
        J: np.ndarray,
        lam: float,
        n_iter: int,
        obs_idx: np.ndarray,
        mod_idx: np.ndarray,
        gates: np.ndarray,
    ) -> tuple[np.ndarray, Problem, np.ndarray, float, int]:
        """Up to `n_iter` LM iterations against one render, from T with residuals r and
        Jacobian J of `problem`: (pose, last problem, its residuals, damping, iterations)."""
        cfg = self.cfg
        cost, w = robust(r, cfg, problem.row_weights)
        used = 0
        for _ in range(n_iter):
            delta = _lm_step(J, w, r, lam, self.inv_scale, cfg.lm_ridge)
            T_new = apply_update(T, self.center_obj, delta)
            # with `inner_rematch` an accepted step is re-matched and its Jacobian taken with
            # the new pairs: the trial step's cost needs the residuals alone
            J_new: np.ndarray | None = None
            if cfg.inner_rematch:
                r_new = problem.residuals(T_new)
            else:
                r_new, J_new = problem(T_new)
            cost_new, w_new = robust(r_new, cfg, problem.row_weights)
            used += 1
            if cost_new < cost:
                small = is_small(T, T_new, self.corners, self.center_obj, cfg, cfg.step_tol_frac)
                T, r, cost, w = T_new, r_new, cost_new, w_new
                lam = max(lam / 3.0, 1e-9)
                if small:
                    break
                if J_new is not None:
                    J = J_new
                    continue
                obs_idx, mod_idx = rnd.match_local(T, obs_idx, mod_idx, gates, cfg.rematch_window)
                problem = Problem(rnd, obs_idx, mod_idx, self.center_obj)
                r, J = problem(T)
                if r.size < 6:
                    break
                cost, w = robust(r, cfg, problem.row_weights)
            else:
                lam = min(lam * 4.0, 1e9)
                if lam >= 1e9:
                    break
        return T, problem, r, lam, used

    def view_stats(self, best: _Best, gates: np.ndarray) -> dict[int, ContourViewStats]:
        """Per-view figures at the best pose."""
        # diagnostics with the initial gates: the normal test classifies every observed point
        # that has a model point near it; matches beyond the final (shrunk) gate are outliers
        T_final, rnd, rig = best.T, best.rnd, self.rig
        obs_idx, mod_idx, dropped = rnd.match_full(T_final, np.full(len(self.observed), np.inf))
        final = Problem(rnd, obs_idx, mod_idx, self.center_obj, with_depth=False)
        dist = final.contour_distance(final.residuals(T_final))
        inlier = dist <= np.minimum(gates, rnd.gate0)[final.view]
        stats: dict[int, ContourViewStats] = {}
        for i, (ov, mv) in enumerate(zip(self.observed, best.models, strict=True)):
            d = dist[(final.view == i) & inlier]
            drop_i = dropped[rig.view[dropped] == i]
            iou, cover = mask_overlap(ov, mv) if mv is not None else (0.0, 0.0)
            stats[ov.cam_id] = ContourViewStats(
                residual_px=float(np.median(d)) if d.size else float("nan"),
                n_points=int(d.size),
                n_observed=int(ov.uv.shape[0]),
                n_outliers=int(np.sum((final.view == i) & ~inlier)),
                n_dropped=int(drop_i.size),
                mask_iou=iou,
                mask_coverage=cover,
                dropped_uv=rig.uv[drop_i].copy(),
            )
        return stats


def refine_contour(
    renderer: Renderer,
    mesh_key: str,
    model_info: ModelInfo,
    views: Sequence[PoseView],
    T_world_from_obj_init: np.ndarray,
    config: ContourRefineConfig | None = None,
    initial_render: ContourRender | None = None,
) -> ContourRefineResult:
    """Refine one instance's pose against its masklets in all views (docs/architecture.md step 6).

    Args:
        renderer: a renderer with the instance's render mesh registered under `mesh_key` (one
            renderer per thread; it is neither created nor released here). If it has
            `render_many` (the moderngl backend), all views are drawn in one pass.
        mesh_key: key of the mesh in `renderer` (object frame, mm).
        model_info: the instrument's models_info (`Instrument.info`): its bounding box bounds
            the render crops, its diameter scales the match gate and the LM lever arm.
        views: the instance's views: camera, (H, W) bool masklet, optional depth (mm, 0 =
            missing; used only when `config.depth_weight > 0`). Distorted cameras are fine.
        T_world_from_obj_init: (4, 4) initial pose, mm.
        config: settings; defaults to `ContourRefineConfig()`.
        initial_render: an earlier refinement's `final_render` (same instance and cameras):
            used as the first round's render when it was made exactly at
            `T_world_from_obj_init` for the same cam_ids and crop settings (same result as
            rendering again, one render fewer), else ignored.

    Returns:
        The refined pose with per-view residuals (pixels), matched point counts, mask IoUs and
        a convergence flag. A bad pose is reported, not hidden: check `residual_px`,
        `matched_fraction` and `mean_mask_iou`.

    Raises:
        ValueError: bad pose, unknown mesh key, non-positive diameter, or views whose mask /
            depth shape does not match the camera (the message names the argument).
    """
    cfg = config if config is not None else ContourRefineConfig()
    T0 = np.asarray(T_world_from_obj_init, dtype=np.float64)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise ValueError(f"T_world_from_obj_init must be a finite (4, 4) array, got {T0.shape}")
    if not renderer.has_mesh(mesh_key):
        raise ValueError(f"mesh_key {mesh_key!r} is not registered in the renderer")
    if not model_info.diameter > 0:
        raise ValueError(f"model_info.diameter must be > 0, got {model_info.diameter}")
    check_views(views)
    ref = _Refinement(renderer, mesh_key, model_info, views, cfg, T0, initial_render)
    best, gates, it, stop, history = ref.run(T0)
    stats = ref.view_stats(best, gates)
    return ContourRefineResult(
        T_world_from_obj=best.T,
        residual_px={c: s.residual_px for c, s in stats.items()},
        n_points={c: s.n_points for c, s in stats.items()},
        iterations=it,
        converged=stop in ("tolerance", "stalled"),
        stop_reason=stop,
        views=stats,
        history=history,
        final_render=ContourRender(
            best.T_render, ref.cam_ids, best.rendered, cfg.crop_margin_px, cfg.crop_align_px
        ),
    )
