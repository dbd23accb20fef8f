"""Figures of a written synthetic dataset (tests/data/test_synth.py, test_synth_or.py)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from toolsight.data.bop import BopMultiViewDataset


def instrument_stats(root: Path) -> tuple[float, float]:
    """(median HSV saturation, missing-depth fraction) over visible instrument pixels."""
    ds = BopMultiViewDataset(root)
    sats, missing, total = [], 0, 0
    for sid in ds.scene_ids():
        for im in ds.image_ids(sid):
            rgb = ds.load_rgb(sid, im).astype(np.float32)
            depth = ds.load_depth(sid, im)
            assert depth is not None
            mx, mn = rgb.max(axis=2), rgb.min(axis=2)
            sat = (mx - mn) / np.maximum(mx, 1.0)
            for g in ds.gt(sid, im):
                m = ds.load_mask(sid, im, g.gt_idx, visible=True)
                assert m is not None
                m = cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
                sats.append(sat[m])
                missing += int((depth[m] == 0).sum())
                total += int(m.sum())
    assert total > 200
    return float(np.median(np.concatenate(sats))), missing / total
