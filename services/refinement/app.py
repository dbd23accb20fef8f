"""Refinement service (ARCHITECTURE step 6): `PosePipeline.refine_instance` of one instance
from its coarse pose -> the final `PoseResult` with its status; the coarse gate before it
(`POST /v1/gate`: `toolsight.estimator.coarse_confidence`); the verification of a frame set's
final poses against its images (`POST /v1/verify`: `toolsight.estimator.verify_answers`,
which decides what is reported `ok` and renders the `ok` poses' masks); and tracking mode
(`POST /v1/track`): `toolsight.tracking.Tracker` restored from the request's track state, one
tracked update of every track and/or (re)starts, the new state returned (no track is kept
here; the instruments' sparse viewpoint models are, loaded once from the template cache where
registration built them)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request

from services.common.app import REPLICA, ServiceContext, context, create_service_app, run_stage
from services.common.backends import StageBackends, pipeline_config
from services.common.codec import (
    CamPose,
    InstancePayload,
    coarse_from_payload,
    decode_array,
    decode_mask,
    encode_array,
    encode_mask,
    instance_from_payload,
    pose_from_payload,
    pose_to_payload,
)
from services.common.frames import FrameStore
from services.common.settings import Settings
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
from services.refinement.calibrate import CalibrateRequest, CalibrateResponse, calibrate
from toolsight.data.frameset import FrameSet
from toolsight.estimator import EstimatorConfig, coarse_confidence, verify_answers
from toolsight.instruments.instrument import Instrument
from toolsight.tracking.sparse_model import SparseModelStore


def _check_aligned(
    instances: Sequence[InstancePayload], other: Sequence[Any], field: str, what: str
) -> None:
    """`other` (a request's `field`) is aligned with `instances`: same length, same obj_ids."""
    if len(instances) != len(other):
        raise ValueError(f"{len(instances)} instances but {len(other)} {what}")
    for k, (i, o) in enumerate(zip(instances, other, strict=True)):
        if i.obj_id != o.obj_id:
            raise ValueError(f"instances[{k}].obj_id {i.obj_id} != {field}[{k}].obj_id {o.obj_id}")


class _Backend:
    def __init__(self, ctx: ServiceContext) -> None:
        s = ctx.settings
        self.stages = StageBackends(s)
        self.frames = FrameStore(ctx.redis, s.namespace, s.frame_ttl_s)
        self.sparse_models = SparseModelStore(self.stages.store.templates_dir)

    def refine(self, req: RefineRequest) -> RefineResponse:
        t0 = time.perf_counter()
        frameset = self.frames.get(req.frameset_key)
        instance = instance_from_payload(req.instance)
        pipe = self.stages.pose_pipeline(req.instrument_ids, instance.obj_id, req.options)
        pose = pipe.refine_instance(frameset, instance, coarse_from_payload(req.coarse))
        return RefineResponse(
            pose=pose_to_payload(pose), seconds=time.perf_counter() - t0, replica=REPLICA
        )

    def _instruments(
        self, req: StageRequest, obj_ids: set[int], opts: PoseOptions
    ) -> dict[int, Instrument]:
        """obj_id -> instrument; the pipelines upload each instrument's mesh under the render
        keys the verification uses."""
        return {
            o: self.stages.pose_pipeline(req.instrument_ids, o, opts).instruments[o]
            for o in sorted(obj_ids)
        }

    def _frameset(self, key: str, opts: PoseOptions) -> FrameSet:
        frameset = self.frames.get(key)
        return frameset if opts.use_depth else frameset.without_depth()

    def _config(self, opts: PoseOptions) -> EstimatorConfig:
        return EstimatorConfig(pipeline=pipeline_config(opts, self.stages.settings.models_dir))

    def gate(self, req: GateRequest) -> GateResponse:
        t0 = time.perf_counter()
        _check_aligned(req.instances, req.coarse, "coarse", "coarse poses")
        posed = [instance_from_payload(p) for p in req.instances]
        coarse = [coarse_from_payload(c) for c in req.coarse]
        instruments = self._instruments(req, {c.obj_id for c in coarse}, req.options)
        frameset = self._frameset(req.frameset_key, req.options)
        config = self._config(req.options)
        conf = coarse_confidence(self.stages.renderer, frameset, instruments, posed, coarse, config)
        return GateResponse(
            confidences=conf,
            gate=config.coarse_gate,
            seconds=time.perf_counter() - t0,
            replica=REPLICA,
        )

    def verify(self, req: VerifyRequest) -> VerifyResponse:
        t0 = time.perf_counter()
        _check_aligned(req.instances, req.poses, "poses", "poses")
        posed = [instance_from_payload(p) for p in req.instances]
        poses = [pose_from_payload(p) for p in req.poses]
        instruments = self._instruments(req, {p.obj_id for p in poses}, req.options)
        frameset = self._frameset(req.frameset_key, req.options)
        config = self._config(req.options)
        out = verify_answers(self.stages.renderer, frameset, instruments, posed, poses, config)
        return VerifyResponse(
            poses=[pose_to_payload(p) for p in out.poses],
            masks=[
                [CamMask(cam_id=c, mask=encode_mask(m)) for c, m in sorted(ms.items())]
                for ms in out.masks
            ],
            seconds=time.perf_counter() - t0,
            replica=REPLICA,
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
            updates=[
                TrackUpdatePayload(
                    track_id=u.track_id,
                    obj_id=u.obj_id,
                    path=u.path.value,
                    T_world_from_obj=encode_array(u.T_world_from_obj),
                    T_cam_from_obj=[
                        CamPose(cam_id=int(c), T=encode_array(T))
                        for c, T in u.T_cam_from_obj.items()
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
                for u in updates
            ],
            tracks=[track_to_payload(d) for d in tracker.export_tracks()],
            seconds=time.perf_counter() - t0,
            replica=REPLICA,
        )


def create_app(settings: Settings | None = None) -> FastAPI:
    app = create_service_app(
        "refinement",
        title="toolsight refinement",
        description="Occlusion-aware multi-view contour refinement of one coarse pose; "
        "image verification of a frame set's final poses; tracking-mode updates from previous "
        "poses.",
        init=_Backend,
        settings=settings,
    )

    @app.post("/v1/refine", response_model=RefineResponse, tags=["stage"])
    async def refine(req: RefineRequest, request: Request) -> RefineResponse:
        ctx = context(request)
        return await run_stage(ctx, ctx.backend.refine, req)

    @app.post("/v1/gate", response_model=GateResponse, tags=["stage"])
    async def gate(req: GateRequest, request: Request) -> GateResponse:
        """The coarse gate: verify the coarse poses; instances below `gate` skip refinement."""
        ctx = context(request)
        return await run_stage(ctx, ctx.backend.gate, req)

    @app.post("/v1/verify", response_model=VerifyResponse, tags=["stage"])
    async def verify(req: VerifyRequest, request: Request) -> VerifyResponse:
        """The verified status, confidence and rendered masks of a frame set's final poses."""
        ctx = context(request)
        return await run_stage(ctx, ctx.backend.verify, req)

    @app.post("/v1/track", response_model=TrackResponse, tags=["stage"])
    async def track(req: TrackRequest, request: Request) -> TrackResponse:
        """Tracking mode: one tracked update of the request's tracks and/or (re)starts."""
        ctx = context(request)
        return await run_stage(ctx, ctx.backend.track, req)

    @app.post("/v1/calibrate", response_model=CalibrateResponse, tags=["stage"])
    async def calibrate_rig(req: CalibrateRequest, request: Request) -> CalibrateResponse:
        """Add a frame set's verified poses to a rig's calibration (services/refinement/
        calibrate.py)."""
        ctx = context(request)
        return await run_stage(ctx, calibrate, ctx.backend, req, REPLICA)

    return app


app = create_app()
