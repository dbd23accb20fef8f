"""Records of the MVPSP variant of BOP scenewise: scene ids, per-image info, ground truth.

`scene_id = recording * 1000 + camera`: one BOP scene holds the images of one camera during one
recording. Poses are 4x4 float64 transforms in mm, OpenCV camera axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolsight.geometry.camera import Camera

#: `scene_id = recording * SCENE_ID_STRIDE + camera`.
SCENE_ID_STRIDE = 1000


class DatasetError(ValueError):
    """A dataset file is missing or malformed; the message names the file and the field."""


def scene_id_of(recording: int, camera: int) -> int:
    """BOP scene id of `camera` (0..999) during `recording` (>= 0)."""
    recording, camera = int(recording), int(camera)
    if recording < 0:
        raise ValueError(f"recording must be >= 0, got {recording}")
    if not 0 <= camera < SCENE_ID_STRIDE:
        raise ValueError(f"camera must be in [0, {SCENE_ID_STRIDE}), got {camera}")
    return recording * SCENE_ID_STRIDE + camera


def split_scene_id(scene_id: int) -> tuple[int, int]:
    """BOP scene id -> (recording, camera)."""
    scene_id = int(scene_id)
    if scene_id < 0:
        raise ValueError(f"scene_id must be >= 0, got {scene_id}")
    recording, camera = divmod(scene_id, SCENE_ID_STRIDE)
    return recording, camera


def _bbox(v: object, where: str) -> tuple[int, int, int, int]:
    try:
        vals = [int(x) for x in v]  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: needs 4 integers [x, y, w, h], got {v!r}") from None
    if len(vals) != 4:
        raise DatasetError(f"{where}: needs 4 integers [x, y, w, h], got {len(vals)} values")
    return vals[0], vals[1], vals[2], vals[3]


@dataclass(frozen=True)
class GtInfo:
    """One `scene_gt_info.json` entry (bop_toolkit `calc_gt_info` semantics).

    Attributes:
        bbox_obj: [x, y, w, h] px of the full (amodal) silhouette, [-1]*4 when empty.
            As bop_toolkit's `calc_2d_bbox`: w = x_max - x_min (a 1-pixel mask has w = 0).
        bbox_visib: [x, y, w, h] px of the visible (modal) silhouette, [-1]*4 when empty.
        px_count_all: pixels of the full silhouette.
        px_count_valid: pixels of the full silhouette (inside the image) with valid depth.
        px_count_visib: pixels of the visible silhouette.
        visib_fract: px_count_visib / px_count_all (0 when px_count_all == 0).
    """

    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float

    def to_bop_dict(self) -> dict[str, object]:
        """The `scene_gt_info.json` entry."""
        return {
            "bbox_obj": [int(v) for v in self.bbox_obj],
            "bbox_visib": [int(v) for v in self.bbox_visib],
            "px_count_all": int(self.px_count_all),
            "px_count_valid": int(self.px_count_valid),
            "px_count_visib": int(self.px_count_visib),
            "visib_fract": float(self.visib_fract),
        }

    @classmethod
    def from_bop_dict(cls, entry: object, where: str = "scene_gt_info") -> GtInfo:
        """Parse a `scene_gt_info.json` entry; `where` names it in error messages. Missing
        fields default to an empty box / 0."""
        if not isinstance(entry, dict):
            raise DatasetError(f"{where}: expected an object, got {type(entry).__name__}")
        empty = (-1, -1, -1, -1)
        try:
            return cls(
                bbox_obj=_bbox(entry["bbox_obj"], f"{where} 'bbox_obj'")
                if "bbox_obj" in entry
                else empty,
                bbox_visib=_bbox(entry["bbox_visib"], f"{where} 'bbox_visib'")
                if "bbox_visib" in entry
                else empty,
                px_count_all=int(entry.get("px_count_all", 0)),
                px_count_valid=int(entry.get("px_count_valid", 0)),
                px_count_visib=int(entry.get("px_count_visib", 0)),
                visib_fract=float(entry.get("visib_fract", 0.0)),
            )
        except (TypeError, ValueError) as e:
            if isinstance(e, DatasetError):
                raise
            raise DatasetError(f"{where}: non-numeric pixel count or visib_fract ({e})") from None


@dataclass(frozen=True, eq=False)
class GtInstance:
    """One ground-truth object instance in one image.

    Attributes:
        gt_idx: index in the image's `scene_gt.json` list (names the mask files).
        obj_id: BOP object id.
        T_cam_from_obj: (4, 4) float64, mm.
        info: its `scene_gt_info.json` entry, None when the dataset has none.
    """

    gt_idx: int
    obj_id: int
    T_cam_from_obj: np.ndarray
    info: GtInfo | None


@dataclass(frozen=True, eq=False)
class ImageInfo:
    """Per-image record of `scene_camera.json`.

    Attributes:
        scene_id, im_id: BOP ids.
        camera: intrinsics, distortion, `T_cam_from_world` (mm), image size.
        depth_scale: mm per depth PNG unit (1.0 when the file does not say).
        time_us: capture time in microseconds, None when the file has no `time_us`.
    """

    scene_id: int
    im_id: int
    camera: Camera
    depth_scale: float
    time_us: int | None

    @property
    def recording(self) -> int:
        return split_scene_id(self.scene_id)[0]

    @property
    def cam_id(self) -> int:
        return split_scene_id(self.scene_id)[1]


@dataclass(frozen=True)
class MultiViewSample:
    """The images of one recording taken at one instant, at most one per camera.

    Attributes:
        recording: recording id.
        index: position of the sample among the recording's samples (time order, from 0).
        images: cam_id -> (scene_id, im_id), in increasing cam_id order.
    """

    recording: int
    index: int
    images: dict[int, tuple[int, int]]

    @property
    def cam_ids(self) -> list[int]:
        return sorted(self.images)

    def __len__(self) -> int:
        return len(self.images)
