"""`POST /v1/calibrate` of the refinement stage: add one frame set's verified poses to a rig's
calibration (`toolsight.calibration.online.RigCalibration`) and store it in the model store.

The frame set was estimated in the rig's corrected cameras; the targets get the rig's *written*
cameras with the observed masks (the instances' masklets, not the rendered ones), as
`RigCalibration.add` expects. The read-solve-write holds the rig's lock (`RigStore.update`):
concurrent jobs on one rig are serialised and none of their frame sets is lost; the rig
remembers the job ids it added, so a retried call or a redelivered job adds its frame set once.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any, Literal

from pydantic import Field

from services.common.codec import (
    InstancePayload,
    Payload,
    PosePayload,
    instance_from_payload,
    pose_from_payload,
)
from services.common.http import Endpoint
from services.common.rig_calibration import add_frame_set, calibration_info, stored_instrument_ids
from services.common.rig_store import RigStore
from services.common.stage_api import PoseOptions, StageRequest
from services.refinement.backend import RefinementBackend, check_aligned
from toolsight.calibration.check import check_cameras
from toolsight.calibration.online import RigCalibrationConfig
from toolsight.calibration.self_calibration import CalibrationTarget
from toolsight.calibration.targets import calibration_targets
from toolsight.geometry.camera import Camera

#: job ids remembered per rig, so that a frame set is added once (retries, redeliveries)
MAX_JOB_IDS = 256


class CalibrateRequest(StageRequest):
    """Add a frame set's verified poses to rig `rig_id`'s calibration."""

    rig_id: str
    instances: list[InstancePayload] = Field(description="the posed instances, aligned")
    poses: list[PosePayload] = Field(description="their verified poses (`/v1/verify`)")
    options: PoseOptions = Field(default_factory=PoseOptions)


class CalibrateResponse(Payload):
    v: Literal[1] = 1
    calibration: dict[str, Any] = Field(description="the rig's `RigCalibrationInfo` after it")
    seconds: float
    replica: str


CALIBRATE = Endpoint("/v1/calibrate", CalibrateRequest, CalibrateResponse)


def calibrate(backend: RefinementBackend, req: CalibrateRequest, replica: str) -> CalibrateResponse:
    """The refinement backend's calibration update (see the module docstring)."""
    t0 = time.perf_counter()
    check_aligned(req.instances, req.poses, "poses", "poses")
    store = RigStore(backend.stages.store.root)
    posed = [instance_from_payload(p) for p in req.instances]
    poses = [pose_from_payload(p) for p in req.poses]
    frameset = backend.frameset(req.frameset_key, req.options)
    checks = check_cameras(poses, frameset.cam_ids)
    ids_of: dict[str, int] = {}
    for meta, ins in backend.stages.instruments(req.instrument_ids):
        ids_of[str(meta["id"])] = ins.obj_id
    result: dict[str, Any] = {}
    s = backend.stages.settings
    config = RigCalibrationConfig(
        window=s.rig_window, min_frame_sets=min(s.rig_min_frame_sets, s.rig_window)
    )

    def change(rec: dict[str, Any]) -> dict[str, Any] | None:
        done = list(rec["calibration"].get("job_ids", []))
        if req.job_id and req.job_id in done:  # a retried call or redelivered job: once only
            result["updated"], result["message"] = False, "this job's frame set was already added"
            return None
        known = {str(m["id"]) for m in backend.stages.store.list_all()}
        stored = [i for i in stored_instrument_ids(rec) if i in known and i not in ids_of]
        all_ids = sorted(set(ids_of) | set(stored))
        instrument_of: dict[int, str] = {}
        for meta, ins in backend.stages.instruments(all_ids):
            instrument_of[ins.obj_id] = str(meta["id"])
        instruments = backend.pose_instruments(
            req.model_copy(update={"instrument_ids": all_ids}), set(instrument_of), req.options
        )
        pipe_views = {}
        for k, inst in enumerate(posed):
            pipe = backend.stages.pose_pipeline(all_ids, inst.obj_id, req.options)
            pipe_views[k] = pipe.pose_views(frameset, inst)

        def targets(k: int, cams: Mapping[int, Camera]) -> list[CalibrationTarget]:
            views = [
                [
                    replace(v, camera=cams[v.cam_id], rgb=None, depth=None)
                    for v in pipe_views[j]
                    if v.cam_id in cams
                ]
                for j in range(len(posed))
            ]
            keys = {o: ins.render_key for o, ins in instruments.items()}
            return calibration_targets(k, poses, views, instruments, keys)

        new, updated, why = add_frame_set(
            rec, backend.stages.renderer, instruments, instrument_of, targets, checks, config
        )
        result["updated"], result["message"] = updated, why
        new["calibration"]["job_ids"] = [*done, req.job_id][-MAX_JOB_IDS:] if req.job_id else done
        return new

    rec = store.update(req.rig_id, change)
    info = calibration_info(rec, updated=result["updated"], message=result["message"])
    return CalibrateResponse(calibration=info, seconds=time.perf_counter() - t0, replica=replica)
