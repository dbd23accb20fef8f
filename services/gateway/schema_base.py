"""The bases and bounds shared by the gateway's public models (`schemas`, `rig_schemas`)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

#: largest cam_id (int32; a stage casts ids to C integers).
MAX_CAM_ID = 2**31 - 1
#: largest |distortion coefficient| (OpenCV's rational-model coefficients stay far below).
MAX_DIST_COEFF = 1e4


class OutputModel(BaseModel):
    """Response models: no unknown fields; NaN / Infinity serialised as strings."""

    model_config = ConfigDict(ser_json_inf_nan="strings", extra="forbid")


class InputModel(OutputModel):
    """Request models: NaN / Infinity anywhere is a validation error naming the field."""

    model_config = ConfigDict(ser_json_inf_nan="strings", extra="forbid", allow_inf_nan=False)
