"""Scoring oracle: IoU with the best ground-truth modal mask."""

from __future__ import annotations

import numpy as np
import pytest

from toolsight.detection.oracle import oracle_scores
from toolsight.detection.types import Masklet


def _box(x: int, y: int, w: int, h: int) -> np.ndarray:
    m = np.zeros((50, 60), bool)
    m[y : y + h, x : x + w] = True
    return m


def test_oracle_scores_are_best_gt_iou_with_its_class() -> None:
    gt = [_box(0, 0, 10, 10), _box(30, 20, 20, 20)]
    ids = [4, 7]
    a = Masklet.from_mask(0, _box(0, 0, 10, 5))  # IoU 0.5 with gt 0
    b = Masklet.from_mask(0, _box(30, 20, 20, 20))  # exact gt 1
    c = Masklet.from_mask(0, _box(15, 0, 5, 5))  # nothing
    out = oracle_scores([a, b, c], gt, ids)
    assert out == [b, a]
    assert b.class_scores == {7: pytest.approx(1.0)}
    assert a.class_scores == {4: pytest.approx(0.5)}
    assert c.class_scores == {}
    assert oracle_scores([a, b], gt, ids, min_iou=0.6) == [b]
    assert oracle_scores([a], [], []) == [] and a.class_scores == {}
    with pytest.raises(ValueError, match="differ in length"):
        oracle_scores([a], gt, [1])
    with pytest.raises(ValueError, match="gt_masks"):
        oracle_scores([a], [np.zeros((5, 5), bool)], [1])
