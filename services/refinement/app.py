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
from services.common.stage_api import GATE, REFINE, TRACK, VERIFY
from services.refinement.backend import RefinementBackend
from services.refinement.calibrate import CALIBRATE, CalibrateRequest, calibrate


def _calibrate(backend: RefinementBackend, req: CalibrateRequest) -> Any:
    return calibrate(backend, req, REPLICA)


_B = RefinementBackend
ROUTES = [
    StageRoute(REFINE, "refine", _B.refine),
    StageRoute(
        GATE,
        "gate",
        _B.gate,
        "The coarse gate: verify the coarse poses; instances below `gate` skip refinement.",
    ),
    StageRoute(
        VERIFY,
        "verify",
        _B.verify,
        "The verified status, confidence and rendered masks of a frame set's final poses.",
    ),
    StageRoute(
        TRACK,
        "track",
        _B.track,
        "Tracking mode: one tracked update of the request's tracks and/or (re)starts.",
    ),
    StageRoute(
        CALIBRATE,
        "calibrate_rig",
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
