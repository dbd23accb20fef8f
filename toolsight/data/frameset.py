"""A synchronized multi-view frame set: what the pipeline consumes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from toolsight.geometry.camera import Camera


@dataclass
class View:
    """One calibrated image of a frame set.

    Attributes:
        cam_id: camera id within the rig.
        camera: intrinsics, distortion, `T_cam_from_world`, image size.
        rgb: (H, W, 3) uint8, RGB order.
        depth: (H, W) float32 mm, 0 = missing, or None for RGB-only rigs.
        timestamp_us: capture time in microseconds.
        image_ref: (scene_id, im_id) when the view comes from a BOP dataset, else None.
    """

    cam_id: int
    camera: Camera
    rgb: np.ndarray
    depth: np.ndarray | None = None
    timestamp_us: int = 0
    image_ref: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        h, w = self.camera.height, self.camera.width
        if self.rgb.shape != (h, w, 3) or self.rgb.dtype != np.uint8:
            raise ValueError(
                f"view {self.cam_id}: rgb must be uint8 of shape {(h, w, 3)}, "
                f"got {self.rgb.dtype} {self.rgb.shape}"
            )
        if self.depth is not None and self.depth.shape != (h, w):
            raise ValueError(
                f"view {self.cam_id}: depth must have shape {(h, w)}, got {self.depth.shape}"
            )


@dataclass
class FrameSet:
    """Views of one instant from a calibrated rig (at most one view per camera)."""

    views: list[View] = field(default_factory=list)

    def __post_init__(self) -> None:
        ids = [v.cam_id for v in self.views]
        if len(set(ids)) != len(ids):
            raise ValueError(f"a frame set holds one view per camera, got cam ids {ids}")

    @property
    def cam_ids(self) -> list[int]:
        return [v.cam_id for v in self.views]

    @property
    def has_depth(self) -> bool:
        return all(v.depth is not None for v in self.views)

    def without_depth(self) -> FrameSet:
        return FrameSet(
            [View(v.cam_id, v.camera, v.rgb, None, v.timestamp_us, v.image_ref) for v in self.views]
        )
