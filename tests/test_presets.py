"""Every named configuration in `toolsight.presets`; the settings' defaults refer to them."""

from __future__ import annotations

import subprocess
import sys

from toolsight import presets
from toolsight.detection.association import AssociationConfig
from toolsight.detection.pipeline import DetectionConfig
from toolsight.detection.scoring import ScoringConfig
from toolsight.pose.pipeline import PipelineConfig
from toolsight.tracking import TrackingConfig


def test_presets_are_the_defaults() -> None:
    assert presets.PAPER == AssociationConfig()
    assert presets.ROBUST != presets.PAPER
    assert DetectionConfig().association is presets.ROBUST
    assert DetectionConfig().scoring is presets.DETECTION_SCORING
    assert presets.DETECTION_SCORING == ScoringConfig(keep_all_classes=True)
    assert TrackingConfig().contour is presets.TRACKING_CONTOUR
    assert TrackingConfig().first_contour is presets.TRACKING_FIRST_PASS_CONTOUR
    for cfg in (presets.TRACKING_CONTOUR, presets.TRACKING_FIRST_PASS_CONTOUR):
        assert cfg.mask_outset_px == presets.SEGMENT_OUTSET_PX
        # the tracker's refinements are lighter than the pose pipeline's
        assert cfg.iterations < PipelineConfig().contour.iterations


def test_presets_import_first() -> None:
    # presets imports only the settings modules it builds from
    code = "import toolsight.presets, sys; print(int('toolsight.tracking.tracker' in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "0"
