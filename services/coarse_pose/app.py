"""Coarse-pose service (docs/architecture.md step 5): `PosePipeline.coarse_instance` of one
instance."""

from __future__ import annotations

import time

from services.common.app import ServiceContext, StageRoute, stage_app_factory, stage_timing
from services.common.backends import StageBackend
from services.common.codec import coarse_to_payload, instance_from_payload
from services.common.stage_api import COARSE, CoarseRequest, CoarseResponse


class _Backend(StageBackend):
    def __init__(self, ctx: ServiceContext) -> None:
        super().__init__(ctx)
        s = ctx.settings
        from toolsight.pose.backends import create_coarse_backend

        if s.coarse_backend == "classical":
            create_coarse_backend(s.coarse_backend)

    def coarse(self, req: CoarseRequest) -> CoarseResponse:
        t0 = time.perf_counter()
        frameset = self.frames.get(req.frameset_key)
        instance = instance_from_payload(req.instance)
        pipe = self.stages.pose_pipeline(req.instrument_ids, instance.obj_id, req.options)
        coarse = pipe.coarse_instance(frameset, instance)
        return CoarseResponse(coarse=coarse_to_payload(coarse), **stage_timing(t0))


ROUTES = [StageRoute(COARSE, "coarse", _Backend.coarse)]
create_app = stage_app_factory(
    "coarse_pose", "Multi-view coarse pose of one 3D instance.", _Backend, ROUTES
)


app = create_app()
