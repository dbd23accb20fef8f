"""Classical class-agnostic masklet proposals (no weights).

1. Foreground evidence per pixel, in units of its robust image-wide scale: colour contrast to a
   local background (a median of the image over windows much wider than an instrument: the
   drape with its folds and shading; Lab, lightness down-weighted), and with depth the height
   above the support plane (RANSAC on back-projected depth) minus its local median, where depth
   is valid. A support region (the drape: above the plane with depth, else the convex hull of
   the dominant background colour) limits where masklets may lie.
2. Candidates of two kinds, coarse-to-fine alternatives like SAM's multi-granularity:
   - connected components of the evidence at several hysteresis levels and linking radii
     (isolated objects as a whole, grip and shaft together);
   - a region hierarchy inside the foreground (selective-search style): the foreground is cut
     into colour clusters (k-means in Lab) and their connected components, then adjacent regions
     are merged greedily by weak shared boundary, similar colour, small size and (with depth) no
     depth step; every merge is a candidate (separates an instrument from the glove or pole it
     touches).
3. Filtering (pixel area, metric extent when depth is known), a quality score (stability of the
   component across levels / lifetime in the hierarchy, and contrast), de-duplication by mask
   IoU and a cap.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from toolsight.data.frameset import View
from toolsight.detection.types import Masklet


@dataclass(frozen=True)
class ClassicalProposerConfig:
    """Settings of `ClassicalProposer`.

    Attributes:
        bg_downsample: the local background is computed at 1 / this resolution.
        bg_kernels_px: median window sizes of the local background, full-resolution pixels.
        lightness_weight: weight of Lab lightness vs chroma in the colour contrast.
        levels: low hysteresis thresholds of the component candidates, in units of the
            evidence's robust scale; the first one is also the foreground of the hierarchy.
        hysteresis: a component is kept when it reaches `level * hysteresis` somewhere.
        link_radii_px: components closer than this are linked (0 = plain 8-connectivity).
        hierarchy: add the region-hierarchy candidates (else connected components only).
        base_edge_thresh: neighbouring foreground pixels whose (smoothed, weighted) Lab step is
            below this start in the same base region of the hierarchy.
        hierarchy_weights: weights of the merge similarity terms (boundary weakness, colour
            similarity, small size, no depth step).
        edge_sigma: Lab difference across a boundary at which it counts as an edge (uint8 Lab).
        colour_sigma: Lab distance of cluster centres at which they count as different.
        depth_step_mm: depth difference across a boundary at which it counts as a step, mm.
        min_base_area_px: base regions smaller than this join a neighbour before merging.
        min_area_px: smallest masklet, pixels.
        max_area_frac: largest masklet, fraction of the image.
        max_masklets: cap on the masklets returned per view.
        min_score: masklets with a lower quality score are dropped.
        dedup_iou: a masklet overlapping a better one by more than this mask IoU is dropped.
        support_region: restrict masklets to the support region (drape / table).
        min_support_frac: the colour support region is used only when the dominant background
            colour covers at least this fraction of the image.
        depth_weight: weight of the height evidence relative to the colour evidence.
        min_height_sigma_mm: floor on the robust height noise scale, mm.
        below_plane_mm: with depth, pixels deeper than this below the support plane are outside
            the support region (floor, walls), mm.
        plane_iters: RANSAC hypotheses for the support plane.
        plane_tol_mm: RANSAC inlier distance at 1 m, mm (grows with z squared).
        max_extent_mm: with depth, masklets whose metric extent exceeds this are dropped, mm.
        min_extent_mm: with depth, masklets whose metric extent is below this are dropped, mm.
        seed: seed of the RANSAC and k-means samplers (proposals are deterministic).
    """

    bg_downsample: int = 4
    bg_kernels_px: tuple[int, ...] = (61, 121)
    lightness_weight: float = 0.6
    levels: tuple[float, ...] = (2.5, 3.5, 5.0, 7.0)
    hysteresis: float = 1.8
    link_radii_px: tuple[int, ...] = (0, 2)
    hierarchy: bool = True
    base_edge_thresh: float = 4.0
    hierarchy_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    edge_sigma: float = 12.0
    colour_sigma: float = 15.0
    depth_step_mm: float = 15.0
    min_base_area_px: int = 12
    min_area_px: int = 20
    max_area_frac: float = 0.2
    max_masklets: int = 80
    min_score: float = 0.05
    dedup_iou: float = 0.9
    support_region: bool = True
    min_support_frac: float = 0.2
    depth_weight: float = 1.0
    min_height_sigma_mm: float = 1.5
    below_plane_mm: float = 40.0
    plane_iters: int = 64
    plane_tol_mm: float = 8.0
    max_extent_mm: float = 450.0
    min_extent_mm: float = 8.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.bg_downsample < 1:
            raise ValueError(f"bg_downsample must be >= 1, got {self.bg_downsample}")
        if not self.bg_kernels_px or min(self.bg_kernels_px) < 3:
            raise ValueError(f"bg_kernels_px must be sizes >= 3, got {self.bg_kernels_px}")
        if not self.levels or min(self.levels) <= 0:
            raise ValueError(f"levels must be positive, got {self.levels}")
        if self.hysteresis < 1.0:
            raise ValueError(f"hysteresis must be >= 1, got {self.hysteresis}")
        if not self.link_radii_px or min(self.link_radii_px) < 0:
            raise ValueError(f"link_radii_px must be >= 0, got {self.link_radii_px}")
        if self.base_edge_thresh <= 0:
            raise ValueError(f"base_edge_thresh must be > 0, got {self.base_edge_thresh}")
        if len(self.hierarchy_weights) != 4 or min(self.hierarchy_weights) < 0:
            raise ValueError(
                f"hierarchy_weights must be 4 non-negative weights, got {self.hierarchy_weights}"
            )
        if self.min_area_px < 1:
            raise ValueError(f"min_area_px must be >= 1, got {self.min_area_px}")
        if not 0.0 < self.max_area_frac <= 1.0:
            raise ValueError(f"max_area_frac must be in (0, 1], got {self.max_area_frac}")
        if self.max_masklets < 1:
            raise ValueError(f"max_masklets must be >= 1, got {self.max_masklets}")
        if not 0.0 < self.dedup_iou <= 1.0:
            raise ValueError(f"dedup_iou must be in (0, 1], got {self.dedup_iou}")


@dataclass
class _Cand:
    """A candidate masklet: bbox-local mask at (x, y), or a hierarchy node whose mask is built
    on demand (`lazy` = (hierarchy, labels, node, x1, y1))."""

    x: int
    y: int
    mask_: np.ndarray | None  # (h, w) bool, bbox-local
    area: int
    score: float
    z_mm: float | None = None
    lazy: tuple[Any, np.ndarray, int, int, int] | None = None

    @property
    def mask(self) -> np.ndarray:
        if self.mask_ is None:
            assert self.lazy is not None
            hier, R, node, x1, y1 = self.lazy
            self.mask_ = np.isin(R[self.y : y1, self.x : x1], np.asarray(hier.leaves(node)))
        return self.mask_

    @property
    def shape(self) -> tuple[int, int]:
        if self.mask_ is not None:
            return self.mask_.shape  # type: ignore[return-value]
        assert self.lazy is not None
        return self.lazy[4] - self.y, self.lazy[3] - self.x


@dataclass
class _Evidence:
    ev: np.ndarray  # (H, W) float32, robust units
    lab: np.ndarray  # (H, W, 3) float32, Lab (uint8 scale), lightness weighted
    support: np.ndarray | None  # (H, W) bool or None (everywhere)
    depth: np.ndarray | None  # (H, W) float32 mm, 0 = missing


def _odd(k: float) -> int:
    k = max(int(round(k)), 3)
    return k if k % 2 == 1 else k + 1


def _local_median(
    img8: np.ndarray, kernel_px: int, down: int, support: np.ndarray | None = None
) -> np.ndarray:
    """Median of a uint8 image (H, W[, C]) over ~kernel_px windows, computed at 1/down scale and
    upsampled back (float32). Pixels outside `support` ((H, W) bool) are replaced by their
    nearest support pixel first, so that the background there does not leak in."""
    h, w = img8.shape[:2]
    sw, sh = max(w // down, 1), max(h // down, 1)
    small = cv2.resize(img8, (sw, sh), interpolation=cv2.INTER_AREA)
    if support is not None:
        s_small = cv2.resize(support.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_NEAREST)
        if 0 < int(s_small.sum()) < s_small.size:
            _, lab = cv2.distanceTransformWithLabels(
                1 - s_small, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL
            )
            src = np.flatnonzero(s_small.ravel())  # label k -> k-th support pixel (raster order)
            flat = small.reshape(sh * sw, -1)
            small = flat[src[lab.ravel() - 1]].reshape(small.shape)
    side = min(small.shape[:2])
    k = min(_odd(kernel_px / down), _odd(side - 2)) if side > 4 else 3
    med = cv2.medianBlur(np.ascontiguousarray(small), k)
    return cv2.resize(med, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)


def _colour_evidence(
    lab8: np.ndarray, labw: np.ndarray, support: np.ndarray | None, cfg: ClassicalProposerConfig
) -> np.ndarray:
    """(H, W) float32 colour contrast to the local background (the largest over the window
    sizes), in robust-scale units."""
    w = (cfg.lightness_weight, 1.0, 1.0)
    ones = np.ones((1, 3), np.float32)
    best: np.ndarray | None = None
    for k in cfg.bg_kernels_px:
        bg = cv2.multiply(_local_median(lab8, k, cfg.bg_downsample, support), w)
        d = cv2.subtract(labw, bg)
        d = cv2.sqrt(cv2.transform(cv2.multiply(d, d), ones))
        best = d if best is None else cv2.max(best, d)
    assert best is not None
    scale = max(float(np.median(best[::2, ::2])), 1.0)
    return (best / scale).astype(np.float32)


def _colour_support(lab8: np.ndarray, cfg: ClassicalProposerConfig) -> np.ndarray | None:
    """(H, W) bool convex hull of the largest region of the dominant chroma, or None."""
    h, w = lab8.shape[:2]
    ab = lab8[::4, ::4, 1:].reshape(-1, 2).astype(np.int32) // 4
    hist = np.bincount(ab[:, 0] * 64 + ab[:, 1], minlength=64 * 64).reshape(64, 64)
    hist = cv2.GaussianBlur(hist.astype(np.float32), (5, 5), 1.0)
    a0, b0 = np.unravel_index(int(np.argmax(hist)), hist.shape)
    ca, cb = a0 * 4 + 2.0, b0 * 4 + 2.0
    chroma = np.hypot(lab8[..., 1] - ca, lab8[..., 2] - cb)
    near = (chroma < 10.0).astype(np.uint8)
    near = cv2.morphologyEx(near, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(near, connectivity=8)
    if n <= 1:
        return None
    i = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[i, cv2.CC_STAT_AREA] < cfg.min_support_frac * h * w:
        return None
    cnts, _ = cv2.findContours(
        (labels == i).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
    )
    hull = cv2.convexHull(np.concatenate(cnts, axis=0))
    out = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(out, hull, 1)
    return out > 0


def _fit_plane(
    pts: np.ndarray, cfg: ClassicalProposerConfig, rng: np.random.Generator
) -> np.ndarray | None:
    """RANSAC plane (4,) n.x + d = 0, unit n, camera on the positive side, of (N, 3) mm points."""
    n = len(pts)
    if n < 50:
        return None
    tol = cfg.plane_tol_mm * (pts[:, 2] / 1000.0) ** 2 + 1.0
    best_inl = -1
    best: np.ndarray | None = None
    for a, b, c in rng.integers(0, n, size=(cfg.plane_iters, 3)):
        nrm = np.cross(pts[b] - pts[a], pts[c] - pts[a])
        s = np.linalg.norm(nrm)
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
    when the depth cannot be used."""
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
    plane = _fit_plane(pts, cfg, rng)
    if plane is None:
        return None
    u = (np.arange(w, dtype=np.float32) - K[0, 2]) / K[0, 0]
    v = (np.arange(h, dtype=np.float32) - K[1, 2]) / K[1, 1]
    ray_dot = plane[0] * u[None, :] + plane[1] * v[:, None] + plane[2]
    height = (d * ray_dot + plane[3]).astype(np.float32)  # signed distance, + towards the camera
    height[~valid] = 0.0
    h8 = np.clip(height + 64.0, 0, 255).astype(np.uint8)
    above = valid & (height > -cfg.below_plane_mm)
    local = _local_median(h8, max(cfg.bg_kernels_px), cfg.bg_downsample, above) - 64.0
    hl = height - local
    hl[~valid] = 0.0
    sigma = max(1.4826 * float(np.median(np.abs(hl[valid]))), cfg.min_height_sigma_mm)
    return (np.maximum(hl, 0.0) / sigma).astype(np.float32), valid, height


@dataclass
class _PixelPairs:
    """8-neighbour pixel pairs inside a foreground mask: flat indices (a, b), their Lab
    difference, absolute depth difference (mm, 0 where a depth is missing) and depth validity."""

    a: np.ndarray
    b: np.ndarray
    dlab: np.ndarray
    dz: np.ndarray
    vz: np.ndarray

    @classmethod
    def build(cls, fg: np.ndarray, lab: np.ndarray, depth: np.ndarray | None) -> _PixelPairs:
        h, w = fg.shape
        fgf = fg.ravel()
        idx = np.flatnonzero(fgf)
        col = idx % w
        pa, pb = [], []
        for off, need_right, need_left in ((1, True, False), (w, False, False), (w + 1, True, False), (w - 1, False, True)):
            nb = idx + off
            ok = nb < h * w
            if need_right:
                ok &= col < w - 1
            if need_left:
                ok &= col > 0
            a, b = idx[ok], nb[ok]
            keep = fgf[b]
            pa.append(a[keep])
            pb.append(b[keep])
        a, b = np.concatenate(pa), np.concatenate(pb)
        labf = lab.reshape(-1, 3)
        diff = labf[a] - labf[b]
        dlab = np.sqrt(np.einsum("ij,ij->i", diff, diff)).astype(np.float64)
        if depth is not None:
            za, zb = depth.ravel()[a], depth.ravel()[b]
            vz = ((za > 0) & (zb > 0)).astype(np.float64)
            dz = np.abs(za - zb).astype(np.float64) * vz
        else:
            dz = vz = np.zeros(len(a))
        return cls(a, b, dlab, dz, vz)


def _rag(R: np.ndarray, n: int, pairs: _PixelPairs) -> tuple[np.ndarray, ...]:
    """Region adjacency of label image R (0 = none, 1..n) over the foreground pixel pairs.

    Returns (i, j, count, sum_dlab, sum_dz, count_z): 1-D arrays over adjacent region pairs
    i < j of the number of neighbouring pixel pairs, their summed Lab difference and, where both
    depths are valid, their summed absolute depth difference (mm) and count."""
    flat = R.ravel()
    ra, rb = flat[pairs.a], flat[pairs.b]
    m = (ra != rb) & (ra > 0) & (rb > 0)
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
    R: np.ndarray, n: int, pairs: _PixelPairs, min_area: int, passes: int = 3
) -> tuple[np.ndarray, int]:
    """Relabel R so that regions smaller than `min_area` join the neighbour they share the
    weakest boundary with (per pass, vectorised); returns (R, n) with labels 1..n compact."""
    for _ in range(passes):
        area = np.bincount(R.ravel(), minlength=n + 1)
        small = area < min_area
        small[0] = False
        if not small.any():
            break
        pi, pj, cnt, sdl, _, _ = _rag(R, n, pairs)
        if len(pi) == 0:
            break
        cost = sdl / cnt - 1e-3 * cnt  # weakest boundary, longer shared boundary on ties
        src = np.concatenate([pi, pj])
        dst = np.concatenate([pj, pi])
        c2 = np.concatenate([cost, cost])
        sel = small[src] & ~small[dst]
        if not sel.any():
            sel = small[src] & (area[dst] > area[src])
            if not sel.any():
                break
        src, dst, c2 = src[sel], dst[sel], c2[sel]
        order = np.lexsort((c2, src))
        src, dst = src[order], dst[order]
        first = np.ones(len(src), bool)
        first[1:] = src[1:] != src[:-1]
        mapping = np.arange(n + 1)
        mapping[src[first]] = dst[first]
        R = mapping[R]
    used = np.unique(R)
    used = used[used > 0]
    compact = np.zeros(max(int(R.max()), 0) + 1, np.int32)
    compact[used] = np.arange(1, len(used) + 1, dtype=np.int32)
    return compact[R], len(used)


class _Hierarchy:
    """Greedy region merging on the region adjacency graph of base regions (selective search).

    Node ids: 1..n base regions, then one node per merge. Per node: area (px), colour-cluster
    histogram, component id, children, similarity at birth (base: 1) and at death (root: 0)."""

    def __init__(
        self,
        R: np.ndarray,
        n: int,
        mean_lab: np.ndarray,
        region_comp: np.ndarray,
        comp_area: np.ndarray,
        pairs: _PixelPairs,
        cfg: ClassicalProposerConfig,
    ) -> None:
        self.cfg = cfg
        self.area: list[float] = np.bincount(R.ravel(), minlength=n + 1).astype(float).tolist()
        self.mean: list[np.ndarray] = list(mean_lab)
        self.comp_area = comp_area.astype(np.float64)
        self.comp: list[int] = region_comp.tolist()
        self.children: list[tuple[int, int] | None] = [None] * (n + 1)
        self.birth: list[float] = [1.0] * (n + 1)
        self.death: list[float] = [0.0] * (n + 1)
        self.alive: list[bool] = [True] * (n + 1)
        self.adj: list[dict[int, list[float]]] = [{} for _ in range(n + 1)]
        pi, pj, cnt, sdl, sdz, cz = _rag(R, n, pairs)
        for q in range(len(pi)):
            st = [float(cnt[q]), float(sdl[q]), float(sdz[q]), float(cz[q])]
            i, j = int(pi[q]), int(pj[q])
            self.adj[i][j] = st
            self.adj[j][i] = st
        we, wc, ws, wd = cfg.hierarchy_weights
        self._w = (we, wc, ws, wd, we + wc + ws + wd)

    def similarity(self, i: int, j: int) -> float:
        cfg = self.cfg
        cnt, sdl, sdz, cz = self.adj[i][j]
        we, wc, ws, wd, wsum = self._w
        s = we * math.exp(-(sdl / cnt) / cfg.edge_sigma)
        if wc:
            dc = self.mean[i] - self.mean[j]
            s += wc * math.exp(-float(dc @ dc) / (2.0 * cfg.colour_sigma**2))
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
            self.area.append(ai + aj)
            self.mean.append((self.mean[i] * ai + self.mean[j] * aj) / (ai + aj))
            self.comp.append(self.comp[i])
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
                    nb[q] = (
                        list(st) if old is None else [a + b for a, b in zip(old, st, strict=True)]
                    )
                self.adj[src] = {}
            self.adj.append(nb)
            for q, st in nb.items():
                self.adj[q][new] = st
                heapq.heappush(heap, (-self.similarity(new, q), q, new))

    def leaves(self, node: int) -> list[int]:
        out, stack = [], [node]
        while stack:
            x = stack.pop()
            ch = self.children[x]
            if ch is None:
                out.append(x)
            else:
                stack.extend(ch)
        return out


class ClassicalProposer:
    """Class-agnostic masklets from RGB (+ depth when the view has it); see the module doc."""

    name = "classical"

    def __init__(self, config: ClassicalProposerConfig | None = None) -> None:
        self.config = config or ClassicalProposerConfig()

    def _evidence(self, view: View, rng: np.random.Generator) -> _Evidence:
        cfg = self.config
        lab8 = cv2.cvtColor(view.rgb, cv2.COLOR_RGB2LAB)
        labw = lab8.astype(np.float32) * np.array([cfg.lightness_weight, 1.0, 1.0], np.float32)
        support: np.ndarray | None = None
        dep = _depth_evidence(view, cfg, rng)
        depth = None
        if dep is not None:
            depth = np.where(dep[1], np.asarray(view.depth, np.float32), 0.0).astype(np.float32)
            if cfg.support_region:
                support = ~dep[1] | (dep[2] > -cfg.below_plane_mm)
        if cfg.support_region:
            hull = _colour_support(lab8, cfg)
            if hull is not None:
                support = hull if support is None else support & hull
        ev = _colour_evidence(lab8, labw, support, cfg)
        if dep is not None:
            ev = np.maximum(ev, cfg.depth_weight * dep[0])
        return _Evidence(ev, labw, support, depth)

    def evidence(self, view: View) -> np.ndarray:
        """(H, W) float32 foreground evidence of `view` in robust-scale units (0 outside the
        support region)."""
        e = self._evidence(view, np.random.default_rng(self.config.seed))
        return e.ev if e.support is None else np.where(e.support, e.ev, 0.0).astype(np.float32)

    def propose(self, view: View) -> list[Masklet]:
        """Masklets of `view`, sorted by descending score, at most `max_masklets`."""
        cfg = self.config
        rng = np.random.default_rng(cfg.seed)
        e = self._evidence(view, rng)
        ev = e.ev if e.support is None else np.where(e.support, e.ev, 0.0)
        h, w = ev.shape
        cands = self._components(ev)
        if cfg.hierarchy:
            cands += self._hierarchy(ev, e, rng)
        cands = self._filter_metric(cands, view)
        for c in cands:
            c.score = _quality(c, ev)
        kept = self._dedup([c for c in cands if c.score >= cfg.min_score])
        out: list[Masklet] = []
        for c in kept[: cfg.max_masklets]:
            full = np.zeros((h, w), bool)
            full[c.y : c.y + c.mask.shape[0], c.x : c.x + c.mask.shape[1]] = c.mask
            bbox = (c.x, c.y, c.mask.shape[1], c.mask.shape[0])
            out.append(Masklet(view.cam_id, full, bbox, float(np.clip(c.score, 0.0, 1.0))))
        return out

    def _components(self, ev: np.ndarray) -> list[_Cand]:
        cfg = self.config
        h, w = ev.shape
        max_area = cfg.max_area_frac * h * w
        cands: list[_Cand] = []
        for t in cfg.levels:
            low = (ev > t).astype(np.uint8)
            high = ev > t * cfg.hysteresis
            for r in cfg.link_radii_px:
                lk = low
                if r > 0:
                    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
                    lk = cv2.morphologyEx(low, cv2.MORPH_CLOSE, ker)
                n, labels, stats, _ = cv2.connectedComponentsWithStats(lk, connectivity=8)
                if n <= 1:
                    continue
                strong = np.zeros(n, bool)
                strong[np.unique(labels[high])] = True
                strong[0] = False
                ok = strong & (stats[:, cv2.CC_STAT_AREA] >= cfg.min_area_px)
                for i in np.flatnonzero(ok):
                    x, y, bw, bh, _a = (int(s) for s in stats[i])
                    sub = (labels[y : y + bh, x : x + bw] == i) & (low[y : y + bh, x : x + bw] > 0)
                    area = int(np.count_nonzero(sub))
                    if area < cfg.min_area_px or area > max_area:
                        continue
                    vals = ev[y : y + bh, x : x + bw][sub]
                    stab = float(np.count_nonzero(vals > t * 1.4)) / area
                    contrast = 1.0 - t / max(float(np.mean(vals)), t)
                    cands.append(_Cand(x, y, sub, area, 0.5 * stab + 0.5 * contrast))
        return cands

    def _hierarchy(self, ev: np.ndarray, e: _Evidence, rng: np.random.Generator) -> list[_Cand]:
        cfg = self.config
        h, w = ev.shape
        t = cfg.levels[0]
        low = (ev > t).astype(np.uint8)
        ncomp, comp, stats, _ = cv2.connectedComponentsWithStats(low, connectivity=8)
        if ncomp <= 1:
            return []
        high = ev > t * cfg.hysteresis
        strong = np.zeros(ncomp, bool)
        strong[np.unique(comp[high])] = True
        strong[0] = False
        strong &= stats[:, cv2.CC_STAT_AREA] >= cfg.min_area_px
        fg = strong[comp]
        if not fg.any():
            return []
        fg_idx = np.flatnonzero(fg)
        pairs = _PixelPairs.build(fg, e.lab, e.depth)
        # base regions: connected foreground pixels joined where the (slightly smoothed) colour
        # step between neighbours is small
        sm = cv2.GaussianBlur(e.lab, (3, 3), 0.8).reshape(-1, 3)
        same = np.sum((sm[pairs.a] - sm[pairs.b]) ** 2, axis=1) < cfg.base_edge_thresh**2
        pos = np.full(h * w, -1, np.int64)
        pos[fg_idx] = np.arange(len(fg_idx))
        graph = coo_matrix(
            (np.ones(int(same.sum()), np.int8), (pos[pairs.a[same]], pos[pairs.b[same]])),
            shape=(len(fg_idx), len(fg_idx)),
        )
        n, lab_fg = connected_components(graph, directed=False)
        R = np.zeros(h * w, np.int32)
        R[fg_idx] = lab_fg + 1
        R = R.reshape(h, w)
        R, n = _absorb_specks(R, n, pairs, cfg.min_base_area_px)
        flat = R.ravel()
        on = flat > 0
        cnt = np.maximum(np.bincount(flat, minlength=n + 1), 1).astype(np.float64)
        labf = e.lab.reshape(-1, 3)
        mean = (
            np.stack(
                [np.bincount(flat[on], weights=labf[on, d], minlength=n + 1) for d in range(3)], 1
            )
            / cnt[:, None]
        )
        region_comp = np.zeros(n + 1, np.int64)
        region_comp[flat] = comp.ravel()
        hier = _Hierarchy(R, n, mean, region_comp, stats[:, cv2.CC_STAT_AREA], pairs, cfg)
        hier.run()
        nodes = len(hier.area)
        box = np.zeros((nodes, 4), np.int64)
        for i, sl in enumerate(ndimage.find_objects(R, max_label=n), start=1):
            if sl is not None:
                box[i] = (sl[1].start, sl[0].start, sl[1].stop, sl[0].stop)
        zsum = np.zeros(nodes)
        zcnt = np.zeros(nodes)
        if e.depth is not None:
            dv = e.depth.ravel()
            ok = on & (dv > 0)
            zsum[: n + 1] = np.bincount(flat[ok], weights=dv[ok], minlength=n + 1)
            zcnt[: n + 1] = np.bincount(flat[ok], minlength=n + 1)
        redundant = np.zeros(nodes, bool)
        for i in range(n + 1, nodes):
            ch = hier.children[i]
            assert ch is not None
            a, b = box[ch[0]], box[ch[1]]
            box[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
            zsum[i] = zsum[ch[0]] + zsum[ch[1]]
            zcnt[i] = zcnt[ch[0]] + zcnt[ch[1]]
            for c in ch:  # nearly the same mask as its parent: keep the parent
                if hier.area[c] > cfg.dedup_iou * hier.area[i]:
                    redundant[c] = True
        max_area = cfg.max_area_frac * h * w
        cands: list[_Cand] = []
        for i in range(1, nodes):
            area = hier.area[i]
            if redundant[i] or area < cfg.min_area_px or area > max_area:
                continue
            life = float(np.clip(hier.birth[i] - hier.death[i], 0.0, 1.0))
            z = zsum[i] / zcnt[i] if zcnt[i] >= 5 else None
            x0, y0, x1, y1 = (int(v) for v in box[i])
            cands.append(_Cand(x0, y0, None, int(area), life, z, (hier, R, i, x1, y1)))
        return cands

    def _filter_metric(self, cands: list[_Cand], view: View) -> list[_Cand]:
        if view.depth is None:
            return cands
        d = np.asarray(view.depth, dtype=np.float32)
        f = float(np.sqrt(view.camera.K[0, 0] * view.camera.K[1, 1]))
        out = []
        for c in cands:
            hh, ww = c.shape
            z = c.z_mm
            if z is None and c.mask_ is not None:
                zs = d[c.y : c.y + hh, c.x : c.x + ww][c.mask_]
                zs = zs[np.isfinite(zs) & (zs > 0)]
                z = float(np.median(zs)) if zs.size >= 5 else None
            if z is None:
                out.append(c)
                continue
            extent = float(np.hypot(hh, ww)) * z / f
            if self.config.min_extent_mm <= extent <= self.config.max_extent_mm:
                out.append(c)
        return out

    def _dedup(self, cands: list[_Cand]) -> list[_Cand]:
        order = sorted(range(len(cands)), key=lambda i: (-cands[i].score, i))
        kept: list[_Cand] = []
        for i in order:
            c = cands[i]
            dup = False
            ch, cw = c.shape
            for k in kept:
                kh, kw = k.shape
                x0, y0 = max(c.x, k.x), max(c.y, k.y)
                x1, y1 = min(c.x + cw, k.x + kw), min(c.y + ch, k.y + kh)
                if (
                    x1 <= x0
                    or y1 <= y0
                    or min(c.area, k.area) < self.config.dedup_iou * max(c.area, k.area)
                ):
                    continue
                a = c.mask[y0 - c.y : y1 - c.y, x0 - c.x : x1 - c.x]
                b = k.mask[y0 - k.y : y1 - k.y, x0 - k.x : x1 - k.x]
                inter = int(np.count_nonzero(a & b))
                if inter / (c.area + k.area - inter) > self.config.dedup_iou:
                    dup = True
                    break
            if not dup:
                kept.append(c)
            if len(kept) >= self.config.max_masklets:
                break
        return kept


def _quality(c: _Cand, ev: np.ndarray) -> float:
    """Proposal quality in (0, 1): saliency of the mask against a 2-pixel ring around it (mean
    evidence inside / outside), larger and more elongated masks first (hand-set logistic)."""
    H, W = ev.shape
    hh, ww = c.shape
    x0, y0 = max(c.x - 2, 0), max(c.y - 2, 0)
    x1, y1 = min(c.x + ww + 2, W), min(c.y + hh + 2, H)
    m = np.zeros((y1 - y0, x1 - x0), np.uint8)
    m[c.y - y0 : c.y - y0 + hh, c.x - x0 : c.x - x0 + ww] = c.mask
    e = ev[y0:y1, x0:x1]
    ring = (cv2.dilate(m, np.ones((5, 5), np.uint8)) > 0) & (m == 0)
    inner = float(e[m > 0].mean())
    outer = float(e[ring].mean()) if ring.any() else 0.0
    mo = cv2.moments(m, binaryImage=True)
    area = max(mo["m00"], 1.0)
    mu20, mu02, mu11 = mo["mu20"] / area, mo["mu02"] / area, mo["mu11"] / area
    root = math.sqrt(max((mu20 - mu02) ** 2 + 4.0 * mu11**2, 0.0))
    lam1, lam2 = (mu20 + mu02 + root) / 2.0, max((mu20 + mu02 - root) / 2.0, 0.25)
    elong = math.sqrt(max(lam1, 0.25) / lam2)
    x = math.log(max(inner, 1e-3) / (outer + 1.0)) + 0.5 * math.log(area) + 0.3 * math.log(elong)
    return 1.0 / (1.0 + math.exp(-2.0 * (x - 4.0)))


def _fill_holes(m: np.ndarray, max_hole: int) -> np.ndarray:
    """(h, w) bool mask with enclosed holes of at most `max_hole` pixels filled."""
    inv = (~m).astype(np.uint8)
    n, lab, st, _ = cv2.connectedComponentsWithStats(
        np.pad(inv, 1, constant_values=1), connectivity=4
    )
    lab = lab[1:-1, 1:-1]
    small = st[:, cv2.CC_STAT_AREA] <= max_hole
    small[lab[0, 0] if inv[0, 0] else 0] = False  # the outside (touches the padded border)
    small[0] = False
    outside = lab[0, 0] if n > 1 else 0
    small[outside] = False
    return m | small[lab]


def refine_candidate(
    x: int, y: int, mask: np.ndarray, ev: np.ndarray, ratio: float, max_hole_frac: float
) -> tuple[int, int, np.ndarray]:
    """Half-maximum boundary of a candidate: pixels within 2 px of the mask whose evidence is at
    least `ratio` times the candidate's local peak (5x5), connected to the mask, small holes
    filled. Returns (x, y, mask) with the new bbox-local mask."""
    H, W = ev.shape
    p = 3
    x0, y0 = max(x - p, 0), max(y - p, 0)
    x1, y1 = min(x + mask.shape[1] + p, W), min(y + mask.shape[0] + p, H)
    m = np.zeros((y1 - y0, x1 - x0), np.uint8)
    m[y - y0 : y - y0 + mask.shape[0], x - x0 : x - x0 + mask.shape[1]] = mask
    e = ev[y0:y1, x0:x1]
    peak = cv2.dilate(e * m, np.ones((5, 5), np.uint8))
    band = cv2.dilate(m, np.ones((5, 5), np.uint8)) > 0
    new = band & (e >= ratio * peak) & (peak > 0)
    new = _fill_holes(new, max(int(max_hole_frac * np.count_nonzero(new)), 4))
    n, lab = cv2.connectedComponents(new.astype(np.uint8), connectivity=8)
    if n > 2:
        keep = np.zeros(n, bool)
        keep[np.unique(lab[(m > 0) & new])] = True
        keep[0] = False
        new = keep[lab]
    if not new.any():
        return x, y, mask
    ys, xs = np.nonzero(new)
    return (
        x0 + int(xs.min()),
        y0 + int(ys.min()),
        new[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1],
    )
