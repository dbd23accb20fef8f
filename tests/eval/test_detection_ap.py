"""Mask / bbox AP with BOP22 ignore rules, against hand-computed COCO values."""

from __future__ import annotations

import numpy as np
import pytest

from toolsight.eval.coco_results import Detection, bbox_from_mask
from toolsight.eval.detection_ap import GtObject, detection_ap

H, W = 60, 80


def _rect(x: int, y: int, w: int, h: int) -> np.ndarray:
    m = np.zeros((H, W), dtype=bool)
    m[y : y + h, x : x + w] = True
    return m


def _gt(obj_id: int, mask: np.ndarray, visib_fract: float | None = 1.0) -> GtObject:
    return GtObject(obj_id, bbox_from_mask(mask), mask, visib_fract)


def _det(key: tuple[int, int], obj_id: int, mask: np.ndarray, score: float) -> Detection:
    return Detection(key[0], key[1], obj_id, score, bbox_from_mask(mask), mask)


A, B = (1001, 0), (1002, 0)


def _scene() -> dict[tuple[int, int], list[GtObject]]:
    return {
        A: [_gt(1, _rect(5, 5, 20, 10)), _gt(2, _rect(40, 30, 15, 25))],
        B: [_gt(1, _rect(50, 10, 20, 10))],
    }


def _perfect(gts: dict[tuple[int, int], list[GtObject]]) -> list[Detection]:
    return [
        _det(k, g.obj_id, g.mask_visib, 0.9)  # type: ignore[arg-type]
        for k, objs in gts.items()
        for g in objs
    ]


@pytest.mark.parametrize("iou_type", ["segm", "bbox"])
def test_perfect_detections(iou_type: str) -> None:
    gts = _scene()
    r = detection_ap(gts, _perfect(gts), iou_type)  # type: ignore[arg-type]
    assert (r.ap, r.ap50, r.ap75, r.ar) == pytest.approx((1.0, 1.0, 1.0, 1.0))
    assert r.per_class_ap == pytest.approx({1: 1.0, 2: 1.0})
    assert (r.n_gt, r.n_ignored, r.n_detections) == (3, 0, 3)


@pytest.mark.parametrize("iou_type", ["segm", "bbox"])
@pytest.mark.parametrize(
    ("width", "shift", "n_passed"),
    [
        (10, 1, 7),  # IoU 9/11 = 0.818: thresholds 0.50..0.80
        (25, 4, 5),  # IoU 21/29 = 0.724: thresholds 0.50..0.70
        (10, 2, 4),  # IoU 8/12 = 0.667: thresholds 0.50..0.65
        (10, 4, 0),  # IoU 6/14 = 0.429: none
    ],
)
def test_shifted_mask_gives_fraction_of_thresholds(
    iou_type: str, width: int, shift: int, n_passed: int
) -> None:
    # Boxes given explicitly so that box IoU = mask IoU (bbox_from_mask is w = x_max - x_min).
    gts = {A: [GtObject(1, (10, 10, width, 10), _rect(10, 10, width, 10), 1.0)]}
    m = _rect(10 + shift, 10, width, 10)
    dets = [Detection(A[0], A[1], 1, 0.8, (10 + shift, 10, width, 10), m)]
    r = detection_ap(gts, dets, iou_type)  # type: ignore[arg-type]
    iou = (width - shift) / (width + shift)
    assert r.ap == pytest.approx(n_passed / 10)
    assert r.ar == pytest.approx(n_passed / 10)
    assert r.ap50 == pytest.approx(1.0 if iou >= 0.5 else 0.0)
    assert r.ap75 == pytest.approx(1.0 if iou >= 0.75 else 0.0)


def test_false_positive_ranked_first_lowers_ap() -> None:
    gts = {A: [_gt(1, _rect(5, 5, 20, 10))], B: [_gt(1, _rect(50, 10, 20, 10))]}
    fp = _det(A, 1, _rect(40, 40, 10, 10), 0.9)
    tps = [_det(A, 1, _rect(5, 5, 20, 10), 0.8), _det(B, 1, _rect(50, 10, 20, 10), 0.7)]
    # FP, TP, TP: precision 0, 1/2, 2/3 -> interpolated 2/3 at every recall threshold.
    assert detection_ap(gts, [fp, *tps]).ap == pytest.approx(2 / 3)
    # TP, FP, TP: 1.0 for recall <= 0.5 (51 of 101 thresholds), 2/3 above (50 of 101).
    fp_mid = _det(A, 1, _rect(40, 40, 10, 10), 0.75)
    assert detection_ap(gts, [fp_mid, *tps]).ap == pytest.approx((51 + 50 * 2 / 3) / 101)
    # The FP ranked last costs nothing (COCO interpolation).
    assert detection_ap(gts, [_det(A, 1, _rect(40, 40, 10, 10), 0.1), *tps]).ap == pytest.approx(
        1.0
    )


def test_empty_detections_give_zero() -> None:
    r = detection_ap(_scene(), [])
    assert (r.ap, r.ap50, r.ap75, r.ar) == (0.0, 0.0, 0.0, 0.0)
    assert r.per_class_ap == {1: 0.0, 2: 0.0}


def test_undetected_ignored_gt_does_not_count() -> None:
    gts = _scene()
    dets = _perfect(gts)
    gts[B].append(_gt(2, _rect(0, 40, 10, 10), visib_fract=0.05))
    r = detection_ap(gts, dets)
    assert (r.ap, r.ar, r.n_gt, r.n_ignored) == pytest.approx((1.0, 1.0, 3, 1))
    # The same GT when visible enough is a miss: obj 2 recall 1/2.
    gts[B][-1] = _gt(2, _rect(0, 40, 10, 10), visib_fract=0.5)
    r2 = detection_ap(gts, dets)
    assert r2.per_class_ap[2] == pytest.approx(51 / 101)
    assert r2.per_class_ap[1] == pytest.approx(1.0)


def test_detection_of_ignored_gt_is_not_a_false_positive() -> None:
    ignored = _rect(0, 40, 10, 10)
    gts = {A: [_gt(1, _rect(5, 5, 20, 10)), _gt(1, ignored, visib_fract=0.09)]}
    dets = [_det(A, 1, _rect(5, 5, 20, 10), 0.5), _det(A, 1, ignored, 0.9)]
    for iou_type in ("segm", "bbox"):
        assert detection_ap(gts, dets, iou_type).ap == pytest.approx(1.0)  # type: ignore[arg-type]
    # Without the ignore rule the extra detection would be a TP; with an unrelated GT it is an
    # FP ranked first: AP 1/2.
    gts_fp = {A: [_gt(1, _rect(5, 5, 20, 10))]}
    assert detection_ap(gts_fp, dets).ap == pytest.approx(0.5)
    # A second detection of the same ignored GT is a duplicate, hence an FP.
    r = detection_ap(gts, [*dets, _det(A, 1, ignored, 0.95)])
    assert r.ap == pytest.approx(0.5)
    # The threshold is configurable.
    assert detection_ap(gts, dets[:1], visib_fract_min=0.05).ar == pytest.approx(0.5)


def test_all_ignored_gives_nan() -> None:
    gts = {A: [_gt(1, _rect(5, 5, 20, 10), visib_fract=0.0)]}
    r = detection_ap(gts, [])
    assert np.isnan(r.ap) and np.isnan(r.per_class_ap[1]) and r.n_ignored == 1


def test_bbox_ap_uses_amodal_boxes() -> None:
    full = _rect(10, 10, 22, 10)  # box w = 21
    visible = _rect(10, 10, 14, 10)  # occluded on the right: box w = 13, box IoU 13/21 = 0.619
    gts = {A: [GtObject(1, bbox_from_mask(full), visible, 0.62)]}
    amodal = Detection(A[0], A[1], 1, 0.9, bbox_from_mask(full), visible)
    modal = Detection(A[0], A[1], 1, 0.9, bbox_from_mask(visible), visible)
    assert detection_ap(gts, [amodal], "bbox").ap == pytest.approx(1.0)
    assert detection_ap(gts, [modal], "bbox").ap == pytest.approx(0.3)
    assert detection_ap(gts, [modal], "segm").ap == pytest.approx(1.0)


def test_detections_outside_the_evaluated_images_or_objects_are_dropped() -> None:
    gts = {A: [_gt(1, _rect(5, 5, 20, 10))]}
    dets = [
        _det(A, 1, _rect(5, 5, 20, 10), 0.5),
        _det(B, 1, _rect(5, 5, 20, 10), 0.9),
        _det(A, 7, _rect(5, 5, 20, 10), 0.9),
    ]
    r = detection_ap(gts, dets)
    assert r.ap == pytest.approx(1.0) and r.n_detections == 1
    # An image without GT still counts its detections as false positives.
    r2 = detection_ap({**gts, B: []}, dets)
    assert r2.ap == pytest.approx(0.5) and r2.n_detections == 2


def test_errors() -> None:
    gts = {A: [GtObject(1, (0, 0, 5, 5), None, 1.0)]}
    with pytest.raises(ValueError, match="has no mask_visib"):
        detection_ap(gts, [])
    assert detection_ap(
        gts, [Detection(A[0], A[1], 1, 0.5, (0, 0, 5, 5))], "bbox"
    ).ap == pytest.approx(1.0)
    with pytest.raises(ValueError, match="has no mask"):
        detection_ap(_scene(), [Detection(A[0], A[1], 1, 0.5, (0, 0, 5, 5))])
    small = np.ones((10, 10), bool)
    with pytest.raises(ValueError, match="has size"):
        detection_ap(_scene(), [Detection(A[0], A[1], 1, 0.5, (0, 0, 10, 10), small)])
    with pytest.raises(ValueError, match="iou_type"):
        detection_ap(_scene(), [], "keypoints")  # type: ignore[arg-type]
