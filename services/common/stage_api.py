"""Request/response models of the internal stage APIs (pydantic, distinct from the core
dataclasses; converted at the edge by `services.common.codec`). Every payload carries `v`."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field

from services.common.codec import (
    CoarsePayload,
    InstancePayload,
    MaskletPayload,
    Payload,
    PosePayload,
)
from services.common.http import Endpoint
from services.common.tracks import CamMask, TrackPayload, TrackStart, TrackUpdatePayload
from toolsight.pose.pipeline import PipelineConfig

_PIPELINE = PipelineConfig()


class Backends(Payload):
    """Backend names (None = the service's default from settings)."""

    proposer: str | None = Field(None, description="masklet proposals: classical | sam2")
    descriptor: str | None = Field(
        None, description="template/masklet descriptor: classical | dinov2"
    )
    coarse: str | None = Field(None, description="coarse pose: classical | foundationpose")


class PoseOptions(Payload):
    """What the pose stages need of the estimate options (`toolsight.pose.pipeline.PipelineConfig`)."""  # noqa: E501

    # the defaults are PipelineConfig's (the gateway's EstimateOptions takes them from here)
    refine: bool = Field(
        _PIPELINE.refine, description="run contour refinement after the coarse pose"
    )
    use_depth: bool = Field(_PIPELINE.use_depth, description="use depth where views have it")
    coarse_backend: str = _PIPELINE.coarse.backend
    max_instances_per_class: int | None = Field(_PIPELINE.max_instances_per_class, ge=1)
    min_instance_score: float = _PIPELINE.min_instance_score


def _estimate_pose_options() -> Any:
    """The `options` field of the requests that judge every instance of a frame set."""
    return Field(
        default_factory=PoseOptions,
        description="the estimate's pose options (use_depth false: the views' depth is not used)",
    )


class StageRequest(Payload):
    v: Literal[1] = 1
    job_id: str = ""
    frameset_key: str = Field(description="frame set id in the Redis frame store")
    instrument_ids: list[str] = Field(description="registered instruments to look for")


class ProposeRequest(StageRequest):
    cam_id: int
    proposer: str
    descriptor: str
    use_depth: bool = True


class ProposeResponse(Payload):
    v: Literal[1] = 1
    cam_id: int
    masklets: list[MaskletPayload]
    seconds: float
    replica: str


class ViewMasklets(Payload):
    cam_id: int
    masklets: list[MaskletPayload]


class AssociateRequest(StageRequest):
    descriptor: str
    use_depth: bool = True
    views: list[ViewMasklets] = Field(description="scored masklets per view, in view order")


class AssociateResponse(Payload):
    v: Literal[1] = 1
    instances: list[InstancePayload]
    seconds: float
    replica: str


class CoarseRequest(StageRequest):
    instance: InstancePayload
    options: PoseOptions = Field(default_factory=PoseOptions)


class CoarseResponse(Payload):
    v: Literal[1] = 1
    coarse: CoarsePayload
    seconds: float
    replica: str


class RefineRequest(StageRequest):
    instance: InstancePayload
    coarse: CoarsePayload
    options: PoseOptions = Field(default_factory=PoseOptions)


class RefineResponse(Payload):
    v: Literal[1] = 1
    pose: PosePayload
    seconds: float
    replica: str


class VerifyRequest(StageRequest):
    """Verify the final poses of a frame set against its images and decide which are `ok`
    (`toolsight.estimator.verify_answers`, as `Estimator.estimate` does after the poses)."""

    instances: list[InstancePayload] = Field(
        description="the posed instances (with their masklets), aligned with `poses`"
    )
    poses: list[PosePayload] = Field(description="their final poses (`/v1/refine`), aligned")
    options: PoseOptions = _estimate_pose_options()


class VerifyResponse(Payload):
    v: Literal[1] = 1
    poses: list[PosePayload] = Field(
        description="the poses with the verified status, message, confidence and figures"
    )
    masks: list[list[CamMask]] = Field(
        description="per pose, its rendered visible mask in each view that shows it (other ok "
        "poses occlude; image grid); empty unless the pose is ok"
    )
    seconds: float
    replica: str


class GateRequest(StageRequest):
    """Verify the coarse poses of a frame set's instances before refinement
    (`toolsight.estimator.coarse_confidence`, `EstimatorConfig.coarse_gate`)."""

    instances: list[InstancePayload] = Field(
        description="the selected instances (with their masklets), aligned with `coarse`"
    )
    coarse: list[CoarsePayload] = Field(description="their coarse poses (`/v1/coarse`), aligned")
    options: PoseOptions = _estimate_pose_options()


class GateResponse(Payload):
    v: Literal[1] = 1
    confidences: list[float] = Field(
        description="per instance, the verified confidence of its coarse pose (0 without one)"
    )
    gate: float = Field(description="instances below this confidence are not refined")
    seconds: float
    replica: str


class TrackRequest(StageRequest):
    """Restore `tracks`, run one tracked update (`update`; lost tracks keep their pose, no
    fallback here), then start / restart a track per `start` entry."""

    tracks: list[TrackPayload] = Field(default_factory=list)
    update: bool = True
    start: list[TrackStart] = Field(default_factory=list)
    use_depth: bool = True


class TrackResponse(Payload):
    v: Literal[1] = 1
    updates: list[TrackUpdatePayload] = Field(description="one per restored track (update)")
    tracks: list[TrackPayload] = Field(description="the tracks after the update and starts")
    seconds: float
    replica: str


#: The stage endpoints (the refinement's `/v1/calibrate` is `services.refinement.calibrate`).
PROPOSE = Endpoint("/v1/propose", ProposeRequest, ProposeResponse)
ASSOCIATE = Endpoint("/v1/associate", AssociateRequest, AssociateResponse)
COARSE = Endpoint("/v1/coarse", CoarseRequest, CoarseResponse)
REFINE = Endpoint("/v1/refine", RefineRequest, RefineResponse)
GATE = Endpoint("/v1/gate", GateRequest, GateResponse)
VERIFY = Endpoint("/v1/verify", VerifyRequest, VerifyResponse)
TRACK = Endpoint("/v1/track", TrackRequest, TrackResponse)
