"""Mask and bbox average precision (COCO AP over IoU 0.50:0.95) under BOP22 conventions.

Ground truths with `visib_fract` below a threshold (0.1 in BOP22) are *ignored*: a missed ignored
GT is not a miss, and a detection matched to one is neither a true nor a false positive. Stock
`COCOeval._prepare` overwrites every `gt["ignore"]` with `gt["iscrowd"]`, so the flags are
reapplied after it in `_BopCOCOeval` (the BOP toolkit patches `_prepare` for the same reason).
bbox AP compares the amodal GT box (`bbox_obj`) with the detection box; mask AP compares modal
masks. The COCO structures are built in memory and pycocotools' prints are silenced.
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from toolsight.eval.coco_results import Detection, encode_rle

IouType = Literal["segm", "bbox"]


@dataclass(frozen=True, eq=False)
class GtObject:
    """A ground-truth instance for detection evaluation.

    obj_id: object (category) id. bbox_obj: amodal box [x, y, w, h], pixels. mask_visib: modal
    mask (H, W) bool, or None (then only bbox AP can be computed). visib_fract: visible fraction
    in [0, 1], or None when unknown (never ignored).
    """

    obj_id: int
    bbox_obj: tuple[float, float, float, float]
    mask_visib: np.ndarray | None = None
    visib_fract: float | None = None


@dataclass(frozen=True)
class APResult:
    """COCO-style figures (fractions in [0, 1]; NaN where no non-ignored GT exists).

    ap: AP over IoU 0.50:0.95 (maxDets 100, all areas). ap50 / ap75: AP at IoU 0.5 / 0.75.
    ar: AR over IoU 0.50:0.95 at 100 detections per image. per_class_ap: obj_id -> AP.
    n_gt / n_ignored: GT instances counted / ignored. n_detections: detections evaluated.
    ap_per_iou: (IoU threshold, AP at that threshold) for the 10 thresholds 0.50:0.05:0.95
    (empty when there is no GT); `ap` is their mean.
    """

    iou_type: str
    ap: float
    ap50: float
    ap75: float
    ar: float
    per_class_ap: dict[int, float] = field(default_factory=dict)
    n_gt: int = 0
    n_ignored: int = 0
    n_detections: int = 0
    ap_per_iou: tuple[tuple[float, float], ...] = ()


class _BopCOCOeval(COCOeval):
    """COCOeval whose GT `ignore` flags come from `ignore_ids` (annotation ids), not `iscrowd`."""

    def __init__(self, coco_gt: COCO, coco_dt: COCO, iou_type: str, ignore_ids: set[int]):
        super().__init__(coco_gt, coco_dt, iou_type)
        self._ignore_ids = set(ignore_ids)

    def _prepare(self) -> None:
        super()._prepare()
        for anns in self._gts.values():
            for gt in anns:
                gt["ignore"] = int(gt["id"] in self._ignore_ids or bool(gt.get("iscrowd", 0)))


def _mean_valid(a: np.ndarray) -> float:
    v = a[a > -1]
    return float(np.mean(v)) if v.size else math.nan


def _make_coco(dataset: dict[str, Any]) -> COCO:
    coco = COCO()
    coco.dataset = dataset
    coco.createIndex()
    return coco


def _bbox_area(b: Sequence[float]) -> float:
    return float(b[2]) * float(b[3])


def detection_ap(
    gts: Mapping[tuple[int, int], Sequence[GtObject]],
    detections: Sequence[Detection],
    iou_type: IouType = "segm",
    visib_fract_min: float = 0.1,
    obj_ids: Sequence[int] | None = None,
) -> APResult:
    """COCO AP of `detections` against `gts` with BOP22 ignore rules.

    Args:
        gts: (scene_id, im_id) -> GT instances of that image; the keys are the images evaluated
            (an image without GT is given as an empty list). Detections on other images are
            dropped.
        detections: detections; their `mask` is needed for `iou_type="segm"`.
        iou_type: "segm" (modal masks) or "bbox" (amodal boxes).
        visib_fract_min: GTs with `visib_fract` below this are ignored.
        obj_ids: categories evaluated (default: those of the GT); detections of other objects
            are dropped, as COCOeval does.
    """
    if iou_type not in ("segm", "bbox"):
        raise ValueError(f"iou_type must be 'segm' or 'bbox', got {iou_type!r}")
    img_index = {key: i + 1 for i, key in enumerate(sorted(gts))}
    cats = (
        sorted({int(o) for o in obj_ids})
        if obj_ids is not None
        else sorted({g.obj_id for objs in gts.values() for g in objs})
    )
    cat_set = set(cats)
    annotations, ignore_ids, sizes, n_gt = _gt_annotations(
        gts, img_index, cat_set, iou_type, visib_fract_min
    )
    results = _detection_results(detections, img_index, cat_set, iou_type, sizes)
    if not cats or n_gt == 0:
        nan = math.nan
        return APResult(
            iou_type, nan, nan, nan, nan, {c: nan for c in cats}, 0, len(ignore_ids), len(results)
        )
    ev = _evaluate(img_index, sizes, cats, annotations, results, iou_type, ignore_ids)
    p = ev.params
    a_all = p.areaRngLbl.index("all")
    m_100 = p.maxDets.index(100)
    prec = ev.eval["precision"][:, :, :, a_all, m_100]  # (T, R, K)
    rec = ev.eval["recall"][:, :, a_all, m_100]  # (T, K)
    t50 = int(np.argmin(np.abs(p.iouThrs - 0.5)))
    t75 = int(np.argmin(np.abs(p.iouThrs - 0.75)))
    per_class = {c: _mean_valid(prec[:, :, k]) for k, c in enumerate(cats)}
    return APResult(
        iou_type=iou_type,
        ap=_mean_valid(prec),
        ap50=_mean_valid(prec[t50]),
        ap75=_mean_valid(prec[t75]),
        ar=_mean_valid(rec),
        per_class_ap=per_class,
        n_gt=n_gt,
        n_ignored=len(ignore_ids),
        n_detections=len(results),
        ap_per_iou=tuple(
            (round(float(t), 2), _mean_valid(prec[i])) for i, t in enumerate(p.iouThrs)
        ),
    )


def _gt_annotations(
    gts: Mapping[tuple[int, int], Sequence[GtObject]],
    img_index: Mapping[tuple[int, int], int],
    cat_set: set[int],
    iou_type: IouType,
    visib_fract_min: float,
) -> tuple[list[dict[str, Any]], set[int], dict[int, tuple[int, int]], int]:
    """COCO GT annotations of the evaluated categories: (annotations, ids of the ignored ones,
    image id -> mask (height, width), number of GTs counted)."""
    annotations: list[dict[str, Any]] = []
    ignore_ids: set[int] = set()
    sizes: dict[int, tuple[int, int]] = {}
    n_gt = 0
    for key, img_id in img_index.items():
        hw: tuple[int, int] | None = None
        for g in gts[key]:
            if g.obj_id not in cat_set:
                continue
            ann_id = len(annotations) + 1  # COCOeval uses 0 for "no match": ids start at 1
            ann: dict[str, Any] = {
                "id": ann_id,
                "image_id": img_id,
                "category_id": int(g.obj_id),
                "bbox": [float(v) for v in g.bbox_obj],
                "iscrowd": 0,
            }
            if iou_type == "segm":
                if g.mask_visib is None:
                    raise ValueError(
                        f"gts[{key}]: obj_id {g.obj_id} has no mask_visib, needed for mask AP"
                    )
                rle = encode_rle(g.mask_visib)
                if hw is not None and hw != (rle["size"][0], rle["size"][1]):
                    raise ValueError(f"gts[{key}]: masks of one image must share one size")
                hw = (rle["size"][0], rle["size"][1])
                ann["segmentation"] = rle
                ann["area"] = float(np.count_nonzero(g.mask_visib))
            else:
                ann["area"] = _bbox_area(ann["bbox"])
            if g.visib_fract is not None and g.visib_fract < visib_fract_min:
                ignore_ids.add(ann_id)
            else:
                n_gt += 1
            annotations.append(ann)
        if hw is not None:
            sizes[img_id] = hw
    return annotations, ignore_ids, sizes, n_gt


def _detection_results(
    detections: Sequence[Detection],
    img_index: Mapping[tuple[int, int], int],
    cat_set: set[int],
    iou_type: IouType,
    sizes: dict[int, tuple[int, int]],
) -> list[dict[str, Any]]:
    """COCO results of the detections on evaluated images and categories; an image without
    GT masks takes its size from its first detection mask (added to `sizes`)."""
    results: list[dict[str, Any]] = []
    for d in detections:
        img_id_d = img_index.get((int(d.scene_id), int(d.im_id)))
        if img_id_d is None or int(d.obj_id) not in cat_set:
            continue
        res: dict[str, Any] = {
            "id": len(results) + 1,
            "image_id": img_id_d,
            "category_id": int(d.obj_id),
            "score": float(d.score),
            "bbox": [float(v) for v in d.bbox_xywh],
            "iscrowd": 0,
        }
        if iou_type == "segm":
            d_rle = d.rle
            if d_rle is None:
                raise ValueError(
                    f"detection of obj_id {d.obj_id} in image {(d.scene_id, d.im_id)} has no "
                    "mask, needed for mask AP"
                )
            size = sizes.setdefault(img_id_d, (int(d_rle["size"][0]), int(d_rle["size"][1])))
            if tuple(d_rle["size"]) != size:
                raise ValueError(
                    f"detection mask of obj_id {d.obj_id} in image {(d.scene_id, d.im_id)} has "
                    f"size {tuple(d_rle['size'])}, other masks of that image {size}"
                )
            res["segmentation"] = {"size": d_rle["size"], "counts": d_rle["counts"].encode()}
            res["area"] = float(mask_utils.area(res["segmentation"]))
        else:
            res["area"] = _bbox_area(res["bbox"])
        results.append(res)
    return results


def _evaluate(
    img_index: Mapping[tuple[int, int], int],
    sizes: Mapping[int, tuple[int, int]],
    cats: list[int],
    annotations: list[dict[str, Any]],
    results: list[dict[str, Any]],
    iou_type: IouType,
    ignore_ids: set[int],
) -> _BopCOCOeval:
    """Run COCOeval (evaluate + accumulate) with its prints silenced."""
    # pycocotools' annToRLE reads every image's height/width, even for RLE annotations.
    images = [
        {"id": i, "height": sizes.get(i, (0, 0))[0], "width": sizes.get(i, (0, 0))[1]}
        for i in img_index.values()
    ]
    categories = [{"id": c, "name": str(c)} for c in cats]
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = _make_coco(
            {"images": images, "annotations": annotations, "categories": categories}
        )
        coco_dt = _make_coco({"images": images, "annotations": results, "categories": categories})
        ev = _BopCOCOeval(coco_gt, coco_dt, iou_type, ignore_ids)
        ev.params.imgIds = sorted(img_index.values())
        ev.params.catIds = cats
        ev.evaluate()
        ev.accumulate()
    return ev


__all__ = ["APResult", "GtObject", "IouType", "detection_ap"]
