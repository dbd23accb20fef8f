"""EvalSelection: targets pick images, objects and the most visible inst_count instances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolsight.data.bop_types import GtInfo, GtInstance
from toolsight.eval.targets import EvalSelection, targets_index


def _gt(idx: int, obj: int, visib: float) -> GtInstance:
    info = GtInfo((0, 0, 1, 1), (0, 0, 1, 1), 1, 1, 1, visib)
    return GtInstance(idx, obj, np.eye(4), info)


class _Fake:
    def gt(self, scene_id: int, im_id: int) -> list[GtInstance]:
        if (scene_id, im_id) != (1, 0):
            return [_gt(0, 1, 0.9)]
        return [_gt(0, 1, 0.2), _gt(1, 2, 0.5), _gt(2, 1, 0.8), _gt(3, 1, 0.6)]


@dataclass
class _Row:
    obj_id: int


def test_targets_select_objects_and_most_visible_instances() -> None:
    targets = [
        {"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 2},
        {"scene_id": 1, "im_id": 5, "obj_id": 1, "inst_count": 1},
    ]
    sel = EvalSelection(_Fake(), targets)  # type: ignore[arg-type]
    assert [g.gt_idx for g in sel.gt(1, 0)] == [2, 3]  # the two most visible of object 1
    assert [g.gt_idx for g in sel.gt(1, 5)] == [0]
    assert sel.gt(1, 9) == []  # not a target image
    assert sel.keep_obj_ids([_Row(1), _Row(2)]) == [_Row(1), _Row(2)]  # a false answer stays
    assert "2 (image, object) entries in 2 images; target objects 1" in sel.describe()
    only2 = EvalSelection(_Fake(), None, obj_ids=[2])  # type: ignore[arg-type]
    assert [g.obj_id for g in only2.gt(1, 0)] == [2]
    assert only2.keep_obj_ids([_Row(1), _Row(2)]) == [_Row(2)]
    everything = EvalSelection(_Fake())  # type: ignore[arg-type]
    assert len(everything.gt(1, 0)) == 4
    assert targets_index(targets + targets[:1])[(1, 0)] == {1: 4}
