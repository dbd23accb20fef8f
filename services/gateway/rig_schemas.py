"""Public models of the rig resource (`/v1/rigs`) and of an estimate's `calibration`.

A rig is a set of calibrated cameras registered once (`POST /v1/rigs`); `/v1/estimate` with a
`rig_id` takes its cameras from the rig, corrected by the rig's current per-camera extrinsic
corrections (`toolsight.calibration.online.RigCalibration`), which improve as frame sets arrive.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import Field, field_validator

from services.gateway.schema_base import MAX_CAM_ID, MAX_DIST_COEFF, InputModel, OutputModel

#: most cameras of one rig (as the default TOOLSIGHT_MAX_VIEWS order of magnitude).
MAX_RIG_CAMERAS = 64


class RigCamera(InputModel):
    """One calibrated camera of a rig (the camera fields of an estimate view)."""

    cam_id: int = Field(ge=0, le=MAX_CAM_ID)
    width: int = Field(ge=1, le=65535, description="image width, px")
    height: int = Field(ge=1, le=65535, description="image height, px")
    K: list[float] | list[list[float]] = Field(description="3x3 intrinsics (or 9 values)")
    dist: list[Annotated[float, Field(ge=-MAX_DIST_COEFF, le=MAX_DIST_COEFF)]] | None = Field(
        None, max_length=14, description="OpenCV distortion (4/5/8/12/14), |value| <= 1e4"
    )
    T_cam_from_world: list[list[float]] | list[float] = Field(
        description="4x4 (or 16 values) written extrinsics, mm"
    )


class RigCreate(InputModel):
    """The body of `POST /v1/rigs`: `cameras`, or `rig_file` (a rig.json as written by
    `toolsight rig import`), not both."""

    name: str = Field("", max_length=128, description="no control characters")
    cameras: list[RigCamera] | None = Field(None, max_length=MAX_RIG_CAMERAS)
    rig_file: dict[str, Any] | None = Field(
        None, description="a rig.json of `toolsight rig import` (docs/rigs.md)"
    )

    @field_validator("name")
    @classmethod
    def _printable(cls, v: str) -> str:
        from services.gateway.validation import control_characters

        bad = control_characters(v)
        if bad:
            raise ValueError(f"must not contain control characters ({', '.join(bad[:5])})")
        return v


class CameraCalibrationInfo(OutputModel):
    """One camera's calibration state."""

    cam_id: int
    status: str = Field(
        description="corrected / reference / insufficient (the last solve's), or `initial` "
        "before the first solve"
    )
    correction_deg: float = Field(description="rotation of the current correction, deg")
    correction_mm: float = Field(description="translation of the current correction, mm")
    residual_px: float | None = Field(
        None, description="median contour residual after the last solve, px (null: none)"
    )
    check_residual_px: float | None = Field(
        None, description="the last frame set's calibration check residual, px"
    )
    flagged: bool = Field(
        False,
        description="the last frame set's calibration check flags the camera (it disagrees "
        "with the others: bumped or drifted)",
    )
    T_true_from_written: list[list[float]] = Field(
        description="the current correction in the camera's frame (4x4, mm)"
    )


class RigCalibrationInfo(OutputModel):
    """A rig's per-camera corrections and the calibration check (in results: after this frame
    set was added)."""

    rig_id: str
    revision: int = Field(description="increments with every stored update or reset")
    frame_sets: int = Field(description="frame sets added since the last reset")
    window: int = Field(description="frame sets with targets kept for the next solve")
    solves: int = Field(description="solves that changed the corrections since the last reset")
    cameras: list[CameraCalibrationInfo]
    flagged: list[int] = Field(default_factory=list, description="cam_ids the check flags")
    warnings: list[str] = Field(default_factory=list)
    updated: bool = Field(False, description="in a result: this frame set changed the corrections")
    message: str = Field("", description="why the frame set did not update them, if it did not")


class RigInfo(OutputModel):
    id: str
    name: str
    cameras: list[dict[str, Any]] = Field(
        description="the written cameras (cam_id, width, height, K, dist, T_cam_from_world)"
    )
    calibration: RigCalibrationInfo
    created_at: float
    updated_at: float


class RigCreated(OutputModel):
    id: str
    status_url: str
    cameras: int
