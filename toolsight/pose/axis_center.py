"""Centre of an elongated instrument from the long axes of its masks (occlusion-robust).

The centroid of a partially occluded mask is the centroid of the *visible* part only; when two
views see different parts of a thin instrument, their centroids are images of different 3D
points and triangulating them puts the centre tens of millimetres off (mostly along the
viewing rays). The mask's long axis, however, is the image of the instrument's 3D axis however
much of it is hidden. So:

1. each view's mask gives its principal-axis line (2D PCA of the mask pixels); that line and
   the camera centre span a plane containing the 3D axis;
2. the planes of all views intersect in the 3D axis line (least squares for > 2 views);
3. every mask pixel's ray is mapped to its closest point on that line; the union over views of
   the visible extents [lo, hi] along the line must lie within the instrument's own extent
   along its long axis, so the centroid lies in [hi - s_max, lo - s_min] (s_min < 0 < s_max,
   the model's extent about its centroid), or in [hi + s_min, lo + s_max] turned end for end:
   the estimate keeps the rough centre's position along the line where one of these allows
   it, else moves it to the nearest allowed position.

Needs an elongated instrument and elongated masks, and planes that are not nearly parallel
(the 3D axis near an epipolar plane). Where they are, and the views have depth, the line and
the extents come from the masked depth of all views back-projected to 3D instead (each view's
visible surface; `depth_axis_line`). Otherwise no estimate is returned. The coarse stage
(`CoarsePoseConfig.axis_center`) uses it for instances seen in 2 views.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from toolsight.config_checks import check_at_least, check_range
from toolsight.pose.types import PoseView


@dataclass(frozen=True)
class AxisCenterConfig:
    """When and how the axis-line centre is computed.

    Attributes:
        min_model_elongation: the model's extent along its principal axis over its extent
            along the second axis must reach this (thin instruments only: on the tuning
            split the centre got better for elongations 12-17 - forceps, scalpel, awl - and
            worse for 5.9 and 7.2).
        min_mask_elongation: each mask's sqrt(lambda1 / lambda2) of its pixel covariance must
            reach this.
        min_plane_angle_deg: the views' axis planes must differ by at least this angle.
        max_pixels: mask pixels per view used for the extents (deterministic subsample).
        extent_quantile: visible extents are the q and 1-q quantiles of the pixels'
            positions along the line (robust to stray pixels).
        switch_frac: the coarse stage replaces the mask-centroid triangulation by the
            axis-line point only when the two differ by more than this fraction of the
            diameter (the centroids are then images of different points; when they agree,
            the centroid point is kept).
        min_depth_points: fewest valid depth points (all views together) for the masked-depth
            line (`axis_line_center`'s `use_depth`).
        max_views: the coarse stage uses the axis-line point only for instances seen in
            at most this many views (0 = never): with more, the centroid triangulation is
            better conditioned, and on tuning seed 11 (5 views) a partly hidden awl got
            worse (33 -> 40 mm, 17 more failures after refinement).
    """

    min_model_elongation: float = 8.0
    min_mask_elongation: float = 3.0
    min_plane_angle_deg: float = 10.0
    max_pixels: int = 3000
    extent_quantile: float = 0.005
    switch_frac: float = 0.1
    min_depth_points: int = 50
    max_views: int = 2

    def __post_init__(self) -> None:
        non_negative = (
            "min_model_elongation",
            "min_mask_elongation",
            "min_plane_angle_deg",
            "switch_frac",
            "max_views",
        )
        check_at_least(self, 0, *non_negative)
        check_at_least(self, 10, "max_pixels")
        check_range(self, "extent_quantile", lo=0, hi=0.5, hi_open=True)


def model_axis_extent(points: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """Principal axis of model points (N, 3) mm about their centroid: (unit axis (3,),
    s_min mm, s_max mm along it, elongation = (s_max - s_min) / extent along the 2nd axis)."""
    P = np.asarray(points, dtype=np.float64)
    c = P.mean(axis=0)
    Q = P - c
    _, vecs = np.linalg.eigh(Q.T @ Q)
    a, b = vecs[:, 2], vecs[:, 1]
    s = Q @ a
    t = Q @ b
    width = max(float(t.max() - t.min()), 1e-6)
    return a, float(s.min()), float(s.max()), float(s.max() - s.min()) / width


def _mask_axis(view: PoseView, max_pixels: int) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(undistorted pixels (N, 2) of the mask, unit 2D major axis, elongation) or None."""
    ys, xs = np.nonzero(np.asarray(view.mask, dtype=bool))
    if xs.size < 10:
        return None
    if xs.size > max_pixels:
        idx = np.linspace(0, xs.size - 1, max_pixels).astype(np.int64)
        xs, ys = xs[idx], ys[idx]
    uv = view.camera.undistort_points(np.stack([xs, ys], axis=1).astype(np.float64))
    d = uv - uv.mean(axis=0)
    vals, vecs = np.linalg.eigh(d.T @ d / len(d))
    elong = float(np.sqrt(max(vals[1], 0.0) / max(vals[0], 1e-9)))
    return uv, vecs[:, 1], elong


def _rays(view: PoseView, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted pixels (N, 2) -> (camera centre (3,), unit world directions (N, 3))."""
    Kinv = np.linalg.inv(view.camera.K)
    d_cam = np.hstack([uv, np.ones((len(uv), 1))]) @ Kinv.T
    R_wc = view.camera.T_cam_from_world[:3, :3].T
    d = d_cam @ R_wc.T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return view.camera.center_world, d


def axis_line(
    views: Sequence[PoseView],
    x0: np.ndarray,
    config: AxisCenterConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, float, float] | None:
    """The instance's 3D axis line from its masks' long axes and the visible extent on it.

    Args:
        views: >= 2 views with (H, W) bool masks of one instance.
        x0: (3,) mm a rough centre: the line's origin is the point on it closest to x0.
        config: thresholds (default `AxisCenterConfig()`).
    Returns:
        (origin p0 (3,) mm, unit direction a (3,), lo, hi): the union over views of the mask
        pixels' positions p0 + s a (s in mm) spans [lo, hi]; None when a mask is not
        elongated enough or the planes are nearly parallel.
    """
    cfg = config or AxisCenterConfig()
    if len(views) < 2:
        return None
    x0 = np.asarray(x0, dtype=np.float64)
    normals, centres, pix = [], [], []
    for v in views:
        ax = _mask_axis(v, cfg.max_pixels)
        if ax is None or ax[2] < cfg.min_mask_elongation:
            return None
        uv, u, _ = ax
        m = uv.mean(axis=0)
        C, d = _rays(v, np.stack([m, m + 50.0 * u]))
        n = np.cross(d[0], d[1])
        normals.append(n / np.linalg.norm(n))
        centres.append(C)
        pix.append((v, uv))
    N = np.stack(normals)
    vals, vecs = np.linalg.eigh(N.T @ N)
    a = vecs[:, 0]  # direction most orthogonal to every plane normal
    # the planes must pin the line down: second-smallest eigenvalue ~ sin^2 of their spread
    if vals[1] < np.sin(np.radians(cfg.min_plane_angle_deg)) ** 2 / 2.0:
        return None
    # point on the line: least squares on the plane equations n.(X - C) = 0, closest to x0
    P_perp = np.eye(3) - np.outer(a, a)
    b = np.einsum("ij,ij->i", N, np.stack(centres)) - N @ (np.outer(a, a) @ x0)
    y, *_ = np.linalg.lstsq(N @ P_perp, b, rcond=None)
    p0 = P_perp @ y + np.outer(a, a) @ x0
    lo, hi = np.inf, -np.inf
    q = cfg.extent_quantile
    for v, uv in pix:
        C, d = _rays(v, uv)
        # closest point on the line p0 + s a to each ray C + t d
        w = C - p0
        da = d @ a
        denom = 1.0 - da**2
        ok = denom > 1e-4
        if not ok.any():
            return None
        s = (w @ a - da * (d @ w))[ok] / denom[ok]
        lo = min(lo, float(np.quantile(s, q)))
        hi = max(hi, float(np.quantile(s, 1.0 - q)))
    return p0, a, lo, hi


def depth_axis_line(
    views: Sequence[PoseView],
    x0: np.ndarray,
    config: AxisCenterConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, float, float] | None:
    """Like `axis_line`, from the views' masked depth: the principal axis of the pooled
    back-projected points (eroded masks, points far from a first fit dropped) and their
    extent along it. Returns None without `min_depth_points` valid points or when they are
    not elongated (sqrt(lambda1 / lambda2) < `min_mask_elongation`)."""
    cfg = config or AxisCenterConfig()
    pts = []
    kernel = np.ones((3, 3), np.uint8)
    for v in views:
        if v.depth is None:
            continue
        z = np.asarray(v.depth, dtype=np.float64)
        m = cv2.erode(np.asarray(v.mask, dtype=np.uint8), kernel).astype(bool) & (z > 0)
        ys, xs = np.nonzero(m)
        if xs.size == 0:
            continue
        if xs.size > cfg.max_pixels:
            idx = np.linspace(0, xs.size - 1, cfg.max_pixels).astype(np.int64)
            xs, ys = xs[idx], ys[idx]
        Xc = v.camera.backproject(np.stack([xs, ys], axis=1).astype(np.float64), z[ys, xs])
        T = v.camera.T_world_from_cam
        pts.append(Xc @ T[:3, :3].T + T[:3, 3])
    if not pts:
        return None
    P = np.concatenate(pts)
    if len(P) < cfg.min_depth_points:
        return None
    keep = np.ones(len(P), dtype=bool)
    for _ in range(2):  # fit, drop points far from the line (depth outliers), refit
        c = np.median(P[keep], axis=0)
        Q = P[keep] - c
        vals, vecs = np.linalg.eigh(Q.T @ Q / len(Q))
        a = vecs[:, 2]
        D = P - c
        r = np.linalg.norm(D - np.outer(D @ a, a), axis=1)
        keep = r <= max(3.0 * float(np.median(r[keep])), 1.0)
        if keep.sum() < cfg.min_depth_points:
            return None
    if np.sqrt(max(vals[2], 0.0) / max(vals[1], 1e-9)) < cfg.min_mask_elongation:
        return None
    x0 = np.asarray(x0, dtype=np.float64)
    p0 = c + float((x0 - c) @ a) * a
    s = (P[keep] - p0) @ a
    q = cfg.extent_quantile
    return p0, a, float(np.quantile(s, q)), float(np.quantile(s, 1.0 - q))


def axis_line_center(
    views: Sequence[PoseView],
    model_points: np.ndarray,
    x0: np.ndarray,
    config: AxisCenterConfig | None = None,
    use_depth: bool = True,
) -> np.ndarray | None:
    """Model-centroid position (3,) mm in the world from the masks' long axes (module doc).

    Args:
        views: >= 2 views with (H, W) bool masks of one instance.
        model_points: (N, 3) mm surface samples of the instrument (object frame).
        x0: (3,) mm a rough centre (e.g. triangulated from the mask centroids): its position
            along the axis is kept when the visible extents allow it, else moved to the
            nearest position they allow.
        config: thresholds (default `AxisCenterConfig()`).
        use_depth: where views have depth and the mask-axis planes decline (nearly parallel:
            the instrument's axis lies close to an epipolar plane), take the line and the
            visible extents from the masked depth back-projected to 3D (every view's visible
            surface, pooled) instead; less accurate than the planes where they work (the
            points lie on the visible surface, not the axis). The coarse stage passes its
            own (`CoarsePoseEstimator`, from `PipelineConfig.use_depth`).
    Returns:
        (3,) mm, or None when the instrument or a mask is not elongated enough, or the axis
        planes are nearly parallel.
    """
    cfg = config or AxisCenterConfig()
    _, s_min, s_max, model_elong = model_axis_extent(model_points)
    if model_elong < cfg.min_model_elongation:
        return None
    line = axis_line(views, x0, cfg)
    if line is None and use_depth and any(v.depth is not None for v in views):
        line = depth_axis_line(views, x0, cfg)
    if line is None:
        return None
    p0, a, lo, hi = line
    s0 = float((np.asarray(x0, dtype=np.float64) - p0) @ a)  # = 0 by construction of p0
    # the model's extent about its centroid must cover [lo, hi]: c + s_min <= lo and
    # c + s_max >= hi, or the same with the model turned end for end
    best = None
    for a_min, a_max in ((s_min, s_max), (-s_max, -s_min)):
        f_lo, f_hi = hi - a_max, lo - a_min
        if f_lo > f_hi:  # visible extent longer than the model (mask noise): its middle
            f_lo = f_hi = 0.5 * (f_lo + f_hi)
        s = min(max(s0, f_lo), f_hi)
        if best is None or abs(s - s0) < abs(best - s0):
            best = s
    assert best is not None
    return p0 + best * a
