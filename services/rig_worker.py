"""The pipeline worker's part of the rig resource: after the verification, one
`/v1/calibrate` of the refinement stage adds the frame set's verified poses to the rig's
calibration (services/refinement/calibrate.py); the result's `calibration` is the rig's state
after it. A failed update does not fail the estimate: the result then says why in
`calibration.message` (with the rig's stored state, unchanged)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.common.codec import InstancePayload
from services.common.http import StageClient, StageError
from services.common.rig_calibration import calibration_info
from services.common.rig_store import RigStore, UnknownRigError
from services.common.stage_api import PoseOptions, VerifyResponse
from services.gateway.rig_schemas import RigCalibrationInfo
from services.refinement.calibrate import CalibrateRequest, CalibrateResponse
from toolsight.detection.types import Instance3D


def rig_update(
    refinement: StageClient,
    model_store: Path,
    job_id: str,
    fs: str,
    ids: list[str],
    pose_opts: PoseOptions,
    req: dict[str, Any],
    selected: list[Instance3D],
    payload_of: dict[int, InstancePayload],
    verified: VerifyResponse | None,
    left: Callable[[], float | None],
    timings: dict[str, float],
) -> RigCalibrationInfo | None:
    """The rig's calibration after adding this frame set (see the module docstring)."""
    t0 = time.perf_counter()
    rig_id = str(req["rig_id"])
    body = CalibrateRequest(
        job_id=job_id,
        frameset_key=fs,
        instrument_ids=ids,
        rig_id=rig_id,
        instances=[payload_of[id(i)] for i in selected] if verified is not None else [],
        poses=list(verified.poses) if verified is not None else [],
        options=pose_opts,
    )
    info: RigCalibrationInfo | None
    try:
        resp = refinement.post("/v1/calibrate", body, CalibrateResponse, job_id, left())
        info = RigCalibrationInfo.model_validate(resp.calibration)
        timings["calibration_compute"] = resp.seconds
    except StageError as e:
        info = _stored(model_store, rig_id, f"calibration update failed: {e}")
    timings["calibration"] = time.perf_counter() - t0
    return info


def _stored(model_store: Path, rig_id: str, message: str) -> RigCalibrationInfo | None:
    try:
        rec = RigStore(model_store).get(rig_id)
    except UnknownRigError:
        return None
    return RigCalibrationInfo.model_validate(calibration_info(rec, message=message[:500]))
