"""Image windows: a zero-padded cut of an image, shared by the template / masklet crops
(`toolsight.detection`) and the classical coarse backend's view crops."""

from __future__ import annotations

import numpy as np


def cut_window(image: np.ndarray, left: int, top: int, width: int, height: int) -> np.ndarray:
    """The window [left, left + width) x [top, top + height) of `image` (H, W[, C]), same
    dtype, zero where it leaves the image."""
    h, w = image.shape[:2]
    out = np.zeros((height, width) + image.shape[2:], dtype=image.dtype)
    x0, y0 = max(left, 0), max(top, 0)
    x1, y1 = min(left + width, w), min(top + height, h)
    if x1 > x0 and y1 > y0:
        out[y0 - top : y1 - top, x0 - left : x1 - left] = image[y0:y1, x0:x1]
    return out
