"""The refinement service's compute (`services.refinement.app` serves it, one method per
endpoint): `refine`, the coarse `gate`, `verify` (a frame set's final poses against its images)
and tracking mode's `track`; `services.refinement.calibrate` uses its pipelines and frames."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

from services.common.app import REPLICA, ServiceContext, stage_timing
from services.common.backends import StageBackend, pipeline_config
from services.common.codec import (
    CamPose,
    CoarsePayload,
    InstancePayload,
    PosePayload,
    coarse_from_payload,
    decode_array,
    decode_mask,
    encode_array,
    encode_mask,
    instance_from_payload,
    pose_from_payload,
    pose_to_payload,
)
from services.common.stage_api import (
    GateRequest,
    GateResponse,
    PoseOptions,
    RefineRequest,
    RefineResponse,
    StageRequest,
    TrackRequest,
    TrackResponse,
    VerifyRequest,
    VerifyResponse,
)
from services.common.tracks import (
    CamMask,
    TrackUpdatePayload,
    track_from_payload,
    track_to_payload,
)
from toolsight.data.frameset import FrameSet
from toolsight.detection.types import Instance3D
from toolsight.estimator import EstimatorConfig, coarse_confidence, verify_answers
from toolsight.instruments.instrument import Instrument
from toolsight.pose.types import CoarseEstimate, PoseResult
from toolsight.render import Renderer
from toolsight.tracking.sparse_model import SparseModelStore

if TYPE_CHECKING:
    from toolsight.tracking import TrackUpdate

P = TypeVar("P", CoarsePayload, PosePayload)
X = TypeVar("X", CoarseEstimate, PoseResult)
V = TypeVar("V")


def check_aligned(
    instances: Sequence[InstancePayload], other: Sequence[Any], field: str, what: str
) -> None:
    """`other` (a request's `field`) is aligned with `instances`: same length, same obj_ids."""
    if len(instances) != len(other):
        raise ValueError(f"{len(instances)} instances but {len(other)} {what}")
    for k, (i, o) in enumerate(zip(instances, other, strict=True)):
        if i.obj_id != o.obj_id:
            raise ValueError(f"instances[{k}].obj_id {i.obj_id} != {field}[{k}].obj_id {o.obj_id}")


class RefinementBackend(StageBackend):
    """The refinement service's backend (`ctx.backend`): pose pipelines, the renderer, the
    frame store and the sparse viewpoint models of tracking."""

    def __init__(self, ctx: ServiceContext) -> None:
        super().__init__(ctx)
        self.sparse_models = SparseModelStore(self.stages.store.templates_dir)

    def refine(self, req: RefineRequest) -> RefineResponse:
        t0 = time.perf_counter()
        frameset = self.frames.get(req.frameset_key)
        instance = instance_from_payload(req.instance)
        pipe = self.stages.pose_pipeline(req.instrument_ids, instance.obj_id, req.options)
        pose = pipe.refine_instance(frameset, instance, coarse_from_payload(req.coarse))
        return RefineResponse(pose=pose_to_payload(pose), **stage_timing(t0))

    def pose_instruments(
        self, req: StageRequest, obj_ids: set[int], opts: PoseOptions
    ) -> dict[int, Instrument]:
        """obj_id -> instrument; the pipelines upload each instrument's mesh under the render
        keys the verification uses."""
        return {
            o: self.stages.pose_pipeline(req.instrument_ids, o, opts).instruments[o]
            for o in sorted(obj_ids)
        }

    def frameset(self, key: str, opts: PoseOptions) -> FrameSet:
        frameset = self.frames.get(key)
        return frameset if opts.use_depth else frameset.without_depth()

    def _config(self, opts: PoseOptions) -> EstimatorConfig:
        return EstimatorConfig(pipeline=pipeline_config(opts, self.stages.settings.models_dir))

    def _verified(
        self,
        req: GateRequest | VerifyRequest,
        payloads: Sequence[P],
        decode: Callable[[P], X],
        field: str,
        what: str,
        verify: Callable[
            [Renderer, FrameSet, dict[int, Instrument], list[Instance3D], list[X], EstimatorConfig],
            V,
        ],
    ) -> tuple[V, EstimatorConfig]:
        """`verify` (`coarse_confidence`, `verify_answers`) of `req`'s poses (`payloads`, its
        `field`, checked aligned with its instances, decoded by `decode`) against its frame
        set -> (its answer, the config it ran with)."""
        check_aligned(req.instances, payloads, field, what)
        posed = [instance_from_payload(p) for p in req.instances]
        poses = [decode(p) for p in payloads]
        instruments = self.pose_instruments(req, {p.obj_id for p in poses}, req.options)
        frameset = self.frameset(req.frameset_key, req.options)
        config = self._config(req.options)
        return verify(self.stages.renderer, frameset, instruments, posed, poses, config), config

    def gate(self, req: GateRequest) -> GateResponse:
        t0 = time.perf_counter()
        conf, config = self._verified(
            req, req.coarse, coarse_from_payload, "coarse", "coarse poses", coarse_confidence
        )
        return GateResponse(
            confidences=conf,
            gate=config.coarse_gate,
            **stage_timing(t0),
        )

    def verify(self, req: VerifyRequest) -> VerifyResponse:
        t0 = time.perf_counter()
        out, _ = self._verified(req, req.poses, pose_from_payload, "poses", "poses", verify_answers)
        return VerifyResponse(
            poses=[pose_to_payload(p) for p in out.poses],
            masks=[
                [CamMask(cam_id=c, mask=encode_mask(m)) for c, m in sorted(ms.items())]
                for ms in out.masks
            ],
            **stage_timing(t0),
        )

    def track(self, req: TrackRequest) -> TrackResponse:
        from toolsight.tracking import Tracker, TrackingConfig

        t0 = time.perf_counter()
        frameset = self.frames.get(req.frameset_key)
        items = self.stages.instruments(req.instrument_ids)
        tracker = Tracker(
            [ins for _, ins in items],
            self.stages.renderer,
            TrackingConfig(use_depth=req.use_depth),
            models=self.sparse_models,
        )
        tracker.restore_tracks([track_from_payload(t) for t in req.tracks])
        updates = tracker.update(frameset) if req.update and tracker.track_ids else []
        for st in req.start:
            masks = {m.cam_id: decode_mask(m.mask) for m in st.masks}
            T = decode_array(st.T_world_from_obj, "start.T_world_from_obj")
            tracker.start(frameset, st.obj_id, T, track_id=str(st.obj_id), masks=masks)
        return TrackResponse(
            updates=[_update_payload(u) for u in updates],
            tracks=[track_to_payload(d) for d in tracker.export_tracks()],
            seconds=time.perf_counter() - t0,
            replica=REPLICA,
        )


def _update_payload(u: TrackUpdate) -> TrackUpdatePayload:
    return TrackUpdatePayload(
        track_id=u.track_id,
        obj_id=u.obj_id,
        path=u.path.value,
        T_world_from_obj=encode_array(u.T_world_from_obj),
        T_cam_from_obj=[
            CamPose(cam_id=int(c), T=encode_array(T)) for c, T in u.T_cam_from_obj.items()
        ],
        confidence=u.confidence,
        status=u.status.value,
        message=u.message,
        coverage=u.coverage,
        matched_fraction=u.matched_fraction,
        residual_px=u.residual_px,
        n_views=u.n_views,
        timings_s=dict(u.timings_s),
    )
