"""BOP22 COCO detection JSON: RLE, round trip, format and errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from toolsight.eval.coco_results import (
    Detection,
    bbox_from_mask,
    decode_rle,
    encode_rle,
    read_coco_json,
    write_coco_json,
)


def _mask(h: int = 30, w: int = 40) -> np.ndarray:
    m = np.zeros((h, w), dtype=bool)
    m[5:12, 8:20] = True
    m[20, 35] = True
    return m


def test_rle_round_trip_and_json_ready() -> None:
    m = _mask()
    rle = encode_rle(m)
    assert rle["size"] == [30, 40] and isinstance(rle["counts"], str)
    json.dumps(rle)
    np.testing.assert_array_equal(decode_rle(rle), m)
    np.testing.assert_array_equal(decode_rle({**rle, "counts": rle["counts"].encode()}), m)


def test_uncompressed_rle_is_accepted() -> None:
    m = np.zeros((3, 2), dtype=bool)
    m[1:, 1] = True  # column-major runs: 4 zeros, 2 ones
    det = Detection(1, 2, 3, 0.5, (1, 1, 1, 2), {"size": [3, 2], "counts": [4, 2]})
    np.testing.assert_array_equal(det.mask_array(), m)


def test_bbox_from_mask() -> None:
    # BOP convention (bop_toolkit calc_2d_bbox): w = x_max - x_min.
    assert bbox_from_mask(_mask()) == (8.0, 5.0, 27.0, 15.0)
    one = np.zeros((4, 4), bool)
    one[2, 1] = True
    assert bbox_from_mask(one) == (1.0, 2.0, 0.0, 0.0)
    assert bbox_from_mask(np.zeros((4, 4), bool)) == (0.0, 0.0, 0.0, 0.0)


def test_round_trip(tmp_path: Path) -> None:
    m = _mask()
    dets = [
        Detection(1001, 7, 3, 0.9, bbox_from_mask(m), m, 0.25),
        Detection(1002, 8, 4, 0.1, (1.5, 2.5, 10.0, 20.0), None),
    ]
    path = tmp_path / "dets.json"
    write_coco_json(path, dets)
    raw = json.loads(path.read_text())
    assert raw[0] == {
        "scene_id": 1001,
        "image_id": 7,
        "category_id": 3,
        "score": 0.9,
        "bbox": [8.0, 5.0, 27.0, 15.0],
        "segmentation": encode_rle(m),
        "time": 0.25,
    }
    assert "segmentation" not in raw[1] and raw[1]["time"] == -1.0
    back = read_coco_json(path)
    assert [(d.scene_id, d.im_id, d.obj_id, d.score, d.bbox_xywh, d.time_s) for d in back] == [
        (d.scene_id, d.im_id, d.obj_id, d.score, d.bbox_xywh, d.time_s) for d in dets
    ]
    np.testing.assert_array_equal(back[0].mask_array(), m)
    assert back[1].mask_array() is None and back[1].rle is None


def test_read_errors_name_the_entry(tmp_path: Path) -> None:
    path = tmp_path / "d.json"
    good = {"scene_id": 1, "image_id": 2, "category_id": 3, "score": 0.5, "bbox": [0, 0, 1, 1]}
    path.write_text(json.dumps([good, {k: v for k, v in good.items() if k != "score"}]))
    with pytest.raises(ValueError, match=r"d\.json\[1\]: missing key 'score'"):
        read_coco_json(path)
    path.write_text(json.dumps([{**good, "bbox": [0, 0, 1]}]))
    with pytest.raises(ValueError, match=r"d\.json\[0\]: bbox_xywh must be 4 finite values"):
        read_coco_json(path)
    path.write_text(json.dumps([{**good, "segmentation": [[0, 0, 1, 1, 1, 0]]}]))
    with pytest.raises(ValueError, match=r"\[0\]: segmentation must be an RLE object"):
        read_coco_json(path)
    path.write_text(json.dumps({"a": 1}))
    with pytest.raises(ValueError, match="expected a JSON list"):
        read_coco_json(path)
    path.write_text("[{")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_coco_json(path)


def test_detection_validation() -> None:
    with pytest.raises(ValueError, match="width/height must be >= 0"):
        Detection(1, 2, 3, 0.5, (0, 0, -1, 2))
    with pytest.raises(ValueError, match="mask must have shape"):
        Detection(1, 2, 3, 0.5, (0, 0, 1, 2), np.zeros(4, bool))
    with pytest.raises(ValueError, match="mask must be an"):
        Detection(1, 2, 3, 0.5, (0, 0, 1, 2), [1, 2])  # type: ignore[arg-type]


def test_decode_matches_pycocotools_on_random_masks() -> None:
    from pycocotools import mask as mask_utils

    rng = np.random.default_rng(0)
    for i in range(60):
        h, w = (int(v) for v in rng.integers(1, 70, 2))
        m = rng.random((h, w)) < rng.random()
        if i % 3 == 0:  # long runs exercise multi-character counts
            m = np.zeros((h, w), bool)
            m[rng.integers(0, h) :, rng.integers(0, w) :] = True
        rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
        np.testing.assert_array_equal(decode_rle(rle), m)
    big = np.zeros((600, 800), bool)
    big[50:590, 3:700] = True
    np.testing.assert_array_equal(decode_rle(encode_rle(big)), big)
    with pytest.raises(ValueError, match="counts cover"):
        decode_rle({"size": [3, 3], "counts": encode_rle(big)["counts"]})
