"""Greedy suppression: the one loop behind non-maximum suppression of boxes
(`toolsight.models.sam2.box_nms`) and the removal of near-duplicate rotation hypotheses
(`toolsight.pose.hypotheses.dedup_rotations`)."""

from __future__ import annotations

import numpy as np


def greedy_keep(close: np.ndarray) -> np.ndarray:
    """Indices kept by greedy suppression over items in rank order.

    Args:
        close: (N, N) bool; `close[i, j]` = item j is suppressed by item i when i is kept
            (items ranked best first; the diagonal is ignored).
    Returns:
        (M,) int64 increasing indices: item i is kept unless a kept item before it is close
        to it.
    """
    close = np.asarray(close, dtype=bool)
    if close.ndim != 2 or close.shape[0] != close.shape[1]:
        raise ValueError(f"close must be a square (N, N) matrix, got shape {close.shape}")
    kept: list[int] = []
    removed = np.zeros(len(close), dtype=bool)
    for i in range(len(close)):
        if removed[i]:
            continue
        kept.append(i)
        removed |= close[i]
    return np.asarray(kept, dtype=np.int64)
