"""Coarse-pose service (docs/architecture.md step 5): `PosePipeline.coarse_instance` of one
instance."""

from __future__ import annotations

import time

from fastapi import FastAPI

from services.common.app import REPLICA, ServiceContext, StageRoute, create_stage_app
from services.common.backends import StageBackends
from services.common.codec import coarse_to_payload, instance_from_payload
from services.common.frames import FrameStore
from services.common.settings import Settings
from services.common.stage_api import CoarseRequest, CoarseResponse


class _Backend:
    def __init__(self, ctx: ServiceContext) -> None:
        s = ctx.settings
        self.stages = StageBackends(s)
        self.frames = FrameStore(ctx.redis, s.namespace, s.frame_ttl_s)
        from toolsight.pose.backends import create_coarse_backend

        if s.coarse_backend == "classical":
            create_coarse_backend(s.coarse_backend)

    def coarse(self, req: CoarseRequest) -> CoarseResponse:
        t0 = time.perf_counter()
        frameset = self.frames.get(req.frameset_key)
        instance = instance_from_payload(req.instance)
        pipe = self.stages.pose_pipeline(req.instrument_ids, instance.obj_id, req.options)
        coarse = pipe.coarse_instance(frameset, instance)
        return CoarseResponse(
            coarse=coarse_to_payload(coarse), seconds=time.perf_counter() - t0, replica=REPLICA
        )


def create_app(settings: Settings | None = None) -> FastAPI:
    return create_stage_app(
        "coarse_pose",
        title="toolsight coarse pose",
        description="Multi-view coarse pose of one 3D instance.",
        init=_Backend,
        routes=[StageRoute("/v1/coarse", "coarse", CoarseRequest, CoarseResponse, _Backend.coarse)],
        settings=settings,
    )


app = create_app()
