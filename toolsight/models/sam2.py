"""SAM2 automatic mask generation on ONNX Runtime (docs/architecture.md step 2, paper settings).

Two export formats are accepted, told apart by tensor names at load time:

- samexporter (`python -m samexporter.export_sam2`): encoder `image` -> `high_res_feats_0`,
  `high_res_feats_1`, `image_embed`; decoder (those three, `point_coords` [L,P,2],
  `point_labels` [L,P] float, `mask_input` [L,1,256,256], `has_mask_input` [1]) -> `masks`
  [L,3,256,256] logits, `iou_predictions` [L,3].
- onnxruntime's own export (`onnxruntime/python/tools/transformers/models/sam2`): encoder
  `image` -> `image_features_0`, `image_features_1`, `image_embeddings`; decoder takes int32
  `point_labels`, `input_masks`, `has_input_masks` [L] and `original_image_size` [2] and returns
  bool `masks`, `iou_predictions` and `low_res_masks` [L,M,256,256] logits (M = 3 for the
  `--multimask_output` export `*_decoder_multi.onnx`, else 1). toolsight uses `low_res_masks`.

File discovery in a models directory (or its `sam2/` subfolder): the encoder is the one file
matching `*encoder*.onnx`, the decoder `*decoder_multi*.onnx`, else `*decoder*.onnx`, e.g.
`sam2_hiera_tiny.encoder.onnx` + `sam2_hiera_tiny.decoder.onnx` (samexporter) or
`sam2_hiera_tiny_image_encoder.onnx` + `sam2_hiera_tiny_decoder_multi.onnx` (onnxruntime).
Pass `encoder_path=` / `decoder_path=` when a directory holds several variants.

Automatic mask generation follows SAM2's `SAM2AutomaticMaskGenerator` with its defaults (no
multi-crop layers, no mask-to-mask refinement): an n x n point grid (offset 1/(2n)), batches of
single-point prompts, all M masks per prompt, keep predicted IoU > 0.8, stability score
(area at logit > +1 over area at logit > -1) >= 0.95, box NMS at IoU 0.7 ranked by predicted IoU,
optional small-region removal. Logits are resized bilinearly from 256x256 to the image size and
thresholded at 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from toolsight.config_checks import check_at_least, check_fraction, check_positive
from toolsight.models.onnx_session import (
    Contract,
    ModelContractError,
    OnnxModel,
    TensorSpec,
    describe_contracts,
    find_model_file,
    load_session_any,
)
from toolsight.suppression import greedy_keep

IMAGE_SIZE = 1024
LOW_RES = 256
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)

_F = "float32"
_FEATS_SAMEXPORTER = ("high_res_feats_0", "high_res_feats_1", "image_embed")
_FEATS_ORT = ("image_features_0", "image_features_1", "image_embeddings")
_FEAT_SHAPES = ((1, 32, 256, 256), (1, 64, 128, 128), (1, 256, 64, 64))

ENCODER_CONTRACTS: dict[str, Contract] = {
    fmt: (
        {"image": TensorSpec(_F, (1, 3, IMAGE_SIZE, IMAGE_SIZE))},
        {n: TensorSpec(_F, s) for n, s in zip(names, _FEAT_SHAPES, strict=True)},
    )
    for fmt, names in (("samexporter", _FEATS_SAMEXPORTER), ("onnxruntime", _FEATS_ORT))
}

DECODER_CONTRACTS: dict[str, Contract] = {
    "samexporter": (
        {
            "image_embed": TensorSpec(_F, _FEAT_SHAPES[2]),
            "high_res_feats_0": TensorSpec(_F, _FEAT_SHAPES[0]),
            "high_res_feats_1": TensorSpec(_F, _FEAT_SHAPES[1]),
            "point_coords": TensorSpec(_F, ("L", "P", 2)),
            "point_labels": TensorSpec(_F, ("L", "P")),
            "mask_input": TensorSpec(_F, ("L", 1, LOW_RES, LOW_RES)),
            "has_mask_input": TensorSpec(_F, (1,)),
        },
        {
            "masks": TensorSpec(_F, ("L", "M", LOW_RES, LOW_RES)),
            "iou_predictions": TensorSpec(_F, ("L", "M")),
        },
    ),
    "onnxruntime": (
        {
            "image_features_0": TensorSpec(_F, _FEAT_SHAPES[0]),
            "image_features_1": TensorSpec(_F, _FEAT_SHAPES[1]),
            "image_embeddings": TensorSpec(_F, _FEAT_SHAPES[2]),
            "point_coords": TensorSpec(_F, ("L", "P", 2)),
            "point_labels": TensorSpec("int32", ("L", "P")),
            "input_masks": TensorSpec(_F, ("L", 1, LOW_RES, LOW_RES)),
            "has_input_masks": TensorSpec(_F, ("L",)),
            "original_image_size": TensorSpec("int32", (2,)),
        },
        {
            "iou_predictions": TensorSpec(_F, ("L", "M")),
            "low_res_masks": TensorSpec(_F, ("L", "M", LOW_RES, LOW_RES)),
        },
    ),
}

ENCODER_PATTERNS = ("*encoder*.onnx",)
DECODER_PATTERNS = ("*decoder_multi*.onnx", "*decoder*.onnx")


@dataclass(frozen=True)
class Sam2Config:
    """Automatic mask generation settings (defaults = SAM2's AMG defaults, as in the paper).

    Attributes:
        points_per_side: n of the n x n prompt grid.
        points_per_batch: single-point prompts per decoder call.
        pred_iou_thresh: keep masks with predicted IoU > this (0 disables).
        stability_score_thresh: keep masks with stability score >= this (0 disables).
        stability_score_offset: logit offset of the stability score.
        mask_threshold: logit threshold of the binary mask.
        box_nms_thresh: box IoU above which the lower-ranked mask is suppressed (>= 1 disables).
        min_mask_region_area: remove islands and fill holes smaller than this (pixels of the
            original image; 0 disables), then NMS again preferring unchanged masks.
        multimask_output: use all M masks per prompt (SAM2 AMG); False keeps only the first.
    """

    points_per_side: int = 32
    points_per_batch: int = 64
    pred_iou_thresh: float = 0.8
    stability_score_thresh: float = 0.95
    stability_score_offset: float = 1.0
    mask_threshold: float = 0.0
    box_nms_thresh: float = 0.7
    min_mask_region_area: int = 0
    multimask_output: bool = True

    def __post_init__(self) -> None:
        check_at_least(self, 1, "points_per_side", "points_per_batch")
        check_fraction(self, "stability_score_thresh")
        check_positive(self, "stability_score_offset", "box_nms_thresh")
        check_at_least(self, 0, "min_mask_region_area")


@dataclass
class Sam2Mask:
    """One generated mask.

    Attributes:
        mask: (H, W) bool, original image size.
        box_xyxy: (4,) int (x0, y0, x1, y1), inclusive max corner (SAM convention).
        predicted_iou: decoder's IoU prediction.
        stability_score: area(logit > thr + offset) / area(logit > thr - offset).
        point: (2,) float (x, y) prompt point, original image pixels.
    """

    mask: np.ndarray
    box_xyxy: np.ndarray
    predicted_iou: float
    stability_score: float
    point: np.ndarray

    @property
    def area(self) -> int:
        return int(self.mask.sum())


@dataclass
class Sam2Embedding:
    """Encoder output of one image: the three feature maps and the original (H, W)."""

    features: tuple[np.ndarray, np.ndarray, np.ndarray]
    image_size: tuple[int, int]


# -- pure helpers (unit-tested with hand-made logits) ----------------------------------------


def preprocess_image(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (1, 3, 1024, 1024) float32: plain resize (no aspect-preserving
    pad, as SAM2; bilinear with antialiasing like torchvision's `Resize`), /255, ImageNet
    mean/std, CHW."""
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {img.dtype} {img.shape}")
    r = np.asarray(Image.fromarray(img).resize((IMAGE_SIZE, IMAGE_SIZE), Image.Resampling.BILINEAR))
    x = (r.astype(np.float32) * np.float32(1.0 / 255.0) - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def build_point_grid(n: int) -> np.ndarray:
    """(n*n, 2) float64 (x, y) in [0, 1]: n points per side with offset 1/(2n) (SAM2)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    offset = 1.0 / (2 * n)
    side = np.linspace(offset, 1.0 - offset, n)
    xs = np.tile(side[None, :], (n, 1))
    ys = np.tile(side[:, None], (1, n))
    return np.stack([xs.reshape(-1), ys.reshape(-1)], axis=1)


def stability_score(logits: np.ndarray, mask_threshold: float, offset: float) -> np.ndarray:
    """Stability of (..., H, W) logits -> (...,) float64: |logit > thr+off| / |logit > thr-off|
    (0 where the looser mask is empty)."""
    x = np.asarray(logits)
    inter = (x > mask_threshold + offset).sum(axis=(-1, -2)).astype(np.float64)
    union = (x > mask_threshold - offset).sum(axis=(-1, -2)).astype(np.float64)
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def mask_to_box(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (4,) int64 (x0, y0, x1, y1) inclusive; zeros for an empty mask (SAM)."""
    m = np.asarray(mask, dtype=bool)
    cols = np.flatnonzero(m.any(axis=0))
    rows = np.flatnonzero(m.any(axis=1))
    if cols.size == 0:
        return np.zeros(4, dtype=np.int64)
    return np.array([cols[0], rows[0], cols[-1], rows[-1]], dtype=np.int64)


def box_iou(boxes: np.ndarray) -> np.ndarray:
    """(N, 4) xyxy -> (N, N) IoU with area (x1-x0)*(y1-y0), as torchvision's box_iou."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    area = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    lt = np.maximum(b[:, None, :2], b[None, :, :2])
    rb = np.minimum(b[:, None, 2:], b[None, :, 2:])
    wh = np.clip(rb - lt, 0, None)
    inter = wh[..., 0] * wh[..., 1]
    union = area[:, None] + area[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def box_nms(boxes: np.ndarray, scores: np.ndarray, iou_thresh: float) -> np.ndarray:
    """Greedy NMS: indices of kept boxes, by descending score (stable for ties); a box is
    suppressed when its IoU with a kept higher-ranked box is > `iou_thresh`."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(s) != len(np.asarray(boxes).reshape(-1, 4)):
        raise ValueError("boxes and scores must have the same length")
    order = np.argsort(-s, kind="stable")
    if iou_thresh >= 1.0 or len(order) == 0:
        return order
    iou = box_iou(np.asarray(boxes)[order])
    return order[greedy_keep(iou > iou_thresh)]


def remove_small_regions(mask: np.ndarray, area_thresh: int, mode: str) -> tuple[np.ndarray, bool]:
    """Remove islands (`mode="islands"`) or fill holes (`mode="holes"`) with fewer than
    `area_thresh` pixels; returns (mask, changed). As SAM's `remove_small_regions`."""
    if mode not in ("holes", "islands"):
        raise ValueError(f"mode must be 'holes' or 'islands', got {mode!r}")
    m = np.asarray(mask, dtype=bool)
    correct_holes = mode == "holes"
    working = (correct_holes ^ m).astype(np.uint8)
    n, regions, stats, _ = cv2.connectedComponentsWithStats(working, connectivity=8)
    sizes = stats[:, cv2.CC_STAT_AREA][1:]
    small = [i + 1 for i, s in enumerate(sizes) if s < area_thresh]
    if not small:
        return m, False
    fill = [0] + small
    if not correct_holes:
        fill = [i for i in range(n) if i not in fill]
        if not fill:  # every region is small: keep the largest
            fill = [int(np.argmax(sizes)) + 1]
    return np.isin(regions, fill), True


# -- model ------------------------------------------------------------------------------------


class Sam2Model:
    """SAM2 image encoder + mask decoder ONNX pair.

    Args:
        models_dir: directory holding the two files (see the module docstring for names).
        encoder_path, decoder_path: explicit files (override the directory search).
        providers: see `toolsight.models.onnx_session.resolve_providers` (default CPU).
        threads: ONNX Runtime intra-op threads (None: its default).
    Raises:
        ModelFileError: a file is missing. ModelContractError: a file has other tensors, or the
        encoder and decoder are of different export formats.
    """

    def __init__(
        self,
        models_dir: str | Path | None = None,
        *,
        encoder_path: str | Path | None = None,
        decoder_path: str | Path | None = None,
        providers: str | Sequence[str] | None = None,
        threads: int | None = None,
    ) -> None:
        # both files are located before either is loaded (a missing file is reported first)
        parts = (
            ("SAM2 image encoder", ENCODER_PATTERNS, ENCODER_CONTRACTS, encoder_path),
            ("SAM2 mask decoder", DECODER_PATTERNS, DECODER_CONTRACTS, decoder_path),
        )
        enc_file, dec_file = [
            find_model_file(
                models_dir,
                patterns,
                what=what,
                expected=describe_contracts(cons),
                subdir="sam2",
                explicit=explicit,
            )
            for what, patterns, cons, explicit in parts
        ]
        encoder, decoder = [
            load_session_any(
                file, cons, what=what, models_dir=models_dir, providers=providers, threads=threads
            )
            for file, (what, _, cons, _) in zip((enc_file, dec_file), parts, strict=True)
        ]
        self.encoder: OnnxModel = encoder
        self.decoder: OnnxModel = decoder
        if self.encoder.contract != self.decoder.contract:
            raise ModelContractError(
                f"SAM2 encoder {enc_file} is a {self.encoder.contract} export but decoder "
                f"{dec_file} is a {self.decoder.contract} export; use a matching pair"
            )
        self.format: str = self.encoder.contract
        out_name = "masks" if self.format == "samexporter" else "low_res_masks"
        self._mask_output = out_name
        self.num_masks: int | None = self.decoder.outputs[out_name].fixed(1)

    def encode(self, rgb: np.ndarray) -> Sam2Embedding:
        """Run the encoder on an (H, W, 3) uint8 RGB image."""
        x = preprocess_image(rgb)
        names = _FEATS_SAMEXPORTER if self.format == "samexporter" else _FEATS_ORT
        out = self.encoder.run({"image": x}, names)
        feats = (out[names[0]], out[names[1]], out[names[2]])
        return Sam2Embedding(feats, (int(rgb.shape[0]), int(rgb.shape[1])))

    def decode(
        self, embedding: Sam2Embedding, point_coords: np.ndarray, point_labels: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Prompts -> low-res mask logits.

        Args:
            embedding: from `encode`.
            point_coords: (L, P, 2) float (x, y) in original image pixels.
            point_labels: (L, P) 1 foreground, 0 background, 2/3 box corners, -1 padding.
        Returns:
            (logits (L, M, 256, 256) float32, predicted IoU (L, M) float32).
        """
        pc = np.asarray(point_coords, dtype=np.float64)
        pl = np.asarray(point_labels)
        if pc.ndim != 3 or pc.shape[2] != 2:
            raise ValueError(f"point_coords must be (L, P, 2), got {pc.shape}")
        if pl.shape != pc.shape[:2]:
            raise ValueError(f"point_labels must have shape {pc.shape[:2]}, got {pl.shape}")
        h, w = embedding.image_size
        scaled = pc * np.array([IMAGE_SIZE / w, IMAGE_SIZE / h])
        n = pc.shape[0]
        f0, f1, emb = embedding.features
        if self.format == "samexporter":
            feeds = {
                "image_embed": emb,
                "high_res_feats_0": f0,
                "high_res_feats_1": f1,
                "point_coords": scaled.astype(np.float32),
                "point_labels": pl.astype(np.float32),
                "mask_input": np.zeros((n, 1, LOW_RES, LOW_RES), np.float32),
                "has_mask_input": np.zeros(1, np.float32),
            }
        else:
            feeds = {
                "image_features_0": f0,
                "image_features_1": f1,
                "image_embeddings": emb,
                "point_coords": scaled.astype(np.float32),
                "point_labels": pl.astype(np.int32),
                "input_masks": np.zeros((n, 1, LOW_RES, LOW_RES), np.float32),
                "has_input_masks": np.zeros(n, np.float32),
                # the full-size bool output is not used: ask for it at low resolution
                "original_image_size": np.array([LOW_RES, LOW_RES], np.int32),
            }
        out = self.decoder.run(feeds, [self._mask_output, "iou_predictions"])
        logits = out[self._mask_output].astype(np.float32, copy=False)
        iou = out["iou_predictions"].astype(np.float32, copy=False).reshape(logits.shape[:2])
        return logits, iou


class Sam2AutomaticMaskGenerator:
    """SAM2 automatic mask generation (see the module docstring) on a `Sam2Model`."""

    def __init__(self, model: Sam2Model, config: Sam2Config | None = None) -> None:
        self.model = model
        self.config = config or Sam2Config()

    def generate(self, rgb: np.ndarray) -> list[Sam2Mask]:
        """Masks of an (H, W, 3) uint8 RGB image, by descending predicted IoU."""
        cfg = self.config
        h, w = int(rgb.shape[0]), int(rgb.shape[1])
        emb = self.model.encode(rgb)
        points = build_point_grid(cfg.points_per_side) * np.array([w, h])
        packed: list[np.ndarray] = []
        boxes: list[np.ndarray] = []
        ious: list[float] = []
        stabs: list[float] = []
        pts: list[np.ndarray] = []
        for start in range(0, len(points), cfg.points_per_batch):
            batch = points[start : start + cfg.points_per_batch]
            logits, iou = self.model.decode(
                emb, batch[:, None, :], np.ones((len(batch), 1), np.int64)
            )
            if not cfg.multimask_output:
                logits, iou = logits[:, :1], iou[:, :1]
            for li, mi in zip(*np.nonzero(iou > cfg.pred_iou_thresh), strict=True):
                up = cv2.resize(logits[li, mi], (w, h), interpolation=cv2.INTER_LINEAR)
                stab = float(stability_score(up, cfg.mask_threshold, cfg.stability_score_offset))
                if stab < cfg.stability_score_thresh:
                    continue
                mask = up > cfg.mask_threshold
                if not mask.any():
                    continue
                packed.append(np.packbits(mask))
                boxes.append(mask_to_box(mask))
                ious.append(float(iou[li, mi]))
                stabs.append(stab)
                pts.append(batch[li])
        if not packed:
            return []
        B = np.stack(boxes)
        keep = box_nms(B, np.asarray(ious), cfg.box_nms_thresh)
        out = [
            Sam2Mask(
                np.unpackbits(packed[i], count=h * w).reshape(h, w).astype(bool),
                B[i],
                ious[i],
                stabs[i],
                pts[i],
            )
            for i in keep
        ]
        if cfg.min_mask_region_area > 0:
            out = self._postprocess_small_regions(out)
        return out

    def _postprocess_small_regions(self, masks: list[Sam2Mask]) -> list[Sam2Mask]:
        """SAM's `postprocess_small_regions`: clean masks, then NMS preferring unchanged ones."""
        cfg = self.config
        cleaned: list[Sam2Mask] = []
        scores: list[float] = []
        for m in masks:
            mask, changed_h = remove_small_regions(m.mask, cfg.min_mask_region_area, "holes")
            mask, changed_i = remove_small_regions(mask, cfg.min_mask_region_area, "islands")
            if not mask.any():
                continue
            changed = changed_h or changed_i
            cleaned.append(
                Sam2Mask(mask, mask_to_box(mask), m.predicted_iou, m.stability_score, m.point)
            )
            scores.append(0.0 if changed else 1.0)
        if not cleaned:
            return []
        keep = box_nms(
            np.stack([c.box_xyxy for c in cleaned]), np.asarray(scores), cfg.box_nms_thresh
        )
        kept = sorted(keep.tolist(), key=lambda i: -cleaned[i].predicted_iou)
        return [cleaned[i] for i in kept]


__all__ = [
    "DECODER_CONTRACTS",
    "DECODER_PATTERNS",
    "ENCODER_CONTRACTS",
    "ENCODER_PATTERNS",
    "Sam2AutomaticMaskGenerator",
    "Sam2Config",
    "Sam2Embedding",
    "Sam2Mask",
    "Sam2Model",
    "box_iou",
    "box_nms",
    "build_point_grid",
    "mask_to_box",
    "preprocess_image",
    "remove_small_regions",
    "stability_score",
]
