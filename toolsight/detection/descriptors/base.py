"""Descriptor interface: masked square crops in, L2-normalised vectors out
(docs/architecture.md step 3).

A `MaskedCrop` is what both sides of CNOS scoring describe: a rendered template crop and a
masklet cut out of a camera image. `crop_masklet` builds the query side.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from toolsight.geometry.camera import Camera
from toolsight.windows import cut_window


@dataclass(frozen=True, eq=False)
class MaskedCrop:
    """A square crop of one object (or object proposal).

    Attributes:
        rgb: (S, S, 3) uint8, RGB order. Pixels outside `mask` are ignored by the descriptors.
        mask: (S, S) bool, the object's pixels.
        mm_per_px: metric size of one crop pixel at the object's distance (mm per pixel), or None
            when the distance is unknown (RGB only, no triangulated distance).
    """

    rgb: np.ndarray
    mask: np.ndarray
    mm_per_px: float | None = None

    def __post_init__(self) -> None:
        rgb = np.asarray(self.rgb)
        mask = np.asarray(self.mask)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (S, S, 3) uint8, got {rgb.dtype} {rgb.shape}")
        if rgb.shape[0] != rgb.shape[1]:
            raise ValueError(f"rgb must be square, got {rgb.shape[:2]}")
        if mask.shape != rgb.shape[:2]:
            raise ValueError(f"mask must have shape {rgb.shape[:2]}, got {mask.shape}")
        if self.mm_per_px is not None and not (np.isfinite(self.mm_per_px) and self.mm_per_px > 0):
            raise ValueError(f"mm_per_px must be positive and finite or None, got {self.mm_per_px}")
        object.__setattr__(self, "rgb", rgb)
        object.__setattr__(self, "mask", mask.astype(bool, copy=False))

    @property
    def size(self) -> int:
        """Side length S of the crop, pixels."""
        return int(self.rgb.shape[0])


@runtime_checkable
class Descriptor(Protocol):
    """A descriptor backend.

    Attributes:
        name: registry name (e.g. "classical", "dinov2").
        version: changes whenever the vectors for the same input change (settings, weights); part
            of the template cache key.
    """

    name: str
    version: str

    def describe(self, crops: Sequence[MaskedCrop]) -> np.ndarray:
        """(N, D) float32, each row L2-normalised (an all-zero row only for an empty mask)."""
        ...


def describe_template_variants(descriptor: Descriptor, crops: Sequence[MaskedCrop]) -> np.ndarray:
    """(N, V, D) float32 template descriptors: the backend's `describe_variants` when it has
    one (alternative canonical frames, classical: V = 4), else `describe` with V = 1. Variant
    0 is always the plain `describe` output."""
    fn = getattr(descriptor, "describe_variants", None)
    if callable(fn):
        out = np.asarray(fn(crops), dtype=np.float32)
        if out.ndim != 3 or out.shape[0] != len(crops):
            raise ValueError(
                f"{descriptor.name}.describe_variants must return (N, V, D), got {out.shape}"
            )
        return out
    return np.asarray(descriptor.describe(crops), dtype=np.float32)[:, None, :]


def median_masked_depth(depth: np.ndarray, mask: np.ndarray, min_valid: int = 10) -> float | None:
    """Median of the valid (> 0, finite) depth values under `mask`, mm; None if fewer than
    `min_valid` pixels are valid. depth: (H, W) float mm, 0 = missing; mask: (H, W) bool."""
    d = np.asarray(depth)[np.asarray(mask, dtype=bool)]
    d = d[np.isfinite(d) & (d > 0)]
    if d.size < max(int(min_valid), 1):
        return None
    return median_1d(d)


def median_1d(x: np.ndarray) -> float:
    """Median of a non-empty 1-D float array without NaNs, equal to `float(np.median(x))` (the
    same order statistics, the mean of the two middle ones in x's dtype) at a fraction of its
    per-call overhead."""
    n = int(x.size)
    if n == 0:
        raise ValueError("median of an empty array")
    h = n // 2
    if n % 2:
        return float(np.partition(x, h)[h])
    part = np.partition(x, (h - 1, h))
    return float(part[h - 1] + part[h]) / 2.0


def square_window(bbox_xywh: tuple[int, int, int, int], margin: float) -> tuple[int, int, int]:
    """Integer square window (left, top, side) around a bbox, `margin` of the longer side added
    on each side; the window may extend outside the image."""
    x, y, w, h = bbox_xywh
    side = max(int(np.ceil(max(w, h) * (1.0 + 2.0 * margin))), 2)
    cx = x + w / 2.0
    cy = y + h / 2.0
    return int(np.floor(cx - side / 2.0)), int(np.floor(cy - side / 2.0)), side


def crop_masklet(
    view_rgb: np.ndarray,
    masklet_mask: np.ndarray,
    depth: np.ndarray | None,
    camera: Camera,
    *,
    crop_size: int = 128,
    margin: float = 0.08,
    distance_mm: float | None = None,
    bbox_xywh: tuple[int, int, int, int] | None = None,
) -> MaskedCrop:
    """Cut a masklet out of a view as a square `MaskedCrop` (the query side of CNOS).

    Args:
        view_rgb: (H, W, 3) uint8 image of the view.
        masklet_mask: (H, W) bool, the masklet.
        depth: (H, W) float mm (0 = missing) or None. The median masked depth sets `mm_per_px`.
        camera: the view's camera (its focal lengths convert pixels to mm).
        crop_size: side S of the output crop, pixels.
        margin: border added around the mask's bbox on each side, fraction of its longer side.
        distance_mm: known camera-frame depth z of the object (e.g. from the triangulated 3D
            instance), mm; takes precedence over `depth`.
        bbox_xywh: the mask's bounding box (x, y, w, h) when known (`Masklet.bbox_xywh`): the
            mask is then only read inside it (same result, much faster for small masks).
    Returns:
        MaskedCrop with `mm_per_px` = z / (f * scale), or None when no distance is known.
    """
    mask = np.asarray(masklet_mask, dtype=bool)
    rgb = np.asarray(view_rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"view_rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    if mask.shape != rgb.shape[:2]:
        raise ValueError(f"masklet_mask must have shape {rgb.shape[:2]}, got {mask.shape}")
    if depth is not None and np.asarray(depth).shape != mask.shape:
        raise ValueError(f"depth must have shape {mask.shape}, got {np.asarray(depth).shape}")
    if int(crop_size) < 8:
        raise ValueError(f"crop_size must be >= 8, got {crop_size}")
    if bbox_xywh is not None:
        bx, by, bw, bh = (int(v) for v in bbox_xywh)
        bx, by = max(bx, 0), max(by, 0)
        sub = mask[by : by + bh, bx : bx + bw]
    else:
        bx, by, sub = 0, 0, mask
    ys, xs = np.nonzero(sub)
    if xs.size == 0:
        raise ValueError("masklet_mask is empty")
    x0, y0 = int(xs.min()) + bx, int(ys.min()) + by
    bbox = (x0, y0, int(xs.max()) + bx - x0 + 1, int(ys.max()) + by - y0 + 1)
    left, top, side = square_window(bbox, margin)
    rgb_win = cut_window(rgb, left, top, side, side)
    mask_win = cut_window(mask, left, top, side, side).view(np.uint8)  # bool -> 0/1, no full copy
    S = int(crop_size)
    interp = cv2.INTER_AREA if side > S else cv2.INTER_LINEAR
    rgb_c = cv2.resize(rgb_win, (S, S), interpolation=interp)
    mask_c = cv2.resize(mask_win.astype(np.float32), (S, S), interpolation=interp) >= 0.5
    if not mask_c.any():  # tiny masks: keep at least the nearest pixels
        mask_c = cv2.resize(mask_win, (S, S), interpolation=cv2.INTER_NEAREST) > 0
    z = distance_mm
    if z is None and depth is not None:
        x1, y1 = bbox[0] + bbox[2], bbox[1] + bbox[3]
        z = median_masked_depth(
            np.asarray(depth)[bbox[1] : y1, bbox[0] : x1], mask[bbox[1] : y1, bbox[0] : x1]
        )
    mm_per_px = None
    if z is not None and z > 0:
        f = float(np.sqrt(camera.K[0, 0] * camera.K[1, 1]))
        mm_per_px = float(z) / f * (side / S)
    return MaskedCrop(np.ascontiguousarray(rgb_c), mask_c, mm_per_px)
