"""Every named configuration in `toolsight.presets`; the settings' defaults resolve to them."""

from __future__ import annotations

import subprocess
import sys

from toolsight import presets
from toolsight.detection.association import AssociationConfig
from toolsight.detection.pipeline import DetectionConfig
from toolsight.detection.scoring import ScoringConfig
from toolsight.estimator import EstimatorConfig
from toolsight.pose.pipeline import PipelineConfig
from toolsight.tracking import TrackingConfig


def test_presets_are_the_defaults() -> None:
    assert presets.PAPER == AssociationConfig()
    assert presets.ROBUST != presets.PAPER
    assert DetectionConfig().association is presets.ROBUST
    assert DetectionConfig().scoring == ScoringConfig(keep_all_classes=True)
    assert DetectionConfig() == presets.DETECTION
    assert PipelineConfig() == presets.PIPELINE
    assert EstimatorConfig() == presets.ESTIMATOR
    assert TrackingConfig() == presets.TRACKING
    assert TrackingConfig().contour is presets.TRACKING_CONTOUR
    assert TrackingConfig().first_contour is presets.TRACKING_FIRST_PASS_CONTOUR
    # the tracker's refinements are lighter than the pose pipeline's
    assert presets.TRACKING_CONTOUR.iterations < PipelineConfig().contour.iterations


def test_no_import_cycle_whichever_module_comes_first() -> None:
    # the settings modules import the presets only when a default is made
    for first in (
        "import toolsight.presets",
        "from toolsight.detection.pipeline import DetectionConfig as C; C()",
        "from toolsight.tracking import TrackingConfig as C; C()",
        "from toolsight.estimator import EstimatorConfig as C; C()",
    ):
        subprocess.run([sys.executable, "-c", first], check=True, timeout=120)
