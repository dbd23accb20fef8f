"""Scoring oracle for the ablation: a masklet's score is its IoU with the best-matching ground-truth
modal mask, its class that ground truth's obj_id. It isolates proposal quality from the
descriptor: with oracle scores, AP measures only how well the proposals cover the instruments.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from toolsight.detection.scoring import mask_iou_matrix
from toolsight.detection.types import Masklet


def oracle_scores(
    masklets: Sequence[Masklet],
    gt_masks: Sequence[np.ndarray],
    gt_obj_ids: Sequence[int],
    min_iou: float = 0.0,
) -> list[Masklet]:
    """Score one view's masklets by IoU with its ground-truth modal masks (in place).

    Args:
        masklets: the view's masklets.
        gt_masks: (H, W) bool modal (visible) masks of the view's ground-truth instances.
        gt_obj_ids: obj_id of each ground-truth mask.
        min_iou: masklets whose best IoU is not above this get no score and are dropped.
    Returns:
        The scored masklets (class_scores = {obj_id: IoU}), best IoU first.
    """
    if len(gt_masks) != len(gt_obj_ids):
        raise ValueError(
            f"gt_masks ({len(gt_masks)}) and gt_obj_ids ({len(gt_obj_ids)}) differ in length"
        )
    if not 0.0 <= min_iou < 1.0:
        raise ValueError(f"min_iou must be in [0, 1), got {min_iou}")
    for k, g in enumerate(gt_masks):
        if masklets and np.asarray(g).shape != masklets[0].mask.shape:
            raise ValueError(
                f"gt_masks[{k}] has shape {np.asarray(g).shape}, masklets {masklets[0].mask.shape}"
            )
    if not masklets:
        return []
    if not gt_masks:
        for m in masklets:
            m.class_scores = {}
        return []
    ious = mask_iou_matrix(
        [m.mask for m in masklets],
        [np.asarray(g, dtype=bool) for g in gt_masks],
        [m.bbox_xywh for m in masklets],
    )
    out = []
    for m, row in zip(masklets, ious, strict=True):
        j = int(np.argmax(row))
        if row[j] > min_iou:
            m.class_scores = {int(gt_obj_ids[j]): float(row[j])}
            out.append(m)
        else:
            m.class_scores = {}
    out.sort(key=lambda m: -max(m.class_scores.values()))
    return out
