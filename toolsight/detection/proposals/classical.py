"""Classical class-agnostic masklet proposals (no weights, plain OpenCV + NumPy/SciPy).

1. Foreground evidence per pixel, in units of its robust image-wide scale: the Lab distance
   (lightness down-weighted) to a local background, i.e. a median of the image over windows much
   wider than an instrument (the drape with its folds and shading; computed at 1/4 resolution),
   and with depth the height above the support plane (RANSAC on back-projected depth) minus its
   local median. Steel on a drape is low-saturation against a saturated background, a grip is
   coloured or dark: both stand out against the local drape colour even where depth is missing.
   A support region (the convex hull of the dominant background chroma, and with depth the
   pixels not far below the plane) keeps floor tiles and walls out; outside it the background
   is filled from the nearest support pixel so the drape border does not light up.
2. Candidates at several granularities (overlapping alternatives, like SAM's multi-granularity):
   - connected components of the evidence at several hysteresis levels and linking radii: an
     isolated instrument comes out whole, its coloured grip and thin steel shaft together;
   - a region hierarchy inside the foreground (selective-search style): base regions are
     foreground pixels joined across small colour steps; adjacent regions are merged greedily by
     weak shared boundary, similar mean colour, small size and (with depth) no depth step, and
     every merge is a candidate. It separates an instrument from the glove, pole or distractor
     it touches, which the components cannot;
   - a tight variant of each (pixels at >= `tight_ratio` of the local evidence maximum: about
     the half-maximum boundary, without the blur halo of high-contrast parts).
3. Filtering by pixel area and, with depth, metric extent (a plausible instrument is
   `min_extent_mm`..`max_extent_mm` long); a quality score (saliency of the mask against a ring
   around it, size, elongation); de-duplication by mask IoU; a cap.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from toolsight.config_checks import check_at_least, check_choice, check_positive, check_range
from toolsight.data.frameset import View
from toolsight.detection.descriptors.base import median_1d
from toolsight.detection.types import Masklet


@dataclass(frozen=True)
class ClassicalProposerConfig:
    """Settings of `ClassicalProposer` (defaults tuned on synthetic tuning seeds 1-99).

    Attributes:
        bg_downsample: the local background is computed at 1 / this resolution.
        bg_kernels_px: median window sizes of the local background, full-resolution pixels.
        bg_combine: "min" (default): a pixel's colour contrast is the smallest over the window
            sizes, so it must stand out at every scale (the inside of an arm or glove does not
            at the small one, an instrument lying on it still does); "max": the largest.
        lightness_weight: weight of Lab lightness relative to chroma in the colour contrast.
        levels: low hysteresis thresholds of the component candidates, in units of the
            evidence's robust scale; the first one also defines the hierarchy's foreground.
        hysteresis: a component is kept when it reaches `level * hysteresis` somewhere.
        tight_ratio: > 0 adds a tight variant of every candidate, keeping only its pixels whose
            evidence is at least this fraction of the 5x5 local maximum (cuts the blur halo of
            high-contrast parts, ~half-maximum boundary); 0 = off.
        link_radii_px: components closer than this are linked (0 = plain 8-connectivity).
        hierarchy: add the region-hierarchy candidates (else connected components only).
        base_edge_thresh: neighbouring foreground pixels whose (smoothed, weighted) Lab step is
            below this start in the same base region of the hierarchy (uint8 Lab units).
        min_base_area_px: base regions smaller than this join a neighbour before merging.
        hierarchy_weights: weights of the merge similarity terms (weak boundary, similar
            colour, small size, no depth step).
        edge_sigma: mean Lab step across a boundary at which it counts as an edge.
        colour_sigma: distance of mean Lab colours at which two regions count as different.
        depth_step_mm: mean depth step across a boundary at which it counts as a step, mm.
        min_area_px: smallest masklet, pixels.
        max_area_frac: largest masklet, fraction of the image.
        min_extent_mm, max_extent_mm: with depth, masklets whose metric extent (bbox diagonal
            at their median depth) is outside this range are dropped, mm.
        min_score: masklets with a lower quality score are dropped.
        dedup_iou: a masklet overlapping a better-scored one by more than this IoU is dropped.
        max_masklets: cap on the masklets returned per view.
        support_region: restrict masklets to the support region (drape / table).
        min_support_frac: the colour support region is used only when the dominant background
            chroma covers at least this fraction of the image.
        depth_weight: weight of the height evidence relative to the colour evidence.
        min_height_sigma_mm: floor on the robust height noise scale, mm.
        below_plane_mm: with depth, pixels more than this below the support plane are outside
            the support region (floor, walls), mm.
        plane_iters: RANSAC hypotheses for the support plane.
        plane_tol_mm: RANSAC inlier distance at 1 m, mm (grows with z squared).
        seed: seed of the RANSAC sampler (proposals are deterministic for a given seed).
    """

    bg_downsample: int = 4
    bg_kernels_px: tuple[int, ...] = (61, 121)
    lightness_weight: float = 0.6
    bg_combine: str = "min"
    levels: tuple[float, ...] = (3.0, 4.5, 6.5)
    hysteresis: float = 1.8
    link_radii_px: tuple[int, ...] = (0,)
    tight_ratio: float = 0.3
    hierarchy: bool = True
    base_edge_thresh: float = 4.0
    min_base_area_px: int = 12
    hierarchy_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    edge_sigma: float = 12.0
    colour_sigma: float = 15.0
    depth_step_mm: float = 15.0
    min_area_px: int = 20
    max_area_frac: float = 0.2
    min_extent_mm: float = 8.0
    max_extent_mm: float = 450.0
    min_score: float = 0.05
    dedup_iou: float = 0.9
    max_masklets: int = 100
    support_region: bool = True
    min_support_frac: float = 0.2
    depth_weight: float = 1.0
    min_height_sigma_mm: float = 1.5
    below_plane_mm: float = 40.0
    plane_iters: int = 64
    plane_tol_mm: float = 8.0
    seed: int = 0

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"{name} must be {why}, got {getattr(self, name)!r}")

        check_at_least(self, 1, "bg_downsample")
        if not self.bg_kernels_px or min(self.bg_kernels_px) < 3:
            raise bad("bg_kernels_px", "window sizes >= 3")
        if not self.levels or min(self.levels) <= 0:
            raise bad("levels", "positive thresholds")
        check_at_least(self, 1, "hysteresis")
        check_choice(self, "bg_combine", ("min", "max"))
        check_range(self, "tight_ratio", lo=0, hi=1, hi_open=True)
        if not self.link_radii_px or min(self.link_radii_px) < 0:
            raise bad("link_radii_px", "radii >= 0")
        check_positive(self, "base_edge_thresh")
        if len(self.hierarchy_weights) != 4 or min(self.hierarchy_weights) < 0:
            raise bad("hierarchy_weights", "4 non-negative weights")
        if sum(self.hierarchy_weights) <= 0:
            raise bad("hierarchy_weights", "not all zero")
        check_positive(self, "edge_sigma", "colour_sigma", "depth_step_mm", "lightness_weight")
        check_at_least(self, 1, "min_area_px")
        check_range(self, "max_area_frac", lo=0, hi=1, lo_open=True)
        if not 0.0 <= self.min_extent_mm < self.max_extent_mm:
            raise bad("max_extent_mm", "> min_extent_mm >= 0")
        check_range(self, "min_score", lo=0, hi=1, hi_open=True)
        check_range(self, "dedup_iou", lo=0, hi=1, lo_open=True)
        check_at_least(self, 1, "max_masklets", "plane_iters")


@dataclass
class _Cand:
    """A candidate masklet: a bbox-local (h, w) bool mask at pixel (x, y), or a hierarchy node
    whose mask is built on demand (`node` in `hier`, bbox `shape_hw`)."""

    x: int
    y: int
    mask_: np.ndarray | None
    area: int
    shape_hw: tuple[int, int]
    z_mm: float | None = None
    score: float = 0.0
    hier: _Hierarchy | None = None
    node: int = 0

    @property
    def mask(self) -> np.ndarray:
        if self.mask_ is None:
            assert self.hier is not None
            h, w = self.shape_hw
            sub = self.hier.labels[self.y : self.y + h, self.x : self.x + w]
            self.mask_ = self.hier.member(self.node)[sub]
        return self.mask_


@dataclass
class _Evidence:
    ev: np.ndarray  # (H, W) float32 foreground evidence, robust units, 0 outside the support
    lab: np.ndarray  # (H, W, 3) float32 Lab (uint8 scale), lightness weighted
    depth: np.ndarray | None  # (H, W) float32 mm, 0 = missing
    tight: np.ndarray | None  # (H, W) uint8 1 where ev >= tight_ratio * 5x5 max(ev), or None


# --- evidence ------------------------------------------------------------------------------


def _odd(k: float) -> int:
    k = max(int(round(k)), 3)
    return k if k % 2 == 1 else k + 1


def _local_median(
    img8: np.ndarray, kernel_px: int, down: int, support: np.ndarray | None = None
) -> np.ndarray:
    """Median of a uint8 image (H, W[, C]) over ~`kernel_px` windows, computed at 1/`down`
    scale and upsampled back, float32 of the input's shape. Pixels outside `support` ((H, W)
    bool) are first replaced by their nearest support pixel, so no other surface leaks in."""
    h, w = img8.shape[:2]
    sw, sh = max(w // down, 1), max(h // down, 1)
    small = cv2.resize(img8, (sw, sh), interpolation=cv2.INTER_AREA)
    if support is not None:
        s_small = cv2.resize(support.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_NEAREST)
        if 0 < int(s_small.sum()) < s_small.size:
            _, lab = cv2.distanceTransformWithLabels(
                1 - s_small, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL
            )
            src = np.flatnonzero(s_small.ravel())  # label k = k-th zero pixel in raster order
            flat = small.reshape(sh * sw, -1)
            small = flat[src[np.asarray(lab, np.intp).ravel() - 1]].reshape(small.shape)
    side = min(sw, sh)
    k = min(_odd(kernel_px / down), _odd(side - 2)) if side > 4 else 3
    med = cv2.medianBlur(np.ascontiguousarray(small), k)
    out = cv2.resize(med, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.asarray(out, dtype=np.float32)


def _colour_evidence(
    lab8: np.ndarray, labw: np.ndarray, support: np.ndarray | None, cfg: ClassicalProposerConfig
) -> np.ndarray:
    """(H, W) float32 weighted-Lab distance to the local background (smallest or largest over
    the window sizes, `bg_combine`), divided by its image median."""
    weights = (cfg.lightness_weight, 1.0, 1.0, 0.0)
    ones = np.ones((1, 3), np.float32)
    best: np.ndarray | None = None
    for k in cfg.bg_kernels_px:
        bg = cv2.multiply(_local_median(lab8, k, cfg.bg_downsample, support), weights)
        d = cv2.subtract(labw, bg)
        d = cv2.sqrt(cv2.transform(cv2.multiply(d, d), ones))
        best = (
            d
            if best is None
            else (cv2.min(best, d) if cfg.bg_combine == "min" else cv2.max(best, d))
        )
    assert best is not None
    scale = max(float(np.median(best[::2, ::2])), 1.0)
    return np.asarray(best, dtype=np.float32) / np.float32(scale)


def _colour_support(lab8: np.ndarray, cfg: ClassicalProposerConfig) -> np.ndarray | None:
    """(H, W) bool convex hull of the large regions of the dominant chroma (the drape), or
    None when they cover less than `min_support_frac` of the image (found at 1/2 resolution)."""
    h, w = lab8.shape[:2]
    half = lab8[::2, ::2]
    ab = half[::2, ::2, 1:].reshape(-1, 2).astype(np.int64) // 4
    counts = np.bincount(ab[:, 0] * 64 + ab[:, 1], minlength=64 * 64).reshape(64, 64)
    hist = cv2.GaussianBlur(counts.astype(np.float32), (5, 5), 1.0)
    a0, b0 = np.unravel_index(int(np.argmax(hist)), hist.shape)
    dab = half[..., 1:].astype(np.float32) - np.array([a0 * 4 + 2.0, b0 * 4 + 2.0], np.float32)
    near_raw = (cv2.magnitude(dab[..., 0], dab[..., 1]) < 10.0).astype(np.uint8)
    near = cv2.morphologyEx(near_raw, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(near, connectivity=8)
    if n <= 1:
        return None
    areas = stats[:, cv2.CC_STAT_AREA].copy()
    areas[0] = 0
    if areas.sum() < cfg.min_support_frac * near.size:
        return None
    # the drape may be cut into pieces by poles or arms: hull of all its large pieces
    big = areas >= max(0.2 * areas.max(), 0.01 * near.size)
    cnts, _ = cv2.findContours(
        big[np.asarray(labels, np.intp)].astype(np.uint8),
        cv2.RETR_EXTERNAL,
        cv2.CHAIN_APPROX_SIMPLE,
    )
    hull = cv2.convexHull(np.concatenate(cnts, axis=0)) * 2 + 1  # half-res pixel -> full res
    out = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(out, hull.astype(np.int32), 1)
    return out > 0


def fit_plane_ransac(
    pts: np.ndarray, rng: np.random.Generator, iters: int = 64, tol_at_1m_mm: float = 8.0
) -> np.ndarray | None:
    """Dominant plane of (N, 3) camera-frame points (mm) by RANSAC + least squares on the
    inliers (inlier distance `tol_at_1m_mm * (z / 1 m)^2 + 1` mm, i.e. depth noise).

    Returns (4,) float64 (n, d) with unit n and n.x + d = 0, oriented so that the camera
    centre (origin) is on the positive side; None when there are fewer than 50 points."""
    n = len(pts)
    if n < 50:
        return None
    tol = tol_at_1m_mm * (pts[:, 2] / 1000.0) ** 2 + 1.0
    best_inl = -1
    best: np.ndarray | None = None
    abc = rng.integers(0, n, size=(iters, 3))
    # all hypotheses' normals at once (the same arithmetic as np.cross per hypothesis)
    u = pts[abc[:, 1]] - pts[abc[:, 0]]
    v = pts[abc[:, 2]] - pts[abc[:, 0]]
    normals = np.stack(
        [
            u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1],
            u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
            u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0],
        ],
        axis=1,
    )
    for (a, _, _), nrm in zip(abc, normals, strict=True):
        s = float(np.linalg.norm(nrm))
        if s < 1e-6:
            continue
        nrm = nrm / s
        inl = int(np.count_nonzero(np.abs(pts @ nrm - nrm @ pts[a]) < tol))
        if inl > best_inl:
            best_inl = inl
            best = np.append(nrm, -nrm @ pts[a])
    if best is None:
        return None
    inliers = np.abs(pts @ best[:3] + best[3]) < tol
    if inliers.sum() >= 3:
        q = pts[inliers]
        c = q.mean(axis=0)
        nrm = np.linalg.svd(q - c, full_matrices=False)[2][2]
        best = np.append(nrm, -nrm @ c)
    return -best if best[3] < 0 else best


def _depth_evidence(
    view: View, cfg: ClassicalProposerConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(height evidence (H, W) float32 in robust units, 0 where depth is missing; valid depth
    (H, W) bool; height above the support plane (H, W) float32 mm, 0 where missing), or None
    without usable depth."""
    if view.depth is None:
        return None
    d = np.asarray(view.depth, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    if np.count_nonzero(valid) < 500:
        return None
    h, w = d.shape
    K = view.camera.K
    ys, xs = np.mgrid[0:h:4, 0:w:4]
    zs = d[::4, ::4]
    ok = valid[::4, ::4]
    xs, ys, zs = xs[ok], ys[ok], zs[ok]
    pts = np.stack(
        [(xs - K[0, 2]) * zs / K[0, 0], (ys - K[1, 2]) * zs / K[1, 1], zs], axis=1
    ).astype(np.float64)
    if len(pts) > 4000:
        pts = pts[rng.choice(len(pts), 4000, replace=False)]
    plane = fit_plane_ransac(pts, rng, cfg.plane_iters, cfg.plane_tol_mm)
    if plane is None:
        return None
    u = ((np.arange(w) - K[0, 2]) / K[0, 0]).astype(np.float32)
    v = ((np.arange(h) - K[1, 2]) / K[1, 1]).astype(np.float32)
    ray_dot = plane[0] * u[None, :] + plane[1] * v[:, None] + np.float32(plane[2])
    height = (d * ray_dot + np.float32(plane[3])).astype(np.float32)  # + towards the camera
    height[~valid] = 0.0
    h8 = np.clip(height + 64.0, 0, 255).astype(np.uint8)
    above = valid & (height > -cfg.below_plane_mm)
    local = _local_median(h8, max(cfg.bg_kernels_px), cfg.bg_downsample, above) - 64.0
    hl = height - local
    hl[~valid] = 0.0
    sub = hl[::2, ::2][valid[::2, ::2]]
    sigma = 1.4826 * float(np.median(np.abs(sub))) if sub.size else 0.0
    sigma = max(sigma, cfg.min_height_sigma_mm)
    return (np.maximum(hl, 0.0) / sigma).astype(np.float32), valid, height


# --- region hierarchy ----------------------------------------------------------------------


@dataclass
class _Pairs:
    """8-neighbour pairs of foreground pixels, as positions (a, b) in the foreground vector,
    with their weighted-Lab step, absolute depth step (mm; 0 where a depth is missing) and
    whether both depths are valid (0/1)."""

    a: np.ndarray
    b: np.ndarray
    dlab: np.ndarray
    dz: np.ndarray
    vz: np.ndarray

    @classmethod
    def build(
        cls, fg_idx: np.ndarray, shape: tuple[int, int], lab: np.ndarray, depth: np.ndarray | None
    ) -> _Pairs:
        h, w = shape
        pos = np.full(h * w, -1, np.int64)
        pos[fg_idx] = np.arange(len(fg_idx))
        col = fg_idx % w
        here = np.arange(len(fg_idx))
        pa, pb = [], []
        for off, col_ok in ((1, col < w - 1), (w, None), (w + 1, col < w - 1), (w - 1, col > 0)):
            nb = fg_idx + off
            ok = nb < h * w if col_ok is None else (nb < h * w) & col_ok
            q = pos[nb[ok]]
            keep = q >= 0
            pa.append(here[ok][keep])
            pb.append(q[keep])
        a, b = np.concatenate(pa), np.concatenate(pb)
        dlab = np.sqrt(_pair_sqdist(lab, fg_idx, a, b)).astype(np.float64)
        if depth is not None:
            z = depth.ravel()[fg_idx]
            za, zb = z[a], z[b]
            vz = ((za > 0) & (zb > 0)).astype(np.float64)
            dz = np.abs(za - zb).astype(np.float64) * vz
        else:
            dz = vz = np.zeros(len(a))
        return cls(a, b, dlab, dz, vz)


def _pair_sqdist(img: np.ndarray, fg_idx: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distance between the (H, W, C) image values of foreground pixels a and b
    (positions in `fg_idx`), float32 (per-channel 1-D gathers: much faster than row gathers)."""
    flat = img.reshape(-1, img.shape[2])
    out = np.zeros(len(a), np.float32)
    for c in range(img.shape[2]):
        v = flat[fg_idx, c]
        d = v[a] - v[b]
        out += d * d
    return out


def _rag(labels: np.ndarray, n: int, pairs: _Pairs) -> tuple[np.ndarray, ...]:
    """Region adjacency of region labels (1..n) of the foreground pixels.

    Returns (i, j, count, sum_dlab, sum_dz, count_z): 1-D arrays over adjacent region pairs
    i < j: neighbouring pixel pairs, their summed Lab step and, where both depths are valid,
    their summed depth step (mm) and count."""
    ra, rb = labels[pairs.a], labels[pairs.b]
    m = ra != rb
    ra, rb = ra[m].astype(np.int64), rb[m].astype(np.int64)
    if len(ra) == 0:
        e = np.zeros(0)
        return e.astype(np.int64), e.astype(np.int64), e, e, e, e
    lo, hi = np.minimum(ra, rb), np.maximum(ra, rb)
    uk, inv = np.unique(lo * (n + 1) + hi, return_inverse=True)
    cnt = np.bincount(inv).astype(np.float64)
    sdl = np.bincount(inv, weights=pairs.dlab[m])
    sdz = np.bincount(inv, weights=pairs.dz[m])
    cz = np.bincount(inv, weights=pairs.vz[m])
    return uk // (n + 1), uk % (n + 1), cnt, sdl, sdz, cz


def _absorb_specks(
    labels: np.ndarray, n: int, pairs: _Pairs, min_area: int, passes: int = 3
) -> tuple[np.ndarray, int]:
    """Regions smaller than `min_area` join the neighbour across their weakest boundary
    (vectorised, a few passes). Returns (labels, n) relabelled to 1..n."""
    for _ in range(passes):
        area = np.bincount(labels, minlength=n + 1)
        small = area < min_area
        small[0] = False
        if not small.any():
            break
        pi, pj, cnt, sdl, _, _ = _rag(labels, n, pairs)
        if len(pi) == 0:
            break
        cost = np.concatenate([sdl / cnt, sdl / cnt]) - 1e-3 * np.concatenate([cnt, cnt])
        src, dst = np.concatenate([pi, pj]), np.concatenate([pj, pi])
        sel = small[src] & ~small[dst]
        if not sel.any():
            sel = small[src] & (area[dst] > area[src])
            if not sel.any():
                break
        src, dst, cost = src[sel], dst[sel], cost[sel]
        order = np.lexsort((cost, src))
        src, dst = src[order], dst[order]
        first = np.ones(len(src), bool)
        first[1:] = src[1:] != src[:-1]
        mapping = np.arange(n + 1)
        mapping[src[first]] = dst[first]
        labels = mapping[labels]
    used = np.bincount(labels, minlength=n + 1) > 0
    used[0] = False
    compact = np.cumsum(used).astype(np.int32)
    return compact[labels], int(used.sum())


class _Hierarchy:
    """Greedy merging of adjacent base regions, most similar pair first (selective search,
    Uijlings et al. 2013, with boundary strength as in Felzenszwalb-Huttenlocher).

    Node ids: 1..n the base regions, then one node per merge. Per node: area (px), mean
    weighted Lab colour, component id, children, bbox and similarity at birth / death."""

    def __init__(
        self,
        labels_img: np.ndarray,
        labels: np.ndarray,
        n: int,
        fg_idx: np.ndarray,
        lab: np.ndarray,
        depth: np.ndarray | None,
        comp: np.ndarray,
        comp_area: np.ndarray,
        pairs: _Pairs,
        cfg: ClassicalProposerConfig,
    ) -> None:
        self.cfg = cfg
        self.labels = labels_img  # (H, W) int32 base-region ids, 0 = background
        self.n_base = n
        w = labels_img.shape[1]
        cnt = np.bincount(labels, minlength=n + 1).astype(np.float64)
        labf = lab.reshape(-1, 3)[fg_idx]
        mean = (
            np.stack(
                [np.bincount(labels, weights=labf[:, c], minlength=n + 1) for c in range(3)], 1
            )
            / np.maximum(cnt, 1.0)[:, None]
        )
        self.area: list[float] = cnt.tolist()
        self.mean: list[tuple[float, float, float]] = [(m[0], m[1], m[2]) for m in mean.tolist()]
        region_comp = np.zeros(n + 1, np.int64)
        region_comp[labels] = comp
        self.comp: list[int] = region_comp.tolist()
        self.comp_area = comp_area.astype(np.float64)
        order = np.argsort(labels, kind="stable")
        sl = labels[order]
        starts = np.flatnonzero(np.r_[True, sl[1:] != sl[:-1]])
        ys, xs = fg_idx[order] // w, fg_idx[order] % w
        box = np.zeros((n + 1, 4), np.int64)
        present = sl[starts]
        box[present, 0] = np.minimum.reduceat(xs, starts)
        box[present, 1] = np.minimum.reduceat(ys, starts)
        box[present, 2] = np.maximum.reduceat(xs, starts) + 1
        box[present, 3] = np.maximum.reduceat(ys, starts) + 1
        self.box: list[tuple[int, int, int, int]] = [tuple(b) for b in box.tolist()]  # type: ignore[misc]
        zsum = np.zeros(n + 1)
        zcnt = np.zeros(n + 1)
        if depth is not None:
            z = depth.ravel()[fg_idx]
            ok = z > 0
            zsum = np.bincount(labels[ok], weights=z[ok], minlength=n + 1).astype(np.float64)
            zcnt = np.bincount(labels[ok], minlength=n + 1).astype(np.float64)
        self.zs: list[float] = zsum.tolist()  # summed valid depth (mm) and its count per node
        self.zc: list[float] = zcnt.tolist()
        self.children: list[tuple[int, int] | None] = [None] * (n + 1)
        self.birth: list[float] = [1.0] * (n + 1)
        self.death: list[float] = [0.0] * (n + 1)
        self.alive: list[bool] = [True] * (n + 1)
        self.adj: list[dict[int, list[float]]] = [{} for _ in range(n + 1)]
        pi, pj, pc, sdl, sdz, cz = _rag(labels, n, pairs)
        for i, j, c, s1, s2, s3 in zip(
            pi.tolist(),
            pj.tolist(),
            pc.tolist(),
            sdl.tolist(),
            sdz.tolist(),
            cz.tolist(),
            strict=True,
        ):
            st = [c, s1, s2, s3]
            self.adj[i][j] = st
            self.adj[j][i] = st
        we, wc, ws, wd = cfg.hierarchy_weights
        self._w = (we, wc, ws, wd, we + wc + ws + wd)
        self._member_cache: dict[int, np.ndarray] = {}

    def similarity(self, i: int, j: int) -> float:
        """Merge similarity in [0, 1] of adjacent nodes i, j."""
        cfg = self.cfg
        cnt, sdl, sdz, cz = self.adj[i][j]
        we, wc, ws, wd, wsum = self._w
        s = we * math.exp(-(sdl / cnt) / cfg.edge_sigma)
        if wc:
            (l1, a1, b1), (l2, a2, b2) = self.mean[i], self.mean[j]
            d2 = (l1 - l2) ** 2 + (a1 - a2) ** 2 + (b1 - b2) ** 2
            s += wc * math.exp(-d2 / (2.0 * cfg.colour_sigma**2))
        s += ws * (1.0 - (self.area[i] + self.area[j]) / self.comp_area[self.comp[i]])
        if wd:
            s += wd * (math.exp(-(sdz / cz) / cfg.depth_step_mm) if cz > 0 else 0.5)
        return s / wsum

    def run(self) -> None:
        heap = [
            (-self.similarity(i, j), i, j)
            for i in range(1, len(self.adj))
            for j in self.adj[i]
            if j > i
        ]
        heapq.heapify(heap)
        while heap:
            s, i, j = heapq.heappop(heap)
            if not (self.alive[i] and self.alive[j]):
                continue
            new = len(self.area)
            ai, aj = self.area[i], self.area[j]
            bi, bj = self.box[i], self.box[j]
            self.area.append(ai + aj)
            mi, mj = self.mean[i], self.mean[j]
            self.mean.append(
                (
                    (mi[0] * ai + mj[0] * aj) / (ai + aj),
                    (mi[1] * ai + mj[1] * aj) / (ai + aj),
                    (mi[2] * ai + mj[2] * aj) / (ai + aj),
                )
            )
            self.comp.append(self.comp[i])
            self.box.append(
                (min(bi[0], bj[0]), min(bi[1], bj[1]), max(bi[2], bj[2]), max(bi[3], bj[3]))
            )
            self.zs.append(self.zs[i] + self.zs[j])
            self.zc.append(self.zc[i] + self.zc[j])
            self.children.append((i, j))
            self.birth.append(-s)
            self.death.append(0.0)
            self.alive.append(True)
            self.alive[i] = self.alive[j] = False
            self.death[i] = self.death[j] = -s
            nb: dict[int, list[float]] = {}
            for src in (i, j):
                for q, st in self.adj[src].items():
                    if q == i or q == j:
                        continue
                    del self.adj[q][src]
                    old = nb.get(q)
                    nb[q] = list(st) if old is None else [x + y for x, y in zip(old, st)]  # noqa: B905
                self.adj[src] = {}
            self.adj.append(nb)
            for q, st in nb.items():
                self.adj[q][new] = st
                heapq.heappush(heap, (-self.similarity(new, q), q, new))

    def member(self, node: int) -> np.ndarray:
        """(n_base + 1,) bool: which base regions make up `node`."""
        m = self._member_cache.get(node)
        if m is None:
            m = np.zeros(self.n_base + 1, bool)
            stack = [node]
            while stack:
                x = stack.pop()
                ch = self.children[x]
                if ch is None:
                    m[x] = True
                else:
                    stack.extend(ch)
            self._member_cache[node] = m
        return m


# --- proposer ------------------------------------------------------------------------------


def _mean32(x: np.ndarray) -> float:
    """`float(x.mean())` of a non-empty float32 array (float32 sum, float64 division, float32
    result, as numpy's mean), without its per-call overhead."""
    return float(np.float32(float(x.sum()) / x.size))


def _quality(c: _Cand, ev: np.ndarray) -> float:
    """Proposal quality in (0, 1): saliency of the mask against a 2-pixel ring around it (mean
    evidence inside / outside), with larger and more elongated masks first (a hand-set
    logistic of log saliency + 0.5 log area + 0.3 log elongation)."""
    H, W = ev.shape
    hh, ww = c.shape_hw
    x0, y0 = max(c.x - 2, 0), max(c.y - 2, 0)
    x1, y1 = min(c.x + ww + 2, W), min(c.y + hh + 2, H)
    m = np.zeros((y1 - y0, x1 - x0), np.uint8)
    m[c.y - y0 : c.y - y0 + hh, c.x - x0 : c.x - x0 + ww] = c.mask
    e = ev[y0:y1, x0:x1]
    inside = m > 0
    ring = (cv2.dilate(m, np.ones((5, 5), np.uint8)) > 0) & ~inside
    inner = _mean32(e[inside])
    outer = _mean32(e[ring]) if ring.any() else 0.0
    mo = cv2.moments(m, binaryImage=True)
    area = max(mo["m00"], 1.0)
    mu20, mu02, mu11 = mo["mu20"] / area, mo["mu02"] / area, mo["mu11"] / area
    root = math.sqrt(max((mu20 - mu02) ** 2 + 4.0 * mu11**2, 0.0))
    lam1 = max((mu20 + mu02 + root) / 2.0, 0.25)
    lam2 = max((mu20 + mu02 - root) / 2.0, 0.25)
    x = (
        math.log(max(inner, 1e-3) / (outer + 1.0))
        + 0.5 * math.log(area)
        + 0.15 * math.log(lam1 / lam2)
    )
    return 1.0 / (1.0 + math.exp(-2.0 * (x - 4.0)))


class ClassicalProposer:
    """Class-agnostic masklets from RGB, plus depth when the view has it (module docstring).

    Args:
        config: settings; None = defaults.
    """

    name = "classical"

    def __init__(self, config: ClassicalProposerConfig | None = None) -> None:
        if config is not None and not isinstance(config, ClassicalProposerConfig):
            raise ValueError(f"config must be a ClassicalProposerConfig, got {type(config)}")
        self.config = config or ClassicalProposerConfig()

    def evidence(self, view: View) -> np.ndarray:
        """(H, W) float32 foreground evidence of `view` in robust-scale units, 0 outside the
        support region (for inspection; `propose` thresholds it)."""
        return self._evidence(view, np.random.default_rng(self.config.seed)).ev

    def propose(self, view: View) -> list[Masklet]:
        """Masklets of `view`: full-size masks, proposal quality `score` in (0, 1), sorted by
        descending score, at most `max_masklets`, possibly overlapping; [] when nothing stands
        out (e.g. a uniform image)."""
        cfg = self.config
        rng = np.random.default_rng(cfg.seed)
        e = self._evidence(view, rng)
        h, w = e.ev.shape
        cands = self._components(e.ev, e.depth, e.tight)
        if cfg.hierarchy:
            cands += self._hierarchy(e)
        seen: set[tuple[int, int, int, int, int]] = set()
        unique = []
        for c in self._filter_metric(cands, view):  # identical masks from several levels
            key = (c.x, c.y, c.shape_hw[0], c.shape_hw[1], c.area)
            if key not in seen:
                seen.add(key)
                unique.append(c)
        cands = unique
        for c in cands:
            c.score = _quality(c, e.ev)
        kept = self._dedup([c for c in cands if c.score >= cfg.min_score])
        out: list[Masklet] = []
        for c in kept:
            full = np.zeros((h, w), bool)
            hh, ww = c.shape_hw
            full[c.y : c.y + hh, c.x : c.x + ww] = c.mask
            out.append(Masklet(view.cam_id, full, (c.x, c.y, ww, hh), float(c.score)))
        return out

    def _evidence(self, view: View, rng: np.random.Generator) -> _Evidence:
        cfg = self.config
        lab8 = cv2.cvtColor(view.rgb, cv2.COLOR_RGB2LAB)
        labw = cv2.multiply(lab8.astype(np.float32), (cfg.lightness_weight, 1.0, 1.0, 0.0))
        support: np.ndarray | None = None
        dep = _depth_evidence(view, cfg, rng)
        depth = None
        if dep is not None:
            depth = np.where(dep[1], np.asarray(view.depth, np.float32), np.float32(0.0))
            if cfg.support_region:
                support = ~dep[1] | (dep[2] > -cfg.below_plane_mm)
        if cfg.support_region:
            hull = _colour_support(lab8, cfg)
            if hull is not None:
                support = hull if support is None else support & hull
        ev = _colour_evidence(lab8, labw, support, cfg)
        if dep is not None:
            ev = cv2.max(ev, dep[0] * np.float32(cfg.depth_weight))
        if support is not None:
            ev[~support] = 0.0
        tight = None
        if cfg.tight_ratio > 0:
            peak = cv2.dilate(ev, np.ones((5, 5), np.uint8))
            tight = (ev >= np.float32(cfg.tight_ratio) * peak).astype(np.uint8)
        return _Evidence(ev, labw, depth, tight)

    def _components(
        self, ev: np.ndarray, depth: np.ndarray | None, tight_px: np.ndarray | None
    ) -> list[_Cand]:
        """Connected components of ev > level (linked over `link_radii_px`) that reach
        level * hysteresis somewhere; their pixels are those above the level."""
        cfg = self.config
        h, w = ev.shape
        max_area = cfg.max_area_frac * h * w
        cands: list[_Cand] = []
        variants: list[tuple[float, bool]] = [(t, False) for t in cfg.levels]
        if tight_px is not None:
            variants += [(t, True) for t in cfg.levels]
        for t, tight in variants:
            low = (ev > t).astype(np.uint8)
            high = ev > t * cfg.hysteresis
            if tight:
                assert tight_px is not None
                low &= tight_px
            for r in cfg.link_radii_px:
                lk: np.ndarray = low
                if r > 0:
                    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
                    lk = cv2.morphologyEx(low, cv2.MORPH_CLOSE, ker)
                n, labels, stats, _ = cv2.connectedComponentsWithStats(lk, connectivity=8)
                if n <= 1:
                    continue
                ok = np.bincount(labels[high], minlength=n) > 0
                ok[0] = False
                ok &= stats[:, cv2.CC_STAT_AREA] >= cfg.min_area_px
                for i in np.flatnonzero(ok):
                    x, y, bw, bh, _ = (int(v) for v in stats[i])
                    sub = (labels[y : y + bh, x : x + bw] == i) & (low[y : y + bh, x : x + bw] > 0)
                    area = int(np.count_nonzero(sub))
                    if area < cfg.min_area_px or area > max_area:
                        continue
                    if r > 0:  # the linked component's box can exceed its own pixels
                        rows, cols = np.flatnonzero(sub.any(1)), np.flatnonzero(sub.any(0))
                        y, x = y + int(rows[0]), x + int(cols[0])
                        sub = sub[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
                        bh, bw = sub.shape
                    z = None
                    if depth is not None:
                        zs = depth[y : y + bh, x : x + bw][sub]
                        zs = zs[zs > 0]
                        z = median_1d(zs) if zs.size >= 5 else None
                    cands.append(_Cand(x, y, sub, area, (bh, bw), z))
        return cands

    def _hierarchy(self, e: _Evidence) -> list[_Cand]:
        """Every node of the region hierarchy of the foreground (ev > levels[0], hysteresis)
        whose area is in range, except a child nearly as large as its parent."""
        cfg = self.config
        h, w = e.ev.shape
        t = cfg.levels[0]
        ncomp, comp, stats, _ = cv2.connectedComponentsWithStats(
            (e.ev > t).astype(np.uint8), connectivity=8
        )
        if ncomp <= 1:
            return []
        strong = np.bincount(comp[e.ev > t * cfg.hysteresis], minlength=ncomp) > 0
        strong[0] = False
        strong &= stats[:, cv2.CC_STAT_AREA] >= cfg.min_area_px
        comp_flat = np.asarray(comp, np.intp).ravel()
        fg_idx = np.flatnonzero(strong[comp_flat])
        if len(fg_idx) == 0:
            return []
        pairs = _Pairs.build(fg_idx, (h, w), e.lab, e.depth)
        # base regions: foreground pixels joined across small (smoothed) colour steps
        sm = cv2.GaussianBlur(e.lab, (3, 3), 0.8)
        same = _pair_sqdist(sm, fg_idx, pairs.a, pairs.b) < cfg.base_edge_thresh**2
        nfg = len(fg_idx)
        graph = coo_matrix(
            (np.ones(int(same.sum()), np.int8), (pairs.a[same], pairs.b[same])), shape=(nfg, nfg)
        )
        n, base = connected_components(graph, directed=False)
        labels, n = _absorb_specks(base.astype(np.int64) + 1, n, pairs, cfg.min_base_area_px)
        labels_img = np.zeros(h * w, np.int32)
        labels_img[fg_idx] = labels
        hier = _Hierarchy(
            labels_img.reshape(h, w),
            labels,
            n,
            fg_idx,
            e.lab,
            e.depth,
            comp_flat[fg_idx],
            stats[:, cv2.CC_STAT_AREA],
            pairs,
            cfg,
        )
        hier.run()
        nodes = len(hier.area)
        redundant = np.zeros(nodes, bool)
        for i in range(n + 1, nodes):
            ch = hier.children[i]
            assert ch is not None
            for c in ch:  # nearly the same mask as its parent: keep the parent
                if hier.area[c] > cfg.dedup_iou * hier.area[i]:
                    redundant[c] = True
        max_area = cfg.max_area_frac * h * w
        tight = e.tight
        cands: list[_Cand] = []
        for i in range(1, nodes):
            area = hier.area[i]
            if redundant[i] or area < cfg.min_area_px or area > max_area:
                continue
            x0, y0, x1, y1 = hier.box[i]
            z = hier.zs[i] / hier.zc[i] if hier.zc[i] >= 5 else None
            cands.append(_Cand(x0, y0, None, int(area), (y1 - y0, x1 - x0), z, hier=hier, node=i))
            if tight is not None:
                m = hier.member(i)[hier.labels[y0:y1, x0:x1]] & (tight[y0:y1, x0:x1] > 0)
                t_area = int(np.count_nonzero(m))
                if cfg.min_area_px <= t_area < 0.97 * area:
                    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
                    m = m[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
                    tx, ty = x0 + int(cols[0]), y0 + int(rows[0])
                    cands.append(_Cand(tx, ty, m, t_area, (m.shape[0], m.shape[1]), z))
        return cands

    def _filter_metric(self, cands: list[_Cand], view: View) -> list[_Cand]:
        """Drop candidates whose metric extent (bbox diagonal at their depth) is implausible."""
        if view.depth is None:
            return cands
        f = float(np.sqrt(view.camera.K[0, 0] * view.camera.K[1, 1]))
        lo, hi = self.config.min_extent_mm, self.config.max_extent_mm
        out = []
        for c in cands:
            if c.z_mm is not None:
                extent = float(np.hypot(*c.shape_hw)) * c.z_mm / f
                if not lo <= extent <= hi:
                    continue
            out.append(c)
        return out

    def _dedup(self, cands: list[_Cand]) -> list[_Cand]:
        """Greedy by descending score: drop a candidate whose mask IoU with a kept one exceeds
        `dedup_iou`; stop at `max_masklets`."""
        cfg = self.config
        order = sorted(range(len(cands)), key=lambda i: (-cands[i].score, i))
        kept: list[_Cand] = []
        for i in order:
            c = cands[i]
            ch, cw = c.shape_hw
            dup = False
            for k in kept:
                if min(c.area, k.area) < cfg.dedup_iou * max(c.area, k.area):
                    continue  # IoU <= area ratio
                kh, kw = k.shape_hw
                x0, y0 = max(c.x, k.x), max(c.y, k.y)
                x1, y1 = min(c.x + cw, k.x + kw), min(c.y + ch, k.y + kh)
                if x1 <= x0 or y1 <= y0:
                    continue
                a = c.mask[y0 - c.y : y1 - c.y, x0 - c.x : x1 - c.x]
                b = k.mask[y0 - k.y : y1 - k.y, x0 - k.x : x1 - k.x]
                inter = int(np.count_nonzero(a & b))
                if inter > cfg.dedup_iou * (c.area + k.area - inter):
                    dup = True
                    break
            if not dup:
                kept.append(c)
                if len(kept) >= cfg.max_masklets:
                    break
        return kept


__all__ = ["ClassicalProposer", "ClassicalProposerConfig", "fit_plane_ransac"]
