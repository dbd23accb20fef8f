"""Classical, training-free descriptor of a masked crop (the `classical` backend).

The crop is put into a canonical frame first: the mask's principal axes (PCA of the mask pixels)
give the in-plane rotation, the signs of the third moments along both axes fix the 180-degree and
mirror ambiguities, and the mask's extent along the major axis fixes the scale. Blocks, each
L2-normalised and weighted, then concatenated and L2-normalised (cosine similarity = weighted
mean of per-block cosines):

- silhouette: the canonical mask on a coarse grid, blurred and mean-centred;
- profile: along the major axis, the mask's width, centre line and spread per bin (scale-free);
- shape scalars: elongation and fill ratio, RBF-encoded;
- hog: unsigned gradient orientations of the photometrically normalised grey crop inside the
  (slightly dilated) mask, on a grid of cells aligned with the major axis;
- hue: a weak hue / achromatic histogram of the masked pixels;
- size (only when `MaskedCrop.mm_per_px` is known): the physical length, width and sqrt(area) in
  mm, log-RBF-encoded. Without a metric scale the block is zero (all templates lose the same
  share of similarity, so rankings do not change, absolute scores do).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from toolsight.config_checks import check_at_least, check_range
from toolsight.detection.descriptors.base import MaskedCrop

#: Canonical-axis reversals of the template variants (major, minor).
_FLIPS: tuple[tuple[bool, bool], ...] = ((False, False), (True, False), (False, True), (True, True))

#: Bump when the computation changes for the same configuration.
_ALGORITHM_VERSION = "2"


@dataclass(frozen=True)
class ClassicalConfig:
    """Settings of the classical descriptor (block weights are relative, >= 0).

    Attributes:
        canon_len: canonical image length along the major axis, pixels.
        canon_aspect: canonical image height / length (the band across the major axis).
        sil_grid: (along, across) cells of the silhouette block.
        profile_bins: bins along the major axis of the profile block.
        hog_cells: (along, across) HOG cells; hog_bins: unsigned orientation bins.
        hue_bins: hue bins (plus one achromatic bin).
        size_range_mm: range of the log-RBF size code, mm; size_bins: its bins (sigma = 1 bin).
        w_*: block weights. Defaults chosen by a coordinate search on tuning seeds 7 and 8
            (normal RGB-D, RGB, hard RGB-D; single-view mask AP of CNOS-scored classical
            proposals): the profile and HOG blocks carry most of the class information, the
            metric size block least (instruments of similar length overlap).
    """

    canon_len: int = 64
    canon_aspect: float = 0.625
    sil_grid: tuple[int, int] = (16, 10)
    profile_bins: int = 24
    hog_cells: tuple[int, int] = (8, 4)
    hog_bins: int = 9
    hue_bins: int = 12
    size_range_mm: tuple[float, float] = (4.0, 500.0)
    size_bins: int = 28
    w_silhouette: float = 1.0
    w_profile: float = 8.0
    w_scalars: float = 0.125
    w_hog: float = 4.0
    w_hue: float = 1.2
    w_size: float = 0.75

    def __post_init__(self) -> None:
        weights = [k for k in asdict(self) if k.startswith("w_")]
        check_at_least(self, 0, *weights, finite=True)
        check_at_least(self, 16, "canon_len")
        check_range(self, "canon_aspect", lo=0.1, hi=1)
        lo, hi = self.size_range_mm
        if not 0 < lo < hi:
            raise ValueError(f"size_range_mm must satisfy 0 < lo < hi, got {self.size_range_mm}")


@dataclass(frozen=True)
class CanonicalFrame:
    """The crop's canonical frame: centre (x, y) crop px, unit axes e1 (major) and e2, and the
    mask's extents along them (px)."""

    center: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    length_px: float
    width_px: float
    area_px: float


def _mask_points(mask: np.ndarray) -> np.ndarray:
    """(N, 2) float64 (x, y) pixel coordinates of a mask's True pixels."""
    pts = cv2.findNonZero(np.ascontiguousarray(mask, dtype=np.uint8))
    if pts is None:
        return np.zeros((0, 2))
    return pts.reshape(-1, 2).astype(np.float64)


def canonical_frame(mask: np.ndarray, points: np.ndarray | None = None) -> CanonicalFrame | None:
    """PCA frame of a mask (H, W) bool, sign-normalised by third moments; None if < 3 pixels.
    `points` may pass the mask's (N, 2) pixel coordinates when already computed."""
    p = _mask_points(mask) if points is None else points
    if len(p) < 3:
        return None
    mu = p.sum(axis=0) / len(p)  # = p.mean(axis=0)
    q = p - mu
    cov = q.T @ q / len(q)
    _, vecs = np.linalg.eigh(cov)
    e1 = vecs[:, 1].copy()
    e2 = np.array([-e1[1], e1[0]])
    uv = q @ np.stack([e1, e2], axis=1)
    u, v = uv[:, 0], uv[:, 1]
    if np.dot(u * u, u) < 0:
        e1, u = -e1, -u
    if np.dot(v * v, v) < 0:
        e2, v = -e2, -v
    u0, u1 = float(u.min()), float(u.max())
    v0, v1 = float(v.min()), float(v.max())
    center = mu + e1 * 0.5 * (u0 + u1) + e2 * 0.5 * (v0 + v1)
    return CanonicalFrame(center, e1, e2, u1 - u0 + 1.0, v1 - v0 + 1.0, float(len(p)))


def _rbf_code(x: float, lo: float, hi: float, bins: int) -> np.ndarray:
    """Soft one-hot (bins,) of x in [lo, hi] with Gaussian sigma = one bin spacing."""
    step = (hi - lo) / max(bins - 1, 1)
    t = (min(max(x, lo), hi) - lo) / step
    return np.exp(-0.5 * (np.arange(bins) - t) ** 2)


def _unit(v: np.ndarray) -> np.ndarray:
    n = math.sqrt(float(v.dot(v)))  # = np.linalg.norm(v) for a 1-D float vector, less overhead
    return v / n if n > 1e-12 else np.zeros_like(v)


class ClassicalDescriptor:
    """Silhouette + profile + HOG + weak hue + metric size; see the module docstring.

    `describe(crops) -> (N, D) float32`, rows L2-normalised; `dim` gives D.
    """

    name = "classical"

    def __init__(self, config: ClassicalConfig | None = None) -> None:
        self.config = config or ClassicalConfig()
        digest = hashlib.sha256(
            json.dumps(asdict(self.config), sort_keys=True).encode()
        ).hexdigest()[:10]
        self.version = f"{_ALGORITHM_VERSION}+{digest}"
        c = self.config
        self._gl = c.canon_len
        self._gw = max(int(round(c.canon_len * c.canon_aspect)), 8)
        self._sizes = {
            "silhouette": c.sil_grid[0] * c.sil_grid[1],
            "profile": 3 * c.profile_bins,
            "scalars": 24,
            "hog": c.hog_cells[0] * c.hog_cells[1] * c.hog_bins,
            "hue": c.hue_bins + 1,
            "size": 3 * c.size_bins,
        }
        self._weights = {
            "silhouette": c.w_silhouette,
            "profile": c.w_profile,
            "scalars": c.w_scalars,
            "hog": c.w_hog,
            "hue": c.w_hue,
            "size": c.w_size,
        }
        self._active = frozenset(k for k, w in self._weights.items() if w > 0)
        ca, cb = c.hog_cells
        ia = (np.arange(self._gl) * ca // self._gl)[None, :]
        ib = (np.arange(self._gw) * cb // self._gw)[:, None]
        self._hog_cell = (ib * ca + ia) * c.hog_bins

    @property
    def dim(self) -> int:
        """Descriptor length D."""
        return int(sum(self._sizes.values()))

    @property
    def block_slices(self) -> dict[str, slice]:
        """Block name -> its slice of the descriptor vector."""
        out, i = {}, 0
        for k, n in self._sizes.items():
            out[k] = slice(i, i + n)
            i += n
        return out

    def describe(self, crops: Sequence[MaskedCrop]) -> np.ndarray:
        """(N, D) float32 L2-normalised descriptors of `crops` (zero rows for empty masks)."""
        out = np.zeros((len(crops), self.dim), dtype=np.float32)
        for i, crop in enumerate(crops):
            if not isinstance(crop, MaskedCrop):
                raise ValueError(f"crops[{i}] must be a MaskedCrop, got {type(crop).__name__}")
            out[i] = self._describe_one(crop)
        return out

    def describe_variants(self, crops: Sequence[MaskedCrop]) -> np.ndarray:
        """(N, 4, D) float32: each crop described in its canonical frame (variant 0, equal to
        `describe`) and with the major, the minor and both axes reversed. Templates store all
        four, so a query whose third-moment sign choice went the other way (near-symmetric
        masks) still meets its template; scoring takes the best variant per template."""
        out = np.zeros((len(crops), len(_FLIPS), self.dim), dtype=np.float32)
        for i, crop in enumerate(crops):
            if not isinstance(crop, MaskedCrop):
                raise ValueError(f"crops[{i}] must be a MaskedCrop, got {type(crop).__name__}")
            for v, flip in enumerate(_FLIPS):
                out[i, v] = self._describe_one(crop, flip)
        return out

    # --- one crop ---------------------------------------------------------------------------

    def _describe_one(
        self, crop: MaskedCrop, flip: tuple[bool, bool] = (False, False)
    ) -> np.ndarray:
        blocks = self.blocks(crop, flip, self._active)
        if blocks is None:
            return np.zeros(self.dim, dtype=np.float32)
        parts = [np.sqrt(self._weights[k]) * _unit(b) for k, b in blocks.items()]
        return _unit(np.concatenate(parts)).astype(np.float32)

    def blocks(
        self,
        crop: MaskedCrop,
        flip: tuple[bool, bool] = (False, False),
        only: frozenset[str] | None = None,
    ) -> dict[str, np.ndarray] | None:
        """The unweighted, un-normalised blocks of one crop (None for an empty mask). `flip`
        reverses the canonical axes (the alternatives to the third-moment sign choice); `only`
        limits the blocks computed (the others are zero)."""
        pts = _mask_points(crop.mask)
        frame = canonical_frame(crop.mask, pts)
        if frame is None:
            return None
        if flip[0] or flip[1]:
            frame = CanonicalFrame(
                frame.center,
                -frame.e1 if flip[0] else frame.e1,
                -frame.e2 if flip[1] else frame.e2,
                frame.length_px,
                frame.width_px,
                frame.area_px,
            )
        want = frozenset(self._sizes) if only is None else only
        out = {k: np.zeros(n) for k, n in self._sizes.items()}
        M = self._canon_affine(frame)
        canon_mask = None
        if "silhouette" in want or "hog" in want:
            canon_mask = self._warp(crop.mask.astype(np.float32), M, cv2.INTER_LINEAR)
        if "silhouette" in want and canon_mask is not None:
            out["silhouette"] = self._silhouette(canon_mask)
        if "profile" in want:
            out["profile"] = self._profile(pts, frame)
        if "scalars" in want:
            out["scalars"] = self._scalars(frame)
        if "hog" in want and canon_mask is not None:
            out["hog"] = self._hog(crop, M, canon_mask > 0.5)
        if "hue" in want:
            out["hue"] = self._hue(crop)
        if "size" in want:
            out["size"] = self._size(crop, frame)
        return out

    def _canon_affine(self, frame: CanonicalFrame) -> np.ndarray:
        """(2, 3) affine: canonical pixel (a, b) -> crop pixel (x, y); isotropic, the major
        extent spans 1/1.1 of the canonical length."""
        s = 1.1 * frame.length_px / self._gl
        A = np.stack([frame.e1 * s, frame.e2 * s], axis=1)
        a0 = (self._gl - 1) / 2.0
        b0 = (self._gw - 1) / 2.0
        t = frame.center - A @ np.array([a0, b0])
        return np.hstack([A, t[:, None]])

    def _warp(self, img: np.ndarray, M: np.ndarray, interp: int) -> np.ndarray:
        return cv2.warpAffine(
            img,
            M,
            (self._gl, self._gw),
            flags=interp | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )

    def _silhouette(self, canon_mask: np.ndarray) -> np.ndarray:
        ga, gb = self.config.sil_grid
        g = cv2.resize(canon_mask, (ga, gb), interpolation=cv2.INTER_AREA)
        g = cv2.GaussianBlur(g, (3, 3), 0.7)
        return (g - np.float32(float(g.sum()) / g.size)).reshape(-1)  # = g - g.mean()

    def _profile(self, pts: np.ndarray, frame: CanonicalFrame) -> np.ndarray:
        q = pts - frame.center
        u = q @ frame.e1 / frame.length_px + 0.5  # [0, 1] along the major extent
        v = q @ frame.e2 / frame.length_px
        nb = self.config.profile_bins
        idx = np.clip((u * nb).astype(np.int64), 0, nb - 1)
        cnt = np.bincount(idx, minlength=nb).astype(np.float64)
        sv = np.bincount(idx, weights=v, minlength=nb)
        svv = np.bincount(idx, weights=v * v, minlength=nb)
        safe = np.maximum(cnt, 1.0)
        mean_v = sv / safe
        std_v = np.sqrt(np.maximum(svv / safe - mean_v**2, 0.0))
        width = cnt / (frame.length_px / nb) / frame.length_px  # mask width / length per bin
        prof = np.concatenate([4.0 * width, 2.0 * mean_v, 4.0 * std_v])
        return prof - prof.sum() / prof.size  # = prof - prof.mean()

    def _scalars(self, frame: CanonicalFrame) -> np.ndarray:
        elong = np.log(frame.length_px / max(frame.width_px, 1.0))
        fill = frame.area_px / (frame.length_px * frame.width_px)
        return np.concatenate(
            [_rbf_code(elong, 0.0, np.log(40.0), 12), _rbf_code(fill, 0.0, 1.0, 12)]
        )

    def _hog(self, crop: MaskedCrop, M: np.ndarray, m: np.ndarray) -> np.ndarray:
        c = self.config
        if not m.any():
            return np.zeros(self._sizes["hog"])
        grey = cv2.cvtColor(crop.rgb, cv2.COLOR_RGB2GRAY)
        g = self._warp(grey, M, cv2.INTER_LINEAR).astype(np.float32)
        m8 = m.astype(np.uint8)
        mean, std = cv2.meanStdDev(g, mask=m8)
        g = (g - float(mean[0, 0])) / (float(std[0, 0]) + 4.0)
        g[~m] = 0.0  # background at the object's mean: boundary edges come from the object only
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
        mag, ang = cv2.cartToPolar(gx, gy)
        wmask = cv2.dilate(m8, np.ones((3, 3), np.uint8)) > 0
        w = (mag / (mag + 0.5)) * wmask
        ang = np.mod(ang, np.float32(np.pi)) * np.float32(c.hog_bins / np.pi)  # unsigned
        b0 = ang.astype(np.int64)
        frac = ang - b0
        b0 %= c.hog_bins
        b1 = (b0 + 1) % c.hog_bins
        n = self._sizes["hog"]
        h = np.bincount(
            (self._hog_cell + b0).ravel(), weights=(w * (1 - frac)).ravel(), minlength=n
        )
        h += np.bincount((self._hog_cell + b1).ravel(), weights=(w * frac).ravel(), minlength=n)
        return np.minimum(_unit(h), 0.2)  # Dalal-Triggs L2-Hys clipping

    def _hue(self, crop: MaskedCrop) -> np.ndarray:
        nb = self.config.hue_bins
        px = crop.rgb[crop.mask]
        if len(px) == 0:
            return np.zeros(nb + 1)
        hsv = cv2.cvtColor(px.reshape(-1, 1, 3), cv2.COLOR_RGB2HSV_FULL).reshape(-1, 3)
        sat = hsv[:, 1].astype(np.float32) * np.float32(1 / 255)
        val = hsv[:, 2].astype(np.float32) * np.float32(2 / 255)
        chroma = sat * np.minimum(val, 1.0)
        hue_bin = (hsv[:, 0].astype(np.int64) * nb) >> 8
        h = np.bincount(hue_bin, weights=chroma, minlength=nb)
        return np.concatenate([h, [len(px) - chroma.sum()]]) / len(px)

    def _size(self, crop: MaskedCrop, frame: CanonicalFrame) -> np.ndarray:
        c = self.config
        if crop.mm_per_px is None:
            return np.zeros(self._sizes["size"])
        s = crop.mm_per_px
        lo, hi = np.log(c.size_range_mm[0]), np.log(c.size_range_mm[1])
        dims = (frame.length_px * s, frame.width_px * s, np.sqrt(frame.area_px) * s)
        weights = (1.0, 0.6, 0.8)
        return np.concatenate(
            [
                wt * _rbf_code(np.log(d), lo, hi, c.size_bins)
                for d, wt in zip(dims, weights, strict=True)
            ]
        )


def metric_extents_mm(crop: MaskedCrop) -> tuple[float, float] | None:
    """(length, width) of the crop's mask along its principal axes in mm, or None without a
    metric scale or with an empty mask."""
    frame = canonical_frame(crop.mask)
    if frame is None or crop.mm_per_px is None:
        return None
    return frame.length_px * crop.mm_per_px, frame.width_px * crop.mm_per_px
