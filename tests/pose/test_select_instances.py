"""`select_instances`: which detected instances get a pose (best per class, a bounded number
of classes per place) — the part of the pose stage's cost that depends on how many
instruments are registered."""

from __future__ import annotations

import numpy as np
import pytest

from toolsight.detection.types import Instance3D, Masklet
from toolsight.pose.pipeline import PipelineConfig, same_place, select_instances

H, W = 60, 80


def _box_mask(x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def _instance(obj_id: int, score: float, boxes: dict[int, tuple[int, int, int, int]]) -> Instance3D:
    masklets = {c: Masklet.from_mask(c, _box_mask(*b)) for c, b in boxes.items()}
    return Instance3D(obj_id, np.zeros(3), score, masklets)


def _places(limit: int | None, max_instances_per_class: int | None = 1) -> PipelineConfig:
    """Selection settings with `limit` classes per place and no relative score floor."""
    return PipelineConfig(
        max_classes_per_place=limit,
        min_relative_score=0.0,
        max_instances_per_class=max_instances_per_class,
    )


LEFT = {0: (5, 5, 25, 25), 1: (6, 5, 26, 25)}
RIGHT = {0: (50, 30, 70, 50), 1: (51, 30, 71, 50)}


def test_same_place_uses_the_median_overlap_of_the_shared_views() -> None:
    a = _instance(1, 0.9, LEFT)
    inside = _instance(2, 0.8, {0: (8, 8, 20, 20), 1: (8, 8, 20, 20)})  # inside a: overlap 1
    assert same_place(a, inside, 0.5)
    assert not same_place(a, _instance(3, 0.8, RIGHT), 0.5)
    # one view agrees, two do not: the median decides
    mixed = _instance(4, 0.8, {0: LEFT[0], 1: RIGHT[1], 2: (0, 0, 5, 5)})
    a3 = _instance(1, 0.9, {**LEFT, 2: (50, 50, 60, 60)})
    assert not same_place(a3, mixed, 0.5)
    assert not same_place(a, _instance(5, 0.8, {7: LEFT[0]}), 0.5)  # no shared view


def test_classes_per_place_are_bounded_best_first() -> None:
    # five classes compete for the left object, one class sits on the right object
    left = [_instance(k, 0.9 - 0.1 * k, LEFT) for k in range(5)]
    right = _instance(9, 0.3, RIGHT)
    kept = select_instances([*left, right], _places(2))
    assert [i.obj_id for i in kept] == [0, 1, 9]
    unbounded = select_instances([*left, right], _places(None))
    assert sorted(i.obj_id for i in unbounded) == [0, 1, 2, 3, 4, 9]


def test_place_bound_counts_classes_not_instances() -> None:
    a = _instance(1, 0.9, LEFT)
    a_again = _instance(1, 0.85, LEFT)  # a second instance of class 1 at the same place
    b = _instance(2, 0.8, LEFT)
    cfg = _places(2, max_instances_per_class=2)
    assert [(i.obj_id, i.score) for i in select_instances([a, a_again, b], cfg)] == [
        (1, 0.9),
        (1, 0.85),
        (2, 0.8),
    ]


def test_place_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="max_classes_per_place"):
        _places(0)
    with pytest.raises(ValueError, match="place_overlap"):
        PipelineConfig(place_overlap=0.0)


def test_a_class_posed_elsewhere_does_not_take_a_place() -> None:
    # class 1 is posed on the right; at the left place its weaker instance is not posed, so
    # it leaves both of the left place's slots to classes 2 and 3
    right = _instance(1, 0.95, RIGHT)
    left = [_instance(2, 0.9, LEFT), _instance(1, 0.8, LEFT), _instance(3, 0.7, LEFT)]
    kept = select_instances([right, *left], _places(2))
    assert [(i.obj_id, i.score) for i in kept] == [(1, 0.95), (2, 0.9), (3, 0.7)]
    one = select_instances([right, *left], _places(1))
    assert [(i.obj_id, i.score) for i in one] == [(1, 0.95), (2, 0.9)]


def test_relative_score_floor_follows_the_best_instance() -> None:
    insts = [_instance(1, 0.9, LEFT), _instance(2, 0.5, RIGHT), _instance(3, 0.3, {4: LEFT[0]})]
    cfg = PipelineConfig(min_relative_score=0.5)
    assert [i.obj_id for i in select_instances(insts, cfg)] == [1, 2]  # floor 0.45
    assert [i.obj_id for i in select_instances(insts, PipelineConfig(min_relative_score=0))] == [
        1,
        2,
        3,
    ]
    assert select_instances([], cfg) == []
    with pytest.raises(ValueError, match="min_relative_score"):
        PipelineConfig(min_relative_score=1.5)
