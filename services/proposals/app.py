"""Proposals service (docs/architecture.md steps 2-3 for one view): `Detector.detect_view` on the
view named by (frameset_key, cam_id), scored against the requested instruments' template banks."""

from __future__ import annotations

import time

from services.common.app import ServiceContext, StageRoute, stage_app_factory, stage_timing
from services.common.backends import StageBackend
from services.common.codec import masklet_to_payload
from services.common.stage_api import PROPOSE, ProposeRequest, ProposeResponse


class _Backend(StageBackend):
    def __init__(self, ctx: ServiceContext) -> None:
        super().__init__(ctx)
        s = ctx.settings
        # load the default backends now, so readiness means "can serve"
        from toolsight.detection.descriptors import create_descriptor
        from toolsight.detection.proposals import create_proposer

        kw = {"models_dir": str(s.models_dir)}
        create_proposer(s.proposer, **(kw if s.proposer != "classical" else {}))
        create_descriptor(s.descriptor, **(kw if s.descriptor != "classical" else {}))

    def propose(self, req: ProposeRequest) -> ProposeResponse:
        t0 = time.perf_counter()
        view = self.frames.view(req.frameset_key, req.cam_id)
        det = self.stages.detector(req.instrument_ids, req.proposer, req.descriptor, req.use_depth)
        masklets = det.detect_view(view)
        return ProposeResponse(
            cam_id=req.cam_id,
            masklets=[masklet_to_payload(m) for m in masklets],
            **stage_timing(t0),
        )


ROUTES = [StageRoute(PROPOSE, "propose", _Backend.propose)]
create_app = stage_app_factory(
    "proposals", "Masklet proposals, descriptors and CNOS scoring of one view.", _Backend, ROUTES
)


app = create_app()
