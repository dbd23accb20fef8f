"""The synthetic multi-view generator (BOP datasets with ground truth): `generate_dataset` with
its settings `SynthConfig`; the modules below are the generator's parts (rig, scene, sensor,
recording, the "or" domain, real-rig errors, tracking sequences). docs/synthetic-data.md."""

from toolsight.data.synth.config import SynthConfig
from toolsight.data.synth.dataset import SynthSummary, generate_dataset

__all__ = ["SynthConfig", "SynthSummary", "generate_dataset"]
