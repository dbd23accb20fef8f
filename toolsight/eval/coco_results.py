"""BOP22 COCO detection results JSON.

A JSON list of `{"scene_id", "image_id", "category_id", "score", "bbox": [x, y, w, h] (amodal,
pixels), "segmentation": {"size": [H, W], "counts": str} (COCO RLE of the modal mask), "time"}`
where `image_id` is the BOP `im_id` and `category_id` the BOP `obj_id`. `segmentation` may be
absent for bbox-only results.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils

RLE = dict[str, Any]


def encode_rle(mask: np.ndarray) -> RLE:
    """(H, W) bool mask -> COCO RLE `{"size": [H, W], "counts": str}` (JSON-ready)."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {m.shape}")
    rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode()}


def decode_rle(rle: Mapping[str, Any]) -> np.ndarray:
    """COCO RLE (counts str or bytes) -> (H, W) bool mask."""
    r = _check_rle(rle, "rle")
    h, w = r["size"]
    runs = _counts_from_string(r["counts"])
    if sum(runs) != h * w:
        raise ValueError(f"rle: counts cover {sum(runs)} pixels, size {h}x{w} needs {h * w}")
    values = np.arange(len(runs)) % 2 == 1  # runs alternate, starting with zeros
    flat = np.repeat(values, runs)
    return np.ascontiguousarray(flat.reshape(w, h).T)  # COCO RLE is column-major


def _counts_from_string(s: str) -> list[int]:
    """Run lengths of a compressed COCO RLE string (pycocotools `rleFrString`; decoded here
    because `pycocotools.mask.decode` warns under NumPy 2)."""
    counts: list[int] = []
    p = 0
    while p < len(s):
        x, k, more = 0, 0, True
        while more:
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def bbox_from_mask(mask: np.ndarray) -> tuple[float, float, float, float]:
    """[x, y, w, h] (pixels) of a (H, W) bool mask in the BOP convention of `bbox_obj` /
    `bbox_visib` (bop_toolkit `calc_2d_bbox`: w = x_max - x_min, so a 1-pixel mask has w = 0);
    (0, 0, 0, 0) when the mask is empty. Use it for detection boxes so that they are comparable
    with the dataset's GT boxes."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {m.shape}")
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return (0.0, 0.0, 0.0, 0.0)
    cols = np.flatnonzero(m.any(axis=0))
    x0, y0 = float(cols[0]), float(rows[0])
    return (x0, y0, float(cols[-1]) - x0, float(rows[-1]) - y0)


def _check_rle(rle: Mapping[str, Any], where: str) -> RLE:
    try:
        size = [int(v) for v in rle["size"]]
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{where}: an RLE needs 'size' [H, W] and 'counts'") from None
    if len(size) != 2 or min(size) < 0:
        raise ValueError(f"{where}: RLE 'size' must be [H, W], got {rle['size']!r}")
    if isinstance(counts, bytes):
        counts = counts.decode()
    if isinstance(counts, list):  # uncompressed RLE -> compressed
        r = mask_utils.frPyObjects({"size": size, "counts": counts}, size[0], size[1])
        counts = r["counts"].decode()
    if not isinstance(counts, str):
        raise ValueError(f"{where}: RLE 'counts' must be a string, got {type(counts).__name__}")
    return {"size": size, "counts": counts}


@dataclass(frozen=True, eq=False)
class Detection:
    """One 2D detection of object `obj_id` in image (`scene_id`, `im_id`).

    bbox_xywh: amodal box [x, y, w, h], pixels. mask: modal mask, (H, W) bool or a COCO RLE
    dict (stored as RLE with str counts), or None for bbox-only detections. time_s: seconds for
    the image, -1 if unknown.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    bbox_xywh: tuple[float, float, float, float]
    mask: np.ndarray | Mapping[str, Any] | None = None
    time_s: float = -1.0

    def __post_init__(self) -> None:
        bbox = tuple(float(v) for v in np.asarray(self.bbox_xywh, dtype=np.float64).reshape(-1))
        if len(bbox) != 4 or not all(math.isfinite(v) for v in bbox):
            raise ValueError(f"bbox_xywh must be 4 finite values, got {self.bbox_xywh!r}")
        if bbox[2] < 0 or bbox[3] < 0:
            raise ValueError(f"bbox_xywh width/height must be >= 0, got {bbox}")
        if not math.isfinite(float(self.score)):
            raise ValueError(f"score must be finite, got {self.score}")
        object.__setattr__(self, "bbox_xywh", bbox)
        if self.mask is not None:
            if isinstance(self.mask, np.ndarray):
                rle = encode_rle(self.mask)
            elif isinstance(self.mask, Mapping):
                rle = _check_rle(self.mask, "mask")
            else:
                raise ValueError(
                    f"mask must be an (H, W) bool array, an RLE dict or None, "
                    f"got {type(self.mask).__name__}"
                )
            object.__setattr__(self, "mask", rle)

    @property
    def rle(self) -> RLE | None:
        """The modal mask as COCO RLE with str counts (None for bbox-only detections)."""
        return None if self.mask is None else dict(self.mask)

    def mask_array(self) -> np.ndarray | None:
        """The modal mask as (H, W) bool, or None."""
        rle = self.rle
        return None if rle is None else decode_rle(rle)

    def to_coco_dict(self) -> dict[str, Any]:
        """The BOP22 COCO result entry of this detection."""
        d: dict[str, Any] = {
            "scene_id": int(self.scene_id),
            "image_id": int(self.im_id),
            "category_id": int(self.obj_id),
            "score": float(self.score),
            "bbox": [float(v) for v in self.bbox_xywh],
        }
        rle = self.rle
        if rle is not None:
            d["segmentation"] = rle
        d["time"] = float(self.time_s)
        return d

    @classmethod
    def from_coco_dict(cls, entry: Mapping[str, Any], where: str = "detection") -> Detection:
        """Parse a BOP22 COCO result entry; `where` names it in error messages."""
        if not isinstance(entry, Mapping):
            raise ValueError(f"{where}: expected an object, got {type(entry).__name__}")
        try:
            scene_id = int(entry["scene_id"])
            im_id = int(entry["image_id"])
            obj_id = int(entry["category_id"])
            score = float(entry["score"])
            bbox = entry["bbox"]
        except KeyError as e:
            raise ValueError(f"{where}: missing key {e.args[0]!r}") from None
        except (TypeError, ValueError):
            raise ValueError(
                f"{where}: scene_id/image_id/category_id must be integers, score a number"
            ) from None
        seg = entry.get("segmentation")
        if seg is not None and not isinstance(seg, Mapping):
            raise ValueError(f"{where}: segmentation must be an RLE object (polygons unsupported)")
        try:
            return cls(
                scene_id=scene_id,
                im_id=im_id,
                obj_id=obj_id,
                score=score,
                bbox_xywh=tuple(bbox),
                mask=None if seg is None else _check_rle(seg, f"{where}: segmentation"),
                time_s=float(entry.get("time", -1.0)),
            )
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: {e}") from None


def write_coco_json(path: str | Path, detections: Iterable[Detection]) -> None:
    """Write detections as a BOP22 COCO results JSON list at `path`."""
    Path(path).write_text(json.dumps([d.to_coco_dict() for d in detections]), encoding="utf-8")


def read_coco_json(path: str | Path) -> list[Detection]:
    """Read a BOP22 COCO results JSON; errors name the file and the entry index."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON: {e}") from None
    if not isinstance(data, list):
        raise ValueError(f"{p}: expected a JSON list of detections, got {type(data).__name__}")
    return [Detection.from_coco_dict(e, where=f"{p}[{i}]") for i, e in enumerate(data)]


__all__ = [
    "RLE",
    "Detection",
    "bbox_from_mask",
    "decode_rle",
    "encode_rle",
    "read_coco_json",
    "write_coco_json",
]
