"""The pipeline worker's part of the rig resource: after the verification, one
`/v1/calibrate` of the refinement stage adds the frame set's verified poses to the rig's
calibration (services/refinement/calibrate.py); the result's `calibration` is the rig's state
after it. A failed update does not fail the estimate: the result then says why in
`calibration.message` (with the rig's stored state, unchanged)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

from services.common.http import StageClient, StageError
from services.common.rig_calibration import calibration_info
from services.common.rig_store import RigStore, UnknownRigError
from services.gateway.rig_schemas import RigCalibrationInfo
from services.refinement.calibrate import CALIBRATE, CalibrateRequest

if TYPE_CHECKING:
    from services.worker.context import JobRun
    from services.worker.full_path import FullPath


def rig_update(
    refinement: StageClient, model_store: Path, run: JobRun, full: FullPath
) -> RigCalibrationInfo | None:
    """The rig's calibration after adding this frame set (see the module docstring)."""
    t0 = time.perf_counter()
    job = run.job
    assert job.rig_id is not None
    rig_id = job.rig_id
    verified = full.verified
    body = CalibrateRequest(
        **run.stage_fields(),
        rig_id=rig_id,
        instances=list(full.payloads) if verified is not None else [],
        poses=list(verified.poses) if verified is not None else [],
        options=job.options.pose,
    )
    info: RigCalibrationInfo | None
    try:
        resp = refinement.call(CALIBRATE, body, run.job_id, run.left())
        info = RigCalibrationInfo.model_validate(resp.calibration)
        run.timings["calibration_compute"] = resp.seconds
    except StageError as e:
        info = _stored(model_store, rig_id, f"calibration update failed: {e}")
    run.timings["calibration"] = time.perf_counter() - t0
    return info


def _stored(model_store: Path, rig_id: str, message: str) -> RigCalibrationInfo | None:
    try:
        rec = RigStore(model_store).get(rig_id)
    except UnknownRigError:
        return None
    return RigCalibrationInfo.model_validate(calibration_info(rec, message=message[:500]))
