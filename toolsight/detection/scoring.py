"""CNOS scoring of masklets against templates (docs/architecture.md step 3).

S_c(m, o) = mean of the top-k (k = 5) cosine similarities between the masklet's descriptor and
the templates of instrument o. All templates of all instruments are stacked into one matrix, so
scoring N masklets is one (N, D) x (D, T_total) product. A masklet keeps its best class (CNOS
assigns the argmax object) when that score reaches the confidence threshold, then per-class NMS
removes masklets overlapping a better-scoring one of the same class.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from toolsight.config_checks import check_at_least, check_choice, check_fraction, check_range
from toolsight.data.frameset import View
from toolsight.detection.descriptors.base import Descriptor, crop_masklet
from toolsight.detection.templates import TemplateSet
from toolsight.detection.types import Masklet


@dataclass(frozen=True)
class ScoringConfig:
    """CNOS scoring settings.

    Attributes:
        top_k: templates averaged per instrument (CNOS: 5).
        threshold: minimum best-class score S_c for a masklet to be kept.
        nms_iou: per-class NMS overlap above which the lower-scoring masklet is dropped
            (None: no NMS).
        nms_mode: overlap measure, "mask" IoU or "bbox" IoU.
        keep_all_classes: False (CNOS): `class_scores` holds only the best class. True: it holds
            every instrument's S_c (multi-view association then takes the argmax of products).
        proposal_weight: `score_view` multiplies every class score by the masklet's proposal
            quality (`Masklet.score`, in [0, 1]) to this power before threshold and NMS: a
            mild tie-breaker between equally similar masklets (classes never change). 0.1 was
            chosen on tuning seeds 7 and 8 (0.1-0.25 raised single-view mask AP on all three
            tuning sets, 0.5 lowered the hard-mode one); 0 = plain CNOS.

    A view's depth, where present, gives the masklets' metric scale; whether depth is used is
    the detection stage's decision (`DetectionConfig.use_depth` drops it from the views).
    (A metric-size pre-filter before describing was measured and removed: it kept 1 192 of
    1 201 proposals on a tuning set, benchmarks/RESULTS.md.)
    """

    top_k: int = 5
    threshold: float = 0.5
    nms_iou: float | None = 0.5
    nms_mode: Literal["mask", "bbox"] = "mask"
    keep_all_classes: bool = False
    proposal_weight: float = 0.1

    def __post_init__(self) -> None:
        check_fraction(self, "proposal_weight")
        check_at_least(self, 1, "top_k")
        check_range(self, "nms_iou", lo=0, hi=1, lo_open=True, allow_none=True)
        check_choice(self, "nms_mode", ("mask", "bbox"))


@dataclass(frozen=True, eq=False)
class TemplateBank:
    """Descriptors of all templates of several instruments, stacked.

    Attributes:
        obj_ids: (C,) instrument ids in column order of `class_scores`.
        descriptors: (R, D) float32, every template variant of every instrument (template-major:
            row t * V_c + v).
        offsets: (C + 1,) row ranges: instrument c owns rows offsets[c]:offsets[c+1].
        n_variants: (C,) variants per template V_c (a template's similarity is the best of its
            variants).
        descriptor_name, descriptor_version: the backend all sets were described with.
        crop_size, crop_margin: the templates' crop settings (`TemplateConfig`); query crops
            are cut the same way (`describe_masklets`), so the two always match.
    """

    obj_ids: tuple[int, ...]
    descriptors: np.ndarray
    offsets: np.ndarray
    n_variants: tuple[int, ...]
    descriptor_name: str
    descriptor_version: str
    crop_size: int
    crop_margin: float

    @classmethod
    def from_sets(
        cls, template_sets: Sequence[TemplateSet] | Mapping[int, TemplateSet]
    ) -> TemplateBank:
        sets = (
            list(template_sets.values())
            if isinstance(template_sets, Mapping)
            else list(template_sets)
        )
        if not sets:
            raise ValueError("template_sets is empty")
        ids = [ts.obj_id for ts in sets]
        if len(set(ids)) != len(ids):
            raise ValueError(f"template_sets has duplicate obj_ids {ids}")
        keys = {(ts.descriptor_name, ts.descriptor_version) for ts in sets}
        if len(keys) != 1:
            raise ValueError(f"template sets were described by different backends: {sorted(keys)}")
        dims = {ts.descriptor_variants.shape[2] for ts in sets}
        if len(dims) != 1:
            raise ValueError(f"template descriptors have different lengths {sorted(dims)}")
        crops = {(ts.config.crop_size, ts.config.crop_margin) for ts in sets}
        if len(crops) != 1:
            raise ValueError(f"template sets were cropped differently: {sorted(crops)}")
        name, version = keys.pop()
        crop_size, crop_margin = crops.pop()
        rows = [ts.descriptor_variants.reshape(-1, ts.descriptor_variants.shape[2]) for ts in sets]
        return cls(
            obj_ids=tuple(ids),
            descriptors=np.ascontiguousarray(np.concatenate(rows), dtype=np.float32),
            offsets=np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64),
            n_variants=tuple(int(ts.descriptor_variants.shape[1]) for ts in sets),
            descriptor_name=name,
            descriptor_version=version,
            crop_size=int(crop_size),
            crop_margin=float(crop_margin),
        )

    def check_descriptor(self, descriptor: Descriptor) -> None:
        """Raise ValueError when `descriptor` is not the backend the templates were built with."""
        if (descriptor.name, descriptor.version) != (self.descriptor_name, self.descriptor_version):
            raise ValueError(
                f"descriptor {descriptor.name} {descriptor.version} does not match the templates' "
                f"{self.descriptor_name} {self.descriptor_version}: rebuild the templates"
            )


_NO_C = np.zeros((0, 0), np.float32)  # cv2.gemm's unused addend (beta = 0)


def class_scores(query: np.ndarray, bank: TemplateBank, top_k: int = 5) -> np.ndarray:
    """CNOS scores: (N, D) query descriptors -> (N, C) float32, column c = mean of the top_k
    cosine similarities to the templates of instrument bank.obj_ids[c] (a template's
    similarity: its best variant; fewer templates than top_k: mean of all)."""
    q = np.asarray(query, dtype=np.float32)
    if q.ndim != 2 or q.shape[1] != bank.descriptors.shape[1]:
        raise ValueError(f"query must be (N, {bank.descriptors.shape[1]}), got {q.shape}")
    if len(q) == 0:
        return np.zeros((0, len(bank.obj_ids)), dtype=np.float32)
    # (N, R): the one matrix product. cv2.gemm (OpenCV's BLAS) gives the same float32 products
    # as `q @ bank.descriptors.T` at a fraction of the CPU: numpy's OpenBLAS runs this size on
    # all cores, which costs 4-10x the single-thread CPU on a loaded 2-core machine.
    sims = np.asarray(
        cv2.gemm(np.ascontiguousarray(q), bank.descriptors, 1.0, _NO_C, 0.0, flags=cv2.GEMM_2_T)
    )
    out = np.zeros((len(q), len(bank.obj_ids)), dtype=np.float32)
    for c in range(len(bank.obj_ids)):
        s = sims[:, bank.offsets[c] : bank.offsets[c + 1]]
        V = bank.n_variants[c]
        if V > 1:  # best variant per template
            s = _best_variant(s.reshape(len(q), -1, V))
        k = min(int(top_k), s.shape[1])
        top = np.partition(s, s.shape[1] - k, axis=1)[:, s.shape[1] - k :]
        out[:, c] = top.mean(axis=1)
    return out


def _best_variant(sims: np.ndarray) -> np.ndarray:
    """(N, T, V) -> (N, T) max over the last axis, as V - 1 elementwise maxima of strided
    slices (the same values as `.max(axis=2)`, ~10x faster: numpy reduces a short inner axis
    one lane at a time)."""
    best = sims[..., 0]
    for j in range(1, sims.shape[-1]):
        best = np.maximum(best, sims[..., j])
    return best


def _bbox_iou_matrix(a: Sequence[Masklet], b: Sequence[Masklet]) -> np.ndarray:
    A = np.array([m.bbox_xywh for m in a], dtype=np.float64).reshape(-1, 4)
    B = np.array([m.bbox_xywh for m in b], dtype=np.float64).reshape(-1, 4)
    x0 = np.maximum(A[:, None, 0], B[None, :, 0])
    y0 = np.maximum(A[:, None, 1], B[None, :, 1])
    x1 = np.minimum(A[:, None, 0] + A[:, None, 2], B[None, :, 0] + B[None, :, 2])
    y1 = np.minimum(A[:, None, 1] + A[:, None, 3], B[None, :, 1] + B[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = A[:, 2] * A[:, 3]
    area_b = B[:, 2] * B[:, 3]
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def mask_iou_matrix(
    masks_a: Sequence[np.ndarray],
    masks_b: Sequence[np.ndarray],
    bboxes_a: Sequence[tuple[int, int, int, int]] | None = None,
    bboxes_b: Sequence[tuple[int, int, int, int]] | None = None,
) -> np.ndarray:
    """(len(a), len(b)) float64 IoU of (H, W) bool masks; only pairs whose bboxes (x, y, w, h)
    overlap are compared pixel-wise (on the overlap of the two bboxes). Given bboxes must
    contain their masks (e.g. `Masklet.bbox_xywh`)."""

    def _bb(m: np.ndarray) -> tuple[int, int, int, int]:
        ys, xs = np.nonzero(m)
        if xs.size == 0:
            return (0, 0, 0, 0)
        return (
            int(xs.min()),
            int(ys.min()),
            int(xs.max() - xs.min() + 1),
            int(ys.max() - ys.min() + 1),
        )

    ba = list(bboxes_a) if bboxes_a is not None else [_bb(m) for m in masks_a]
    bb = list(bboxes_b) if bboxes_b is not None else [_bb(m) for m in masks_b]

    def _area(m: np.ndarray, b: tuple[int, int, int, int]) -> int:
        x, y, w, h = b
        return int(np.count_nonzero(m[y : y + h, x : x + w])) if w else 0

    area_b = [_area(m, b) for m, b in zip(masks_b, bb, strict=True)]
    out = np.zeros((len(masks_a), len(masks_b)))
    for i, (ma, (ax, ay, aw, ah)) in enumerate(zip(masks_a, ba, strict=True)):
        if aw == 0:
            continue
        area_a = _area(ma, (ax, ay, aw, ah))
        for j, (mb, (bx, by, bw, bh)) in enumerate(zip(masks_b, bb, strict=True)):
            if bw == 0 or ax >= bx + bw or bx >= ax + aw or ay >= by + bh or by >= ay + ah:
                continue
            # intersection counted on the bboxes' overlap only; union = |a| + |b| - |a & b|
            x0, y0 = max(ax, bx), max(ay, by)
            x1, y1 = min(ax + aw, bx + bw), min(ay + ah, by + bh)
            inter = int(np.count_nonzero(ma[y0:y1, x0:x1] & mb[y0:y1, x0:x1]))
            if inter:
                out[i, j] = inter / (area_a + area_b[j] - inter)
    return out


def _mask_iou(a: Masklet, b: Masklet, areas: dict[int, int]) -> float:
    """Mask IoU of two masklets (same as `mask_iou_matrix`); areas: id -> pixel count cache."""
    ax, ay, aw, ah = a.bbox_xywh
    bx, by, bw, bh = b.bbox_xywh
    if aw == 0 or bw == 0 or ax >= bx + bw or bx >= ax + aw or ay >= by + bh or by >= ay + ah:
        return 0.0
    x0, y0 = max(ax, bx), max(ay, by)
    x1, y1 = min(ax + aw, bx + bw), min(ay + ah, by + bh)
    inter = int(np.count_nonzero(a.mask[y0:y1, x0:x1] & b.mask[y0:y1, x0:x1]))
    if not inter:
        return 0.0
    for m, (x, y, w, h) in ((a, a.bbox_xywh), (b, b.bbox_xywh)):
        if id(m) not in areas:
            areas[id(m)] = int(np.count_nonzero(m.mask[y : y + h, x : x + w]))
    return inter / (areas[id(a)] + areas[id(b)] - inter)


def nms(
    masklets: Sequence[Masklet], scores: np.ndarray, iou: float, mode: Literal["mask", "bbox"]
) -> list[int]:
    """Greedy NMS: indices of the kept masklets, best score first. scores: (N,) float."""
    order = [int(i) for i in np.argsort(-np.asarray(scores), kind="stable")]
    keep: list[int] = []
    areas: dict[int, int] = {}
    for i in order:
        # IoU only against the kept masklets (lazy): same result as the full matrix, half the cost
        if keep:
            if mode == "bbox":
                row = _bbox_iou_matrix([masklets[i]], [masklets[j] for j in keep])[0]
                if np.any(row > iou):
                    continue
            elif any(_mask_iou(masklets[i], masklets[j], areas) > iou for j in keep):
                continue
        keep.append(i)
    return keep


def assign_scores(
    masklets: Sequence[Masklet],
    scores: np.ndarray,
    obj_ids: Sequence[int],
    config: ScoringConfig | None = None,
) -> list[Masklet]:
    """Threshold + per-class NMS on precomputed (N, C) scores; fills `class_scores` of the
    kept masklets (in place) and returns them, best score first."""
    config = config or ScoringConfig()
    S = np.asarray(scores, dtype=np.float64)
    if S.shape != (len(masklets), len(obj_ids)):
        raise ValueError(f"scores must be ({len(masklets)}, {len(obj_ids)}), got {S.shape}")
    if len(masklets) == 0:
        return []
    best = np.argmax(S, axis=1)
    best_s = S[np.arange(len(S)), best]
    kept: list[int] = []
    for c in range(len(obj_ids)):
        idx = [i for i in range(len(masklets)) if best[i] == c and best_s[i] >= config.threshold]
        if not idx:
            continue
        if config.nms_iou is None:
            kept.extend(idx)
            continue
        sub = nms([masklets[i] for i in idx], best_s[idx], config.nms_iou, config.nms_mode)
        kept.extend(idx[k] for k in sub)
    kept.sort(key=lambda i: -best_s[i])
    out = []
    for i in kept:
        m = masklets[i]
        if config.keep_all_classes:
            m.class_scores = {int(o): float(S[i, c]) for c, o in enumerate(obj_ids)}
        else:
            m.class_scores = {int(obj_ids[best[i]]): float(best_s[i])}
        out.append(m)
    return out


def describe_masklets(
    masklets: Sequence[Masklet],
    view: View,
    descriptor: Descriptor,
    bank: TemplateBank,
    config: ScoringConfig | None = None,
    distances_mm: Sequence[float | None] | None = None,
) -> np.ndarray:
    """(N, D) float32 descriptors of a view's masklets (crops via `crop_masklet`, cut like
    the templates of `bank`).

    distances_mm: optional known camera-frame depth of each masklet's object (e.g. from a
    triangulated instance), mm; overrides the depth image for that masklet.
    """
    config = config or ScoringConfig()
    if distances_mm is not None and len(distances_mm) != len(masklets):
        raise ValueError(f"distances_mm must have {len(masklets)} entries, got {len(distances_mm)}")
    crops = [
        crop_masklet(
            view.rgb,
            m.mask,
            view.depth,
            view.camera,
            crop_size=bank.crop_size,
            margin=bank.crop_margin,
            distance_mm=None if distances_mm is None else distances_mm[i],
            bbox_xywh=m.bbox_xywh,
        )
        for i, m in enumerate(masklets)
    ]
    if not crops:
        return np.zeros((0, 0), dtype=np.float32)
    return np.asarray(descriptor.describe(crops), dtype=np.float32)


def score_view(
    masklets: Sequence[Masklet],
    view: View,
    descriptor: Descriptor,
    bank: TemplateBank,
    config: ScoringConfig | None = None,
) -> list[Masklet]:
    """Describe, score (CNOS S_c times proposal quality ** `proposal_weight`), threshold and
    NMS one view's masklets; returns the kept ones with `class_scores` and `class_evidence`
    (S_c without the quality factor) filled (in place), best first."""
    config = config or ScoringConfig()
    bank.check_descriptor(descriptor)
    if not masklets:
        return []
    q = describe_masklets(masklets, view, descriptor, bank, config)
    S = evidence = class_scores(q, bank, config.top_k)
    if config.proposal_weight > 0:
        quality = np.clip(np.array([m.score for m in masklets], dtype=np.float32), 0.0, 1.0)
        S = S * (quality**config.proposal_weight)[:, None]
    row = {id(m): i for i, m in enumerate(masklets)}
    kept = assign_scores(masklets, S, bank.obj_ids, config)
    col = {o: c for c, o in enumerate(bank.obj_ids)}
    for m in kept:
        m.class_evidence = {o: float(evidence[row[id(m)], col[o]]) for o in m.class_scores}
    return kept
