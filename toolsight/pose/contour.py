"""Occlusion-aware multi-view contour refinement of one instance (ARCHITECTURE step 6).

Per view, at the current pose, the object's silhouette is rendered (mask + depth + normals) in a
full-resolution crop around its projection. Rendered contour pixels are back-projected with the
rendered depth to object-frame model points `X_mask`; observed contour points come from the
masklet boundary. The pose minimises, over all views,

    sum_v sum_{observed x_v} rho( min_m dist(x_v, Pi_v(T, X_m)) )

with a robust (smoothed L1) rho, by Levenberg-Marquardt on a 6-DoF update about the object
centre, re-rendering and re-matching every `rematch_every` iterations.

What is implemented, precisely:

* Contours: `contour_points.mask_contour_samples` on both the observed and the rendered mask (same
  code, so identical masks give identical samples): boundary pixels (all outer and hole
  boundaries), outward normals from the blurred mask, a sub-pixel position on the 0.5 level.
  Observed points are undistorted (`Camera.undistort_points`); rendering uses the ideal camera.
  Boundary pixels on the image border are dropped on both sides (the image cuts the mask there).
* Occlusion filter (when `occlusion_filter`), the normal test `n_mask . n_proj <= cos -> drop`:
  - observed side (the part that handles occluders): an observed contour point may only be
    matched to a projected model contour point whose outward normal agrees with the observed
    mask's outward normal, `n_obs . n_model > occlusion_min_cos`. Each observed point takes the
    nearest admissible model point among its `match_candidates` nearest within the match gate;
    a point with model points within the gate but none admissible is dropped: a boundary that
    an occluder cuts into the mask faces another way than the object's own outline there. The
    default threshold is cos 60 deg rather than 0: where an occluder crosses a thin instrument
    the two normals are perpendicular and a dot product of ~0 has a random sign. The same test
    keeps an edge of a thin instrument from being matched to the opposite edge.
  - model side (limb test): a rendered contour point is dropped when its projected 3D surface
    normal (rendered normals pass) points into the rendered silhouette, `n_mask . n_proj /
    |n_proj| <= limb_min_cos`, but only where the surface is grazing (`|N x ray| > limb_min_sin`).
    On the render of the object alone every contour point is a true outline point; the literal
    test (any normal) dropped 1-9 % of them on the bundled instruments, at creases where the
    smoothed vertex normals of a decimated mesh face the camera, and toggled them between
    renders (limit cycles); `limb_min_sin=0` restores it.
  Without the filter every rendered point is kept and each observed point takes its nearest
  projected model point.
* Residual (`residual="line"`, default): the distance of the observed point to the model contour,
  linearised at the matched point, `n_model . (x_obs - Pi(T, X_m))` in pixels; this is
  `min_m |x_obs - Pi(T, X_m)|` for a densely sampled contour and, unlike point-to-point pairs,
  does not pin the model tangentially between re-matches. `residual="point"` uses both pixel
  components (the literal per-component L1 of the architecture text).
* Loss: `"l1"` is the smoothed L1 (pseudo-Huber) `rho(r) = 2 c^2 (sqrt(1 + (r/c)^2) - 1)` with
  `c = l1_smoothing_px`: L1 beyond c, quadratic inside (a pure L1 has its minimum at a median of
  quantised pixel residuals, i.e. up to half a pixel off). Minimised by our own LM (numpy,
  analytic Jacobians, IRLS weights `1 / sqrt(1 + (r/c)^2)`, Marquardt damping plus a small
  isotropic ridge on lever-arm-scaled variables that keeps unobservable spins of thin or
  symmetric instruments from drifting; a step is accepted only when the robust cost drops).
  `"l2"`: plain least squares.
* Update: `delta = (omega, upsilon)`; `R <- Exp(omega) R`, the object centre (model bbox centre)
  moves by `upsilon`, both in the world frame.
* Schedule: render + match, then up to `rematch_every` LM iterations on those correspondences
  (leaving early once a step is below the tolerances), repeat. Every round is scored right after
  its render (mean robust contour cost per observed point, unmatched points at the cap); the best
  scored pose is returned. Stops when a whole round moves the pose less than the tolerances
  ("tolerance"), when `stall_rounds` rounds in a row fail to improve the best score ("stalled":
  re-render jitter), or when `iterations` are used up ("iterations").
* Optional depth term for views with depth (`depth_weight > 0`): rendered surface points of the
  eroded mask interior are paired with the observed depth at the same pixel (projective
  association), point-to-plane distance along the rendered normal, converted to pixel-equivalent
  units (f / z) and scaled by sqrt(depth_weight), same robust loss. Never required.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, rotation_exp, transform_points
from toolsight.instruments.model_info import ModelInfo
from toolsight.pose.contour_points import (
    even_subsample,
    mask_contour_samples,
    projected_normal_direction,
)
from toolsight.pose.types import PoseView
from toolsight.render.base import Renderer, RenderItem, RenderOutput

_LOSSES = ("l1", "l2")
_RESIDUALS = ("line", "point")
STOP_REASONS = ("tolerance", "stalled", "iterations", "no_points")


@dataclass(frozen=True)
class ContourRefineConfig:
    """Settings of `refine_contour` (defaults follow ARCHITECTURE step 6; see the module text).

    Attributes:
        iterations: LM iterations in total (accepted and rejected steps).
        rematch_every: re-render and re-match period, iterations.
        inner_rematch: also re-match (re-project the current model points, no render) after
            every accepted step in between.
        occlusion_filter: apply the normal-based occlusion filter.
        occlusion_min_cos: observed-vs-model outward normal agreement needed for a match.
        limb_min_cos: model side: projected surface normal vs rendered silhouette normal.
        limb_min_sin: model side: the limb test applies where |N x ray| exceeds this.
        loss: "l1" (smoothed L1) or "l2".
        l1_smoothing_px: scale c of the smoothed L1, pixels.
        residual: "line" (distance to the model contour) or "point" (2D point-to-point).
        max_contour_points: observed contour points per view, spread evenly along the contour.
        max_model_points: rendered contour points per view, spread evenly along the contour.
        match_candidates: nearest model points examined per observed point.
        match_gate_frac: match gate as a fraction of the object's projected diameter.
        match_gate_min_px: lower bound of the match gate, pixels.
        gate_shrink: after each round a view's match gate becomes this times its median
            contour distance (0 = keep the initial gate) ...
        gate_floor_px: ... but at least this, pixels.
        score_cap_px: residual cap (and the cost of an unmatched point) in the round score.
        convergence_tol_mm: converged when a round moves every bounding-box corner less than
            this (mm), or the centre less than this while turning less than ...
        convergence_tol_deg: ... this (degrees).
        stall_rounds: stop after this many rounds without a better score.
        crop_margin_px: margin around the projected model bounding box in the render crop.
        crop_align_px: crop sizes are rounded up to a multiple of this (buffer reuse).
        blur_sigma_px: blur for contour normals and sub-pixel positions, pixels.
        depth_weight: weight of the optional depth term (0 = off); only views with depth.
        max_depth_points: depth pairs per view.
        lm_lambda_init: initial Marquardt damping.
        lm_ridge: isotropic ridge, relative to the mean curvature, on lever-arm-scaled
            variables (radians times half the diameter, mm).
    """

    iterations: int = 200
    rematch_every: int = 10
    inner_rematch: bool = True
    occlusion_filter: bool = True
    occlusion_min_cos: float = 0.5
    limb_min_cos: float = 0.0
    limb_min_sin: float = 0.9
    loss: str = "l1"
    l1_smoothing_px: float = 0.5
    residual: str = "line"
    max_contour_points: int = 300
    max_model_points: int = 1200
    match_candidates: int = 1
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
    depth_weight: float = 0.0
    max_depth_points: int = 200
    lm_lambda_init: float = 1e-3
    lm_ridge: float = 1e-2

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")
        if self.rematch_every < 1:
            raise ValueError(f"rematch_every must be >= 1, got {self.rematch_every}")
        if self.loss not in _LOSSES:
            raise ValueError(f"loss must be one of {_LOSSES}, got {self.loss!r}")
        if self.residual not in _RESIDUALS:
            raise ValueError(f"residual must be one of {_RESIDUALS}, got {self.residual!r}")
        for name in ("l1_smoothing_px", "blur_sigma_px", "score_cap_px", "lm_lambda_init"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "max_contour_points",
            "max_model_points",
            "match_candidates",
            "max_depth_points",
            "stall_rounds",
            "crop_align_px",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("occlusion_min_cos", "limb_min_cos"):
            if not -1.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [-1, 1), got {getattr(self, name)}")
        if not 0.0 <= self.limb_min_sin < 1.0:
            raise ValueError(f"limb_min_sin must be in [0, 1), got {self.limb_min_sin}")
        for name in ("match_gate_frac", "match_gate_min_px", "gate_floor_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "convergence_tol_mm",
            "convergence_tol_deg",
            "crop_margin_px",
            "depth_weight",
            "lm_ridge",
            "gate_shrink",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class ContourViewStats:
    """Quality figures of one view at the final pose.

    Attributes:
        residual_px: median |contour residual| over matched observed contour points, pixels
            (nan if none matched).
        n_points: matched observed contour points.
        n_observed: observed contour points considered (after subsampling).
        n_dropped: observed points dropped by the occlusion filter.
        mask_iou: IoU of the rendered and the observed mask (0 when nothing is rendered).
        dropped_uv: (n_dropped, 2) float64 ideal (undistorted) pixels of the dropped points.
    """

    residual_px: float
    n_points: int
    n_observed: int
    n_dropped: int
    mask_iou: float
    dropped_uv: np.ndarray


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
            correctness: judge that by `residual_px`, `mask_iou` and `matched_fraction`.
        stop_reason: one of `STOP_REASONS`.
        views: cam_id -> per-view figures.
        history: per round: (iterations before it, score after its render, matched residuals).
    """

    T_world_from_obj: np.ndarray
    residual_px: dict[int, float]
    n_points: dict[int, int]
    iterations: int
    converged: bool
    stop_reason: str = ""
    views: dict[int, ContourViewStats] = field(default_factory=dict)
    history: list[tuple[int, float, int]] = field(default_factory=list)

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
    def matched_fraction(self) -> float:
        """Matched over considered observed contour points, all views (0 when none)."""
        n_obs = sum(s.n_observed for s in self.views.values())
        return sum(s.n_points for s in self.views.values()) / n_obs if n_obs else 0.0


@dataclass
class _ObservedView:
    """Pose-independent data of one view."""

    cam_id: int
    camera: Camera
    K: np.ndarray  # ideal pinhole intrinsics
    T_cam_from_world: np.ndarray
    uv: np.ndarray  # (O, 2) ideal pixels
    normal: np.ndarray  # (O, 2)
    mask: np.ndarray  # (H, W) bool, image grid
    mask_area: int
    depth: np.ndarray | None


@dataclass
class _ModelView:
    """One render of one view: model contour points and (optional) depth pairs."""

    X_obj: np.ndarray  # (M, 3) object frame, mm
    normal2d: np.ndarray  # (M, 2) rendered silhouette outward normal
    crop_mask: np.ndarray  # (h, w) bool
    crop_origin: tuple[int, int]  # (left, top) in ideal pixels
    gate_px: float
    depth_X_obj: np.ndarray  # (D, 3)
    depth_P_cam: np.ndarray  # (D, 3) observed points, camera frame, mm
    depth_N_obj: np.ndarray  # (D, 3) rendered normals, object frame


@dataclass
class _Match:
    obs_idx: np.ndarray  # (P,) matched observed indices
    model_idx: np.ndarray  # (P,)
    dropped: np.ndarray  # (Q,) observed indices dropped by the occlusion filter


@dataclass
class _Terms:
    """Correspondences of all views between two re-matches, stacked; per-row camera data."""

    view: np.ndarray  # (P,) view index of each contour pair
    X_obj: np.ndarray  # (P, 3)
    target: np.ndarray  # (P, 2) observed ideal pixels
    normal: np.ndarray  # (P, 2) model contour normal (line residual)
    d_view: np.ndarray  # (D,)
    d_X_obj: np.ndarray  # (D, 3)
    d_P_cam: np.ndarray  # (D, 3)
    d_N_obj: np.ndarray  # (D, 3)
    d_scale: np.ndarray  # (D,) px per mm times sqrt(weight)

    @property
    def size(self) -> int:
        return int(self.X_obj.shape[0] + self.d_X_obj.shape[0])


def _bbox_corners(info: ModelInfo) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(info.min_xyz, dtype=np.float64)
    size = np.asarray(info.size_xyz, dtype=np.float64)
    grid = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)
    return lo + grid * size, lo + 0.5 * size


def _check_views(views: Sequence[PoseView]) -> None:
    if len(views) == 0:
        raise ValueError("views must contain at least one PoseView")
    seen: set[int] = set()
    for v in views:
        cam = v.camera
        m = np.asarray(v.mask)
        if m.shape != (cam.height, cam.width):
            raise ValueError(
                f"views[cam_id={v.cam_id}].mask must have shape {(cam.height, cam.width)}, "
                f"got {m.shape}"
            )
        if v.depth is not None and np.asarray(v.depth).shape != (cam.height, cam.width):
            raise ValueError(
                f"views[cam_id={v.cam_id}].depth must have shape {(cam.height, cam.width)}, "
                f"got {np.asarray(v.depth).shape}"
            )
        if v.cam_id in seen:
            raise ValueError(f"views has cam_id {v.cam_id} twice")
        seen.add(v.cam_id)


def _prepare_observed(view: PoseView, cfg: ContourRefineConfig) -> _ObservedView:
    cam = view.camera
    mask = np.asarray(view.mask, dtype=bool)
    s = mask_contour_samples(mask, cfg.blur_sigma_px, exclude_border=(cam.width, cam.height))
    s = s.take(even_subsample(len(s), cfg.max_contour_points))
    # the outward normal is kept as measured: distortion is locally near-conformal
    uv = cam.undistort_points(s.uv) if cam.has_distortion else s.uv
    depth = None
    if view.depth is not None and cfg.depth_weight > 0:
        depth = np.asarray(view.depth, dtype=np.float32)
    return _ObservedView(
        cam_id=view.cam_id,
        camera=cam,
        K=cam.K,
        T_cam_from_world=cam.T_cam_from_world,
        uv=uv,
        normal=s.normal,
        mask=mask,
        mask_area=int(mask.sum()),
        depth=depth,
    )


def _distorted_pixels(cam: Camera, X_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) -> (N, 2) int64 nearest pixel (x, y) of the real image."""
    return np.rint(cam.project_cam(X_cam)).astype(np.int64)


def _in_image(cam: Camera, pix: np.ndarray, border: int) -> np.ndarray:
    return (
        (pix[:, 0] >= border)
        & (pix[:, 0] < cam.width - border)
        & (pix[:, 1] >= border)
        & (pix[:, 1] < cam.height - border)
    )


def _crop_window(
    ov: _ObservedView, T_co: np.ndarray, corners: np.ndarray, cfg: ContourRefineConfig
) -> tuple[int, int, int, int] | None:
    """(left, top, width, height) of the clipped, margin-padded projected bounding box."""
    C = transform_points(T_co, corners)
    if np.any(C[:, 2] <= 1e-3):
        return None
    uvc = (C / C[:, 2:3]) @ ov.K.T
    m = cfg.crop_margin_px
    left = max(int(np.floor(uvc[:, 0].min())) - m, 0)
    top = max(int(np.floor(uvc[:, 1].min())) - m, 0)
    right = min(int(np.ceil(uvc[:, 0].max())) + m + 1, ov.camera.width)
    bottom = min(int(np.ceil(uvc[:, 1].max())) + m + 1, ov.camera.height)
    if right - left < 3 or bottom - top < 3:
        return None
    return left, top, right - left, bottom - top


def _render_all(
    renderer: Renderer,
    mesh_key: str,
    observed: Sequence[_ObservedView],
    T_world_from_obj: np.ndarray,
    corners: np.ndarray,
    cfg: ContourRefineConfig,
) -> list[tuple[RenderOutput, int, int] | None]:
    """Render the object in one crop per view; all crops share one (aligned) size so a renderer
    with `render_many` draws them in one pass."""
    wins: list[tuple[int, int, int, int] | None] = []
    T_cos = [ov.T_cam_from_world @ T_world_from_obj for ov in observed]
    for ov, T_co in zip(observed, T_cos, strict=True):
        wins.append(_crop_window(ov, T_co, corners, cfg))
    valid = [i for i, w in enumerate(wins) if w is not None]
    out: list[tuple[RenderOutput, int, int] | None] = [None] * len(observed)
    if not valid:
        return out
    a = cfg.crop_align_px
    W = -(-max(wins[i][2] for i in valid) // a) * a  # type: ignore[index]
    H = -(-max(wins[i][3] for i in valid) // a) * a  # type: ignore[index]
    cams, items = [], []
    for i in valid:
        left, top = wins[i][0], wins[i][1]  # type: ignore[index]
        ov = observed[i]
        cams.append(Camera(ov.K, ov.camera.width, ov.camera.height).crop(left, top, W, H))
        items.append([RenderItem(mesh_key, T_cos[i], 1)])
    render_many = getattr(renderer, "render_many", None)
    if callable(render_many):
        outs = list(render_many(items, cams, rgb=False, normals=True))
    else:
        outs = [renderer.render(it, c, rgb=False, normals=True) for it, c in zip(items, cams)]
    for i, o in zip(valid, outs, strict=True):
        out[i] = (o, wins[i][0], wins[i][1])  # type: ignore[index]
    return out


def _model_view(
    rendered: tuple[RenderOutput, int, int] | None,
    ov: _ObservedView,
    T_world_from_obj: np.ndarray,
    diameter: float,
    cfg: ContourRefineConfig,
) -> _ModelView | None:
    if rendered is None:
        return None
    out, left, top = rendered
    cam, K = ov.camera, ov.K
    T_co = ov.T_cam_from_world @ T_world_from_obj
    T_oc = inverse(T_co)
    mask = np.asarray(out.mask, dtype=bool)
    z_c = float(T_co[2, 3]) if T_co[2, 3] > 1e-3 else 1e3
    gate = max(cfg.match_gate_min_px, cfg.match_gate_frac * K[0, 0] * diameter / z_c)
    s = mask_contour_samples(mask, cfg.blur_sigma_px)
    empty3 = np.zeros((0, 3))
    if len(s) == 0 or out.normals is None:
        return _ModelView(empty3, np.zeros((0, 2)), mask, (left, top), gate, *(empty3,) * 3)
    px, py = s.pix[:, 0], s.pix[:, 1]
    z = np.asarray(out.depth, dtype=np.float64)[py, px]
    N_c = np.asarray(out.normals, dtype=np.float64)[py, px]
    uv_full = s.uv + np.array([left, top], dtype=np.float64)
    X_c = (np.hstack([uv_full, np.ones((len(s), 1))]) @ np.linalg.inv(K).T) * z[:, None]
    keep = (z > 0) & _in_image(cam, _distorted_pixels(cam, X_c), 1)
    if cfg.occlusion_filter:
        d = projected_normal_direction(X_c, N_c, K)
        dn = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        cos = np.einsum("ij,ij->i", d, s.normal) / dn
        ray = X_c / np.maximum(np.linalg.norm(X_c, axis=1, keepdims=True), 1e-12)
        sin = np.linalg.norm(np.cross(N_c, ray), axis=1)
        keep &= ~((cos <= cfg.limb_min_cos) & (sin > cfg.limb_min_sin))
    idx = np.nonzero(keep)[0]
    idx = idx[even_subsample(idx.size, cfg.max_model_points)]
    dX, dP, dN = empty3, empty3, empty3
    if ov.depth is not None:
        dX, dP, dN = _depth_pairs(out, mask, left, top, ov, T_oc, cfg)
    return _ModelView(
        transform_points(T_oc, X_c[idx]), s.normal[idx], mask, (left, top), gate, dX, dP, dN
    )


def _depth_pairs(
    out: RenderOutput,
    mask: np.ndarray,
    left: int,
    top: int,
    ov: _ObservedView,
    T_oc: np.ndarray,
    cfg: ContourRefineConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rendered interior points (object frame) paired with the observed depth point at the same
    pixel (camera frame) and the rendered normal (object frame), each (D, 3)."""
    empty3 = np.zeros((0, 3))
    if ov.depth is None or out.normals is None:
        return empty3, empty3, empty3
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    ys, xs = np.nonzero(inner)
    if ys.size == 0:
        return empty3, empty3, empty3
    sel = even_subsample(ys.size, 4 * cfg.max_depth_points)
    ys, xs = ys[sel], xs[sel]
    z = np.asarray(out.depth, dtype=np.float64)[ys, xs]
    uv = np.stack([xs + left, ys + top], axis=1).astype(np.float64)
    X_c = (np.hstack([uv, np.ones((uv.shape[0], 1))]) @ np.linalg.inv(ov.K).T) * z[:, None]
    pix = _distorted_pixels(ov.camera, X_c)
    ok = _in_image(ov.camera, pix, 0) & (z > 0)
    pix_c = np.where(ok[:, None], pix, 0)
    d_obs = ov.depth[pix_c[:, 1], pix_c[:, 0]].astype(np.float64)
    ok &= ov.mask[pix_c[:, 1], pix_c[:, 0]] & (d_obs > 0)
    idx = np.nonzero(ok)[0]
    idx = idx[even_subsample(idx.size, cfg.max_depth_points)]
    if idx.size == 0:
        return empty3, empty3, empty3
    P_c = ov.camera.backproject(pix[idx].astype(np.float64), d_obs[idx])
    N_c = np.asarray(out.normals, dtype=np.float64)[ys[idx], xs[idx]]
    return transform_points(T_oc, X_c[idx]), P_c, N_c @ T_oc[:3, :3].T


def _project(K: np.ndarray, X_c: np.ndarray) -> np.ndarray:
    return (X_c[:, :2] / X_c[:, 2:3]) @ K[:2, :2].T + K[:2, 2]


def _match_view(
    ov: _ObservedView,
    mv: _ModelView,
    T_world_from_obj: np.ndarray,
    cfg: ContourRefineConfig,
    gate_px: float | None = None,
) -> _Match:
    """Nearest (admissible) projected model contour point of every observed point within
    `gate_px` (default: the view's initial gate)."""
    none = np.zeros(0, np.int64)
    if mv.X_obj.shape[0] == 0 or ov.uv.shape[0] == 0:
        return _Match(none, none, none)
    T_co = ov.T_cam_from_world @ T_world_from_obj
    X_c = transform_points(T_co, mv.X_obj)
    front = X_c[:, 2] > 1e-3
    if not np.all(front):
        return _Match(none, none, none)
    uv_m = _project(ov.K, X_c)
    k = min(cfg.match_candidates if cfg.occlusion_filter else 1, uv_m.shape[0])
    gate = mv.gate_px if gate_px is None else min(gate_px, mv.gate_px)
    dist, nn = cKDTree(uv_m).query(ov.uv, k=k, distance_upper_bound=gate)
    dist = dist.reshape(len(ov.uv), k)
    nn = nn.reshape(len(ov.uv), k)
    valid = np.isfinite(dist)
    if cfg.occlusion_filter:
        nn_c = np.where(valid, nn, 0)
        cos = np.einsum("ikj,ij->ik", mv.normal2d[nn_c], ov.normal)
        admissible = valid & (cos > cfg.occlusion_min_cos)
    else:
        admissible = valid
    has = admissible.any(axis=1)
    first = np.argmax(admissible, axis=1)
    obs_idx = np.nonzero(has)[0]
    model_idx = nn[obs_idx, first[obs_idx]].astype(np.int64)
    dropped = np.nonzero(valid.any(axis=1) & ~has)[0]
    return _Match(obs_idx, model_idx, dropped)


def _stack_terms(
    observed: Sequence[_ObservedView],
    models: Sequence[_ModelView | None],
    matches: Sequence[_Match | None],
    cfg: ContourRefineConfig,
    with_depth: bool = True,
) -> _Terms:
    view, X, tgt, nrm = [], [], [], []
    d_view, dX, dP, dN, ds = [], [], [], [], []
    for i, (ov, mv, m) in enumerate(zip(observed, models, matches, strict=True)):
        if mv is None or m is None:
            continue
        view.append(np.full(m.obs_idx.size, i, np.int64))
        X.append(mv.X_obj[m.model_idx])
        tgt.append(ov.uv[m.obs_idx])
        nrm.append(mv.normal2d[m.model_idx])
        if with_depth and mv.depth_X_obj.shape[0]:
            n = mv.depth_X_obj.shape[0]
            d_view.append(np.full(n, i, np.int64))
            dX.append(mv.depth_X_obj)
            dP.append(mv.depth_P_cam)
            dN.append(mv.depth_N_obj)
            ds.append(ov.K[0, 0] / np.maximum(mv.depth_P_cam[:, 2], 1e-6))
    i0 = np.zeros(0, np.int64)
    e2, e3 = np.zeros((0, 2)), np.zeros((0, 3))
    return _Terms(
        view=np.concatenate(view) if view else i0,
        X_obj=np.vstack(X) if X else e3,
        target=np.vstack(tgt) if tgt else e2,
        normal=np.vstack(nrm) if nrm else e2,
        d_view=np.concatenate(d_view) if d_view else i0,
        d_X_obj=np.vstack(dX) if dX else e3,
        d_P_cam=np.vstack(dP) if dP else e3,
        d_N_obj=np.vstack(dN) if dN else e3,
        d_scale=np.concatenate(ds) * np.sqrt(cfg.depth_weight) if ds else np.zeros(0),
    )


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (np.cross is slow on small arrays)."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


class _Problem:
    """Residuals and Jacobians of one round's correspondences (all views stacked)."""

    def __init__(
        self,
        observed: Sequence[_ObservedView],
        terms: _Terms,
        center_obj: np.ndarray,
        residual: str,
    ) -> None:
        R_cw = np.stack([ov.T_cam_from_world[:3, :3] for ov in observed])
        t_cw = np.stack([ov.T_cam_from_world[:3, 3] for ov in observed])
        K = np.stack([ov.K for ov in observed])
        self.terms = terms
        self.center_obj = center_obj
        self.residual = residual
        v = terms.view
        self.R_cw, self.t_cw = R_cw[v], t_cw[v]
        self.fx, self.s, self.cx = K[v, 0, 0], K[v, 0, 1], K[v, 0, 2]
        self.fy, self.cy = K[v, 1, 1], K[v, 1, 2]
        self.d_R_cw, self.d_t_cw = R_cw[terms.d_view], t_cw[terms.d_view]

    def __call__(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stacked residuals (R,) px and their Jacobian (R, 6) w.r.t. (omega, upsilon)."""
        tm = self.terms
        R, t = T[:3, :3], T[:3, 3]
        c_w = R @ self.center_obj + t
        rs: list[np.ndarray] = []
        Js: list[np.ndarray] = []
        if tm.X_obj.shape[0]:
            X_w = tm.X_obj @ R.T + t
            a = X_w - c_w
            X_c = np.einsum("pij,pj->pi", self.R_cw, X_w) + self.t_cw
            iz = 1.0 / X_c[:, 2]
            xn, yn = X_c[:, 0] * iz, X_c[:, 1] * iz
            u = self.fx * xn + self.s * yn + self.cx
            v = self.fy * yn + self.cy
            zero = np.zeros_like(iz)
            # d(u, v) / dX_cam, (P, 3) each
            du = np.stack([self.fx * iz, self.s * iz, -(self.fx * xn + self.s * yn) * iz], 1)
            dv = np.stack([zero, self.fy * iz, -self.fy * yn * iz], axis=1)
            if self.residual == "line":
                n = tm.normal
                rs.append(n[:, 0] * (tm.target[:, 0] - u) + n[:, 1] * (tm.target[:, 1] - v))
                g = n[:, 0:1] * du + n[:, 1:2] * dv
                b = -np.einsum("pi,pij->pj", g, self.R_cw)
                Js.append(np.hstack([_cross(a, b), b]))
            else:
                for comp, dcomp, target in ((u, du, tm.target[:, 0]), (v, dv, tm.target[:, 1])):
                    b = -np.einsum("pi,pij->pj", dcomp, self.R_cw)
                    rs.append(target - comp)
                    Js.append(np.hstack([_cross(a, b), b]))
        if tm.d_X_obj.shape[0]:
            X_w = tm.d_X_obj @ R.T + t
            a = X_w - c_w
            X_c = np.einsum("pij,pj->pi", self.d_R_cw, X_w) + self.d_t_cw
            N_c = np.einsum("pij,pj->pi", self.d_R_cw, tm.d_N_obj @ R.T)
            rs.append(tm.d_scale * np.einsum("ij,ij->i", N_c, X_c - tm.d_P_cam))
            b = tm.d_scale[:, None] * np.einsum("pi,pij->pj", N_c, self.d_R_cw)
            Js.append(np.hstack([_cross(a, b), b]))
        if not rs:
            return np.zeros(0), np.zeros((0, 6))
        return np.concatenate(rs), np.vstack(Js)


def _robust(r: np.ndarray, cfg: ContourRefineConfig) -> tuple[float, np.ndarray]:
    """Robust cost and IRLS weights of residuals r (R,) px."""
    if cfg.loss == "l2":
        return float(np.sum(r * r)), np.ones_like(r)
    c = cfg.l1_smoothing_px
    q = np.sqrt(1.0 + (r / c) ** 2)
    return float(np.sum(2.0 * c * c * (q - 1.0))), 1.0 / q


def _rho_l1(r: np.ndarray, c: float) -> np.ndarray:
    return 2.0 * c * c * (np.sqrt(1.0 + (r / c) ** 2) - 1.0)


def _apply_update(T: np.ndarray, center_obj: np.ndarray, delta: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    c_w = R @ center_obj + t
    dR = rotation_exp(delta[:3])
    out = np.eye(4)
    out[:3, :3] = dR @ R
    out[:3, 3] = dR @ (t - c_w) + c_w + delta[3:]
    return out


def _is_small(
    T_a: np.ndarray,
    T_b: np.ndarray,
    corners: np.ndarray,
    center_obj: np.ndarray,
    cfg: ContourRefineConfig,
    frac: float = 1.0,
) -> bool:
    """Whether T_a -> T_b is below `frac` times the tolerances: every bounding-box corner moves
    less than `convergence_tol_mm`, or the centre does while the rotation is below
    `convergence_tol_deg` (the corner test ignores spins about the axis of a thin or
    symmetric instrument)."""
    tol_mm, tol_deg = frac * cfg.convergence_tol_mm, frac * cfg.convergence_tol_deg
    moved = transform_points(T_b, corners) - transform_points(T_a, corners)
    if float(np.max(np.linalg.norm(moved, axis=1))) < tol_mm:
        return True
    ca = T_a[:3, :3] @ center_obj + T_a[:3, 3]
    cb = T_b[:3, :3] @ center_obj + T_b[:3, 3]
    R_rel = T_a[:3, :3].T @ T_b[:3, :3]
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R_rel) - 1.0) / 2.0, -1.0, 1.0))))
    return float(np.linalg.norm(cb - ca)) < tol_mm and ang < tol_deg


def _line_residuals(
    observed: Sequence[_ObservedView],
    models: Sequence[_ModelView | None],
    matches: Sequence[_Match | None],
    T: np.ndarray,
    center_obj: np.ndarray,
    cfg: ContourRefineConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Contour (line) residuals (P,) px at T and their view index (P,)."""
    terms = _stack_terms(observed, models, matches, cfg, with_depth=False)
    r, _ = _Problem(observed, terms, center_obj, "line")(T)
    return r, terms.view


def _round_score(
    observed: Sequence[_ObservedView],
    r_line: np.ndarray,
    cfg: ContourRefineConfig,
) -> float:
    """Mean capped robust contour cost per observed point (unmatched points cost the cap)."""
    n_obs = sum(int(ov.uv.shape[0]) for ov in observed)
    if n_obs == 0:
        return float("inf")
    c = cfg.l1_smoothing_px
    cap = float(_rho_l1(np.array([cfg.score_cap_px]), c)[0])
    cost = np.minimum(_rho_l1(r_line, c), cap)
    return float((cost.sum() + cap * (n_obs - r_line.size)) / n_obs)


def _shrunk_gates(
    r: np.ndarray, terms: _Terms, n_views: int, cfg: ContourRefineConfig
) -> list[float]:
    """Per-view match gate for the next round: `gate_shrink` times the view's median contour
    distance at the end of this round, at least `gate_floor_px` (inf: keep the initial gate)."""
    P = terms.X_obj.shape[0]
    dist = np.abs(r[:P]) if cfg.residual == "line" else np.hypot(r[:P], r[P : 2 * P])
    gates: list[float] = []
    for i in range(n_views):
        d = dist[terms.view == i]
        gates.append(max(cfg.gate_floor_px, cfg.gate_shrink * float(np.median(d))) if d.size else np.inf)
    return gates


def _mask_iou(ov: _ObservedView, mv: _ModelView) -> float:
    ys, xs = np.nonzero(mv.crop_mask)
    if ys.size == 0:
        return 0.0
    uv = np.stack([xs + mv.crop_origin[0], ys + mv.crop_origin[1]], axis=1).astype(np.float64)
    if ov.camera.has_distortion:
        rays = np.hstack([uv, np.ones((uv.shape[0], 1))]) @ np.linalg.inv(ov.K).T
        pix = _distorted_pixels(ov.camera, rays)
    else:
        pix = uv.astype(np.int64)
    ok = _in_image(ov.camera, pix, 0)
    inter = int(ov.mask[pix[ok, 1], pix[ok, 0]].sum())
    union = int(ys.size) + ov.mask_area - inter
    return inter / union if union > 0 else 0.0


def refine_contour(
    renderer: Renderer,
    mesh_key: str,
    model_info: ModelInfo,
    views: Sequence[PoseView],
    T_world_from_obj_init: np.ndarray,
    config: ContourRefineConfig | None = None,
) -> ContourRefineResult:
    """Refine one instance's pose against its masklets in all views (ARCHITECTURE step 6).

    Args:
        renderer: a renderer with the instance's render mesh registered under `mesh_key` (one
            renderer per thread; it is neither created nor released here). If it has
            `render_many` (the moderngl backend), all views are drawn in one pass.
        mesh_key: key of the mesh in `renderer` (object frame, mm).
        model_info: the instrument's models_info: its bounding box bounds the render crops,
            its diameter scales the match gate and the lever arm of the LM variables.
        views: the instance's views: camera, (H, W) bool masklet, optional depth (mm, 0 =
            missing; used only when `config.depth_weight > 0`). Distorted cameras are fine.
        T_world_from_obj_init: (4, 4) initial pose, mm.
        config: settings; defaults to `ContourRefineConfig()`.

    Returns:
        The refined pose with per-view residuals (pixels), matched point counts, mask IoUs and
        a convergence flag. A bad pose is reported, not hidden: check `residual_px`,
        `matched_fraction` and `mean_mask_iou`.
    """
    cfg = config if config is not None else ContourRefineConfig()
    T0 = np.asarray(T_world_from_obj_init, dtype=np.float64)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise ValueError(f"T_world_from_obj_init must be a finite (4, 4) array, got {T0.shape}")
    if not renderer.has_mesh(mesh_key):
        raise ValueError(f"mesh_key {mesh_key!r} is not registered in the renderer")
    if not model_info.diameter > 0:
        raise ValueError(f"model_info.diameter must be > 0, got {model_info.diameter}")
    _check_views(views)
    corners, center_obj = _bbox_corners(model_info)
    diameter = float(model_info.diameter)
    observed = [_prepare_observed(v, cfg) for v in views]
    inv_scale = np.array([2.0 / diameter] * 3 + [1.0] * 3)

    def match_all(
        mvs: Sequence[_ModelView | None], T_at: np.ndarray, gates: Sequence[float]
    ) -> list[_Match | None]:
        return [
            _match_view(ov, mv, T_at, cfg, gate) if mv is not None else None
            for ov, mv, gate in zip(observed, mvs, gates, strict=True)
        ]

    T = T0.copy()
    it = 0
    lam = cfg.lm_lambda_init
    history: list[tuple[int, float, int]] = []
    best: tuple[float, np.ndarray, list[_ModelView | None], list[_Match | None]] | None = None
    stall = 0
    stop = ""
    gates = [np.inf] * len(observed)
    while True:
        rendered = _render_all(renderer, mesh_key, observed, T, corners, cfg)
        models = [
            _model_view(rd, ov, T, diameter, cfg)
            for rd, ov in zip(rendered, observed, strict=True)
        ]
        matches = match_all(models, T, gates)
        terms = _stack_terms(observed, models, matches, cfg)
        problem = _Problem(observed, terms, center_obj, cfg.residual)
        r, J = problem(T)
        if r.size < 6:
            stop = "no_points"
            if best is None:
                best = (float("inf"), T.copy(), models, matches)
            break
        r_line, _ = _line_residuals(observed, models, matches, T, center_obj, cfg)
        score = _round_score(observed, r_line, cfg)
        history.append((it, score, int(r.size)))
        if best is None or score < best[0] * (1.0 - 1e-4):
            best = (score, T.copy(), models, matches)
            stall = 0
        else:
            stall += 1
            if stall >= cfg.stall_rounds:
                stop = "stalled"
                break
        if it >= cfg.iterations:
            stop = "iterations"
            break
        cost, w = _robust(r, cfg)
        T_start = T.copy()
        for _ in range(min(cfg.rematch_every, cfg.iterations - it)):
            # variables scaled to mm of motion at the lever arm, so the ridge is isotropic
            Js = J * inv_scale
            H = Js.T @ (w[:, None] * Js)
            g = Js.T @ (w * r)
            A = H + lam * np.diag(np.diag(H)) + cfg.lm_ridge * np.trace(H) / 6.0 * np.eye(6)
            delta = -np.linalg.solve(A, g) * inv_scale
            T_new = _apply_update(T, center_obj, delta)
            r_new, J_new = problem(T_new)
            cost_new, w_new = _robust(r_new, cfg)
            it += 1
            if cost_new < cost:
                small = _is_small(T, T_new, corners, center_obj, cfg, cfg.step_tol_frac)
                T, r, J, cost, w = T_new, r_new, J_new, cost_new, w_new
                lam = max(lam / 3.0, 1e-9)
                if small:
                    break
                if cfg.inner_rematch:
                    matches = match_all(models, T, gates)
                    terms = _stack_terms(observed, models, matches, cfg)
                    problem = _Problem(observed, terms, center_obj, cfg.residual)
                    r, J = problem(T)
                    if r.size < 6:
                        break
                    cost, w = _robust(r, cfg)
            else:
                lam = min(lam * 4.0, 1e9)
                if lam >= 1e9:
                    break
        if cfg.gate_shrink > 0:
            gates = _shrunk_gates(r, terms, len(observed), cfg)
        if _is_small(T_start, T, corners, center_obj, cfg):
            stop = "tolerance"
            if best[1] is T_start or np.array_equal(best[1], T_start):
                # the renders of this round are within the tolerance of T
                best = (best[0], T.copy(), best[2], best[3])
            break

    assert best is not None
    _, T_final, models, _ = best
    stats: dict[int, ContourViewStats] = {}
    matches_final = match_all(models, T_final, gates)
    r_line, r_view = _line_residuals(observed, models, matches_final, T_final, center_obj, cfg)
    for i, (ov, mv, m) in enumerate(zip(observed, models, matches_final, strict=True)):
        ri = np.abs(r_line[r_view == i])
        dropped = m.dropped if m is not None else np.zeros(0, np.int64)
        stats[ov.cam_id] = ContourViewStats(
            residual_px=float(np.median(ri)) if ri.size else float("nan"),
            n_points=int(ri.size),
            n_observed=int(ov.uv.shape[0]),
            n_dropped=int(dropped.size),
            mask_iou=_mask_iou(ov, mv) if mv is not None else 0.0,
            dropped_uv=ov.uv[dropped].copy(),
        )
    return ContourRefineResult(
        T_world_from_obj=T_final,
        residual_px={c: s.residual_px for c, s in stats.items()},
        n_points={c: s.n_points for c, s in stats.items()},
        iterations=it,
        converged=stop in ("tolerance", "stalled"),
        stop_reason=stop,
        views=stats,
        history=history,
    )
