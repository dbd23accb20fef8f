"""Refinement service (docs/architecture.md step 6): `PosePipeline.refine_instance` of one instance
from its coarse pose -> the final `PoseResult` with its status; the coarse gate before it
(`POST /v1/gate`: `toolsight.estimator.coarse_confidence`); the verification of a frame set's
final poses against its images (`POST /v1/verify`: `toolsight.estimator.verify_answers`,
which decides what is reported `ok` and renders the `ok` poses' masks); tracking mode
(`POST /v1/track`): `toolsight.tracking.Tracker` restored from the request's track state, one
tracked update of every track and/or (re)starts, the new state returned (no track is kept
here; the instruments' sparse viewpoint models are, loaded once from the template cache where
registration built them); and a rig's calibration update (`POST /v1/calibrate`,
`services.refinement.calibrate`). The compute is `services.refinement.backend`."""

from __future__ import annotations

from typing import Any

from services.common.app import REPLICA, StageRoute, stage_app_factory
from services.common.stage_api import (
    GateRequest,
    GateResponse,
    RefineRequest,
    RefineResponse,
    TrackRequest,
    TrackResponse,
    VerifyRequest,
    VerifyResponse,
)
from services.refinement.backend import RefinementBackend
from services.refinement.calibrate import CalibrateRequest, CalibrateResponse, calibrate


def _calibrate(backend: RefinementBackend, req: CalibrateRequest) -> Any:
    return calibrate(backend, req, REPLICA)


_B = RefinementBackend
ROUTES = [
    StageRoute("/v1/refine", "refine", RefineRequest, RefineResponse, _B.refine),
    StageRoute(
        "/v1/gate",
        "gate",
        GateRequest,
        GateResponse,
        _B.gate,
        "The coarse gate: verify the coarse poses; instances below `gate` skip refinement.",
    ),
    StageRoute(
        "/v1/verify",
        "verify",
        VerifyRequest,
        VerifyResponse,
        _B.verify,
        "The verified status, confidence and rendered masks of a frame set's final poses.",
    ),
    StageRoute(
        "/v1/track",
        "track",
        TrackRequest,
        TrackResponse,
        _B.track,
        "Tracking mode: one tracked update of the request's tracks and/or (re)starts.",
    ),
    StageRoute(
        "/v1/calibrate",
        "calibrate_rig",
        CalibrateRequest,
        CalibrateResponse,
        _calibrate,
        "Add a frame set's verified poses to a rig's calibration (services/refinement/\n"
        "calibrate.py).",
    ),
]


create_app = stage_app_factory(
    "refinement",
    "Occlusion-aware multi-view contour refinement of one coarse pose; image verification of a "
    "frame set's final poses; tracking-mode updates from previous poses.",
    RefinementBackend,
    ROUTES,
)


app = create_app()
