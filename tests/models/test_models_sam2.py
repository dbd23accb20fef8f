"""SAM2 AMG on ONNX Runtime: filters with hand-made logits, and the proposer on stand-ins."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.models.conftest import standin_dirs
from toolsight.data.frameset import View
from toolsight.detection.proposals import create_proposer
from toolsight.detection.proposals.sam2 import Sam2Proposer
from toolsight.geometry.camera import Camera
from toolsight.models.onnx_session import ModelContractError
from toolsight.models.sam2 import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    Sam2AutomaticMaskGenerator,
    Sam2Config,
    Sam2Model,
    box_iou,
    box_nms,
    build_point_grid,
    mask_to_box,
    preprocess_image,
    remove_small_regions,
    stability_score,
)
from toolsight.models.standins import (
    SAM2_ONNXRUNTIME_FILES,
    SAM2_SAMEXPORTER_FILES,
    write_sam2_standins,
)

# two bright rectangles on a dark 128x128 image; the 4x4 prompt grid (16, 48, 80, 112) puts
# one prompt inside each: (48, 48) in A and (80, 80) in B
RECT_A = (slice(40, 56), slice(36, 60))
RECT_B = (slice(66, 94), slice(70, 90))


def _image() -> np.ndarray:
    img = np.full((128, 128, 3), 20, np.uint8)
    img[RECT_A] = 230
    img[RECT_B] = 200
    return img


def _rect_mask(r: tuple[slice, slice]) -> np.ndarray:
    m = np.zeros((128, 128), bool)
    m[r] = True
    return m


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def _view(img: np.ndarray) -> View:
    K = np.array([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]])
    return View(cam_id=7, camera=Camera(K, 128, 128), rgb=img)


@pytest.fixture(scope="module")
def sam2_dirs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sam2")
    return standin_dirs(root, write_sam2_standins, ("samexporter", "onnxruntime"))


# -- pure helpers -----------------------------------------------------------------------------


def test_point_grid_offsets_and_order() -> None:
    g = build_point_grid(4)
    assert g.shape == (16, 2)
    np.testing.assert_allclose(np.unique(g[:, 0]), [0.125, 0.375, 0.625, 0.875])
    np.testing.assert_allclose(g[:4, 1], 0.125)  # x varies fastest
    np.testing.assert_allclose(g[:4, 0], [0.125, 0.375, 0.625, 0.875])
    assert build_point_grid(32).shape == (1024, 2)
    np.testing.assert_allclose(build_point_grid(32).min(), 1 / 64)


def test_stability_score_on_hand_made_logits() -> None:
    # 1D ramp over 10 columns: logits -4.5 ... 4.5; > 1: 4 columns (1.5..4.5), > -1: 6
    ramp = np.tile(np.arange(10, dtype=np.float32) - 4.5, (3, 1))
    assert stability_score(ramp, 0.0, 1.0) == pytest.approx(4 / 6)
    sharp = np.where(np.arange(10) < 5, -10.0, 10.0)[None].repeat(3, axis=0)
    assert stability_score(sharp, 0.0, 1.0) == pytest.approx(1.0)
    batch = np.stack([ramp, sharp, np.full((3, 10), -5.0)])
    np.testing.assert_allclose(stability_score(batch, 0.0, 1.0), [4 / 6, 1.0, 0.0])


def test_mask_to_box_is_inclusive() -> None:
    m = np.zeros((10, 12), bool)
    m[2:5, 3:9] = True
    np.testing.assert_array_equal(mask_to_box(m), [3, 2, 8, 4])
    np.testing.assert_array_equal(mask_to_box(np.zeros((4, 4), bool)), [0, 0, 0, 0])


def test_box_iou_and_nms() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30], [0, 0, 10, 5]], float)
    iou = box_iou(boxes)
    assert iou[0, 1] == pytest.approx(90 / 110)
    assert iou[0, 3] == pytest.approx(0.5)
    assert iou[0, 2] == 0.0
    scores = np.array([0.9, 0.95, 0.8, 0.85])
    # box 1 (best) suppresses box 0 (IoU 0.82 > 0.7); box 3 overlaps box 1 by 45/105 < 0.7
    np.testing.assert_array_equal(box_nms(boxes, scores, 0.7), [1, 3, 2])
    np.testing.assert_array_equal(box_nms(boxes, scores, 0.85), [1, 0, 3, 2])
    np.testing.assert_array_equal(box_nms(boxes, scores, 0.3), [1, 2])
    np.testing.assert_array_equal(box_nms(boxes, scores, 1.0), [1, 0, 3, 2])


def test_remove_small_regions() -> None:
    m = np.zeros((20, 20), bool)
    m[2:12, 2:12] = True  # 100 px
    m[5, 5] = False  # 1 px hole
    m[15:17, 15:17] = True  # 4 px island
    filled, changed = remove_small_regions(m, 10, "holes")
    assert changed and filled[5, 5] and filled[15, 15]
    cleaned, changed = remove_small_regions(filled, 10, "islands")
    assert changed and not cleaned[15:17, 15:17].any() and cleaned[2:12, 2:12].all()
    same, changed = remove_small_regions(cleaned, 10, "islands")
    assert not changed and np.array_equal(same, cleaned)


def test_preprocess_resizes_and_normalises() -> None:
    img = np.zeros((30, 50, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 255, 128, 0
    x = preprocess_image(img)
    assert x.shape == (1, 3, 1024, 1024) and x.dtype == np.float32
    expected = (np.array([255, 128, 0]) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    np.testing.assert_allclose(x[0, :, 500, 700], expected, rtol=1e-5)
    with pytest.raises(ValueError, match="uint8"):
        preprocess_image(img.astype(np.float32))


# -- through the ONNX stand-ins ----------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["samexporter", "onnxruntime"])
def test_proposer_finds_the_prompted_objects(sam2_dirs: dict[str, Path], fmt: str) -> None:
    proposer = create_proposer(
        "sam2", models_dir=sam2_dirs[fmt], config=Sam2Config(points_per_side=4)
    )
    assert isinstance(proposer, Sam2Proposer) and proposer.model.format == fmt
    masklets = proposer.propose(_view(_image()))
    assert len(masklets) == 2
    truth = [_rect_mask(RECT_A), _rect_mask(RECT_B)]
    for m in masklets:
        assert m.cam_id == 7 and m.mask.shape == (128, 128) and m.mask.dtype == bool
        assert max(_iou(m.mask, t) for t in truth) > 0.95
        assert m.score == pytest.approx(0.95, abs=0.01)
    assert {int(np.argmax([_iou(m.mask, t) for t in truth])) for m in masklets} == {0, 1}
    assert masklets[0].bbox_xywh in ((36, 40, 24, 16), (70, 66, 20, 28))


def test_iou_and_stability_filters_through_the_model(sam2_dirs: dict[str, Path]) -> None:
    model = Sam2Model(sam2_dirs["samexporter"])
    img = _image()
    # the small-disc mask (radius 5 px here) has predicted IoU 0.7: only kept below 0.8
    low = Sam2AutomaticMaskGenerator(model, Sam2Config(points_per_side=4, pred_iou_thresh=0.6))
    masks = low.generate(img)
    assert len(masks) == 4
    discs = [m for m in masks if m.predicted_iou < 0.8]
    assert len(discs) == 2
    for d in discs:
        assert 60 <= d.area <= 100  # ~pi * 5^2
        assert np.hypot(*(np.argwhere(d.mask).mean(axis=0)[::-1] - d.point)) < 1.0
    # the soft mask (stability ~0.04) only appears when the stability filter is off
    loose = Sam2AutomaticMaskGenerator(
        model, Sam2Config(points_per_side=4, stability_score_thresh=0.0, box_nms_thresh=1.0)
    ).generate(img)
    assert len(loose) == 4
    assert sorted(m.stability_score < 0.5 for m in loose) == [False, False, True, True]
    # prompts on the dark background never pass (predicted IoU ~0)
    assert {tuple(m.point) for m in loose} == {(48.0, 48.0), (80.0, 80.0)}


def test_mixed_export_formats_are_rejected(sam2_dirs: dict[str, Path], tmp_path: Path) -> None:
    shutil.copy(sam2_dirs["samexporter"] / SAM2_SAMEXPORTER_FILES[0], tmp_path)
    shutil.copy(sam2_dirs["onnxruntime"] / SAM2_ONNXRUNTIME_FILES[1], tmp_path)
    with pytest.raises(ModelContractError, match="matching pair"):
        Sam2Model(tmp_path)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="points_per_side"):
        Sam2Config(points_per_side=0)
    with pytest.raises(ValueError, match="stability_score_thresh"):
        Sam2Config(stability_score_thresh=1.5)
