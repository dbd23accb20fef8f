"""Every named configuration in one module (hloc's `confs`: named presets of the settings
dataclasses); the settings' defaults that are not a dataclass's own defaults refer to it.

Association (docs/architecture.md step 4):

* `PAPER`: the paper's association as published (`AssociationConfig()`): greedy clustering of
  the triangulated masklet pairs by descending S_p, no gates, no monocular instances, an
  instance scores its best S_p. `DetectionConfig(association=PAPER)` runs it in the pipeline.
* `ROBUST`: what the detection stage uses by default (`DetectionConfig().association`): the
  paper's clustering plus geometric pair gates, the monocular fallback, re-scoring by
  multi-view support and pooling of the members' class evidence.

Detection: `DETECTION_SCORING` (`DetectionConfig().scoring`), CNOS scoring that keeps every
class for the association's argmax.

Tracking (`TrackingConfig().contour` / `.first_contour`): `TRACKING_CONTOUR` and
`TRACKING_FIRST_PASS_CONTOUR`, the tracker's contour refinements: a close start, so fewer points
and iterations than the pose pipeline's `ContourRefineConfig()`, on colour-segmented masks that
lie `SEGMENT_OUTSET_PX` outside the outline.

The pose pipeline (`PipelineConfig()`) and the estimator (`EstimatorConfig()`) use their
dataclasses' own defaults. This module imports only the settings modules it builds from
(association, scoring, contour settings), so that the detection stage and the tracker can take
their defaults from it without an import cycle.
"""

from __future__ import annotations

from toolsight.detection.association import AssociationConfig
from toolsight.detection.scoring import ScoringConfig
from toolsight.pose.contour_config import ContourRefineConfig

__all__ = [
    "DETECTION_SCORING",
    "PAPER",
    "ROBUST",
    "SEGMENT_OUTSET_PX",
    "TRACKING_CONTOUR",
    "TRACKING_FIRST_PASS_CONTOUR",
]

#: The paper's association as published (the defaults of `AssociationConfig`).
PAPER = AssociationConfig()

#: Settings that reject chance ray crossings and keep every confident masklet (recommended;
#: the detection stage's default). Pooling of class evidence member_blend 0.4 / member_promote
#: 0.5 chosen on tuning seeds 7-13 (7 sets x RGB-D/RGB, 5-view classical mask AP +0.002 to
#: +0.043 over single-view, none lower; 0.25: +0.003 to +0.033, 0.55 below 0.4 on 4 RGB sets);
#: member_rescore_min_views 3: 2-camera detections keep their single-view scores (see the
#: attribute).
ROBUST = AssociationConfig(
    max_miss_fraction=0.5,
    min_depth_mm=100.0,
    depth_tolerance_fraction=0.6,
    monocular=True,
    rescore="support",
    own_class_only=True,
    member_factor=0.95,
    member_blend=0.4,
    member_promote=0.5,
    member_rescore_min_views=3,
)

#: The detection stage's CNOS scoring: every instrument's S_c kept for the association's argmax.
DETECTION_SCORING = ScoringConfig(keep_all_classes=True)

#: The tracker's colour-segmented masks lie this far outside the object's outline, px (tuned on
#: tuning sequences, seeds 5 and 6: 0 / 0.3 / 0.6 gave a median ADD(-S) 0.73 / 0.84 / 0.64 mm
#: and 0.69 / 0.46 / 0.39 mm; `ContourRefineConfig.mask_outset_px`).
SEGMENT_OUTSET_PX = 0.5

#: The tracker's first pass (with `TrackingConfig.second_pass`): it only has to land within the
#: second pass's narrow band: few points, loose tolerances; an LM step under 0.25 mm / 0.25 deg
#: ends the round (tuning seeds 5 / 6, step_tol_frac 0.1 -> 0.5: CPU per instrument -0 / -11 %,
#: mean ADD(-S) 0.77 -> 0.73 / 0.73 -> 0.62 mm).
TRACKING_FIRST_PASS_CONTOUR = ContourRefineConfig(
    iterations=20,
    max_contour_points=80,
    max_model_points=400,
    stall_rounds=1,
    convergence_tol_mm=0.5,
    convergence_tol_deg=0.5,
    step_tol_frac=0.5,
    mask_outset_px=SEGMENT_OUTSET_PX,
)

#: The tracker's contour refinement (its second pass): a close start, so fewer points and
#: iterations than the pose pipeline's refinement.
TRACKING_CONTOUR = ContourRefineConfig(
    iterations=40,
    max_contour_points=150,
    max_model_points=600,
    stall_rounds=1,
    mask_outset_px=SEGMENT_OUTSET_PX,
)
