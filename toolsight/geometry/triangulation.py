"""Closest points of rays (multi-view association, docs/architecture.md step 4)."""

from __future__ import annotations

import numpy as np


def closest_points_of_rays(
    o1: np.ndarray, d1: np.ndarray, o2: np.ndarray, d2: np.ndarray, eps: float = 1e-12
) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint of the shortest segment between rays and its length (the miss distance).

    Args:
        o1, d1, o2, d2: origins and directions, (..., 3); directions need not be unit.
    Returns:
        midpoint (..., 3) mm and miss distance (...,) mm. For (near-)parallel rays the segment
        from o1 perpendicular to ray 2 is used. Closest points behind an origin are clamped to it.
    """
    o1, d1, o2, d2 = (np.asarray(a, dtype=np.float64) for a in (o1, d1, o2, d2))
    w0 = o1 - o2
    a = np.sum(d1 * d1, -1)
    b = np.sum(d1 * d2, -1)
    c = np.sum(d2 * d2, -1)
    d = np.sum(d1 * w0, -1)
    e = np.sum(d2 * w0, -1)
    denom = a * c - b * b
    parallel = denom <= eps * a * c
    safe = np.where(parallel, 1.0, denom)
    s = np.where(parallel, 0.0, (b * e - c * d) / safe)
    t = np.where(parallel, e / c, (a * e - b * d) / safe)
    s = np.maximum(s, 0.0)
    t = np.maximum(t, 0.0)
    p1 = o1 + s[..., None] * d1
    p2 = o2 + t[..., None] * d2
    return 0.5 * (p1 + p2), np.linalg.norm(p1 - p2, axis=-1)
