"""A rig's calibration that improves as frame sets arrive (services keep one per rig).

`RigCalibration` holds per-camera world-frame corrections (`toolsight.calibration.corrections`)
and the calibration targets of the last `window` frame sets. Each `add` appends one frame set's
targets (views with the rig's *written* cameras, poses in the currently corrected world) and
re-solves `self_calibrate` from the current corrections. When the frame set's calibration check
(`toolsight.calibration.check`) newly flags a camera (not flagged in the frame set before), the
rig has changed (a bumped camera): the older targets describe the old rig and are dropped, so
the corrections follow the new one after `min_frame_sets` frame sets. Frame sets without
targets, or a solve that reports its input insufficient, leave the corrections unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from toolsight.calibration.check import CameraCheck
from toolsight.calibration.self_calibration import (
    CalibrationTarget,
    SelfCalibrationConfig,
    SelfCalibrationResult,
    self_calibrate,
)
from toolsight.geometry.camera import Camera
from toolsight.render.base import Renderer


@dataclass(frozen=True)
class RigCalibrationConfig:
    """Settings of `RigCalibration`.

    Attributes:
        window: frame sets whose targets are kept (the oldest are dropped first).
        min_frame_sets: frame sets (with targets) the window needs before a solve.
        solver: the joint refinement's settings.
    """

    window: int = 12
    min_frame_sets: int = 3
    solver: SelfCalibrationConfig = SelfCalibrationConfig()

    def __post_init__(self) -> None:
        if self.window < 1 or not 1 <= self.min_frame_sets <= self.window:
            raise ValueError(
                f"need window >= 1 and 1 <= min_frame_sets <= window, got {self.window}, "
                f"{self.min_frame_sets}"
            )


class RigCalibration:
    """Per-camera corrections of one rig, refined over a sliding window of frame sets."""

    def __init__(self, cam_ids: Sequence[int], config: RigCalibrationConfig | None = None):
        ids = sorted({int(c) for c in cam_ids})
        if not ids:
            raise ValueError("cam_ids must name at least one camera")
        self.cam_ids = ids
        self.config = config or RigCalibrationConfig()
        self.E: dict[int, np.ndarray] = {c: np.eye(4) for c in ids}
        self.frames: list[list[CalibrationTarget]] = []
        self.result: SelfCalibrationResult | None = None
        self.resets = 0
        self.flagged: set[int] = set()
        self.moved: set[int] = set()  # flagged since the window began: wide prior

    def corrected_camera(self, camera: Camera, cam_id: int) -> Camera:
        """`camera` (written extrinsics) with the current correction of `cam_id`."""
        E = self.E.get(int(cam_id))
        if E is None:
            return camera
        return replace(camera, T_cam_from_world=camera.T_cam_from_world @ E)

    def reset(self) -> None:
        """Forget every correction and target."""
        self.E = {c: np.eye(4) for c in self.cam_ids}
        self.frames = []
        self.result = None
        self.flagged = set()
        self.moved = set()

    def add(
        self,
        renderer: Renderer,
        targets: Sequence[CalibrationTarget],
        checks: Mapping[int, CameraCheck] | None = None,
    ) -> SelfCalibrationResult | None:
        """Add one frame set and re-solve; returns the new solve, or None when none ran.

        Args:
            renderer: holds the targets' meshes.
            targets: the frame set's targets: views with the rig's written cameras, poses in
                the world corrected by the current `E`.
            checks: the frame set's calibration check; a flagged camera drops the older
                frame sets (the rig changed).
        """
        flagged = {c for c, k in (checks or {}).items() if k.flagged}
        if flagged - self.flagged and self.frames:
            self.frames = []  # a camera newly disagrees: the older frame sets show another rig
            self.resets += 1
        if flagged - self.flagged:
            self.moved = flagged | (self.moved if self.frames else set())
        self.flagged = flagged
        if not targets:  # nothing new to learn from: no re-solve, no drift
            return None
        self.frames.append(list(targets))
        self.frames = self.frames[-self.config.window :]
        if len(self.frames) < self.config.min_frame_sets:
            return None
        flat = [t for f in self.frames for t in f]
        res = self_calibrate(
            renderer, flat, self.cam_ids, self.config.solver, initial=self.E, loose=self.moved
        )
        self.result = res
        if res.rounds == 0:  # input insufficient: corrections unchanged
            return res
        self.E = {c: res.cameras[c].E.copy() for c in self.cam_ids}
        # the kept targets now live in the new corrected world
        for t, T in zip(flat, res.T_world_from_obj, strict=True):
            t.T_world_from_obj = T
        return res
