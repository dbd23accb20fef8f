"""Detection stage as one call (ARCHITECTURE steps 1-4): registered instruments' templates,
per-view masklet proposals, CNOS scoring, multi-view association -> 3D instances."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from toolsight.data.frameset import FrameSet
from toolsight.detection.association import ROBUST, AssociationConfig, associate
from toolsight.detection.descriptors import create_descriptor
from toolsight.detection.proposals import create_proposer
from toolsight.detection.scoring import ScoringConfig, TemplateBank, score_view
from toolsight.detection.templates import TemplateCache, TemplateConfig, build_templates
from toolsight.detection.types import Instance3D, Masklet
from toolsight.instruments.instrument import Instrument
from toolsight.render.base import Renderer


@dataclass(frozen=True)
class DetectionConfig:
    """Detection-stage settings.

    Attributes:
        proposer: proposal backend name ("classical", "sam2").
        descriptor: descriptor backend name ("classical", "dinov2").
        backend_kwargs: extra keyword arguments per backend name (e.g. models_dir).
        templates: template rendering settings.
        scoring: CNOS scoring settings (all classes kept for the association's argmax).
        association: association settings (default: ROBUST gates + monocular fallback +
            support re-scoring).
        use_depth: use depth where the frame set has it.
    """

    proposer: str = "classical"
    descriptor: str = "classical"
    backend_kwargs: dict[str, dict[str, object]] = field(default_factory=dict)
    templates: TemplateConfig = field(default_factory=TemplateConfig)
    scoring: ScoringConfig = field(default_factory=lambda: ScoringConfig(keep_all_classes=True))
    association: AssociationConfig = ROBUST
    use_depth: bool = True


@dataclass
class DetectionOutput:
    """What the detection stage found in one frame set."""

    masklets: dict[int, list[Masklet]]
    instances: list[Instance3D]
    timings_s: dict[str, float]


class Detector:
    """Holds the backends and every registered instrument's templates (built or loaded from the
    on-disk cache once); `detect` runs proposals, scoring and association on a frame set."""

    def __init__(
        self,
        instruments: Sequence[Instrument],
        renderer: Renderer,
        config: DetectionConfig | None = None,
        cache_dir: str | Path | None = None,
    ) -> None:
        self.config = cfg = config or DetectionConfig()
        self.instruments = {ins.obj_id: ins for ins in instruments}
        self.proposer = create_proposer(cfg.proposer, **cfg.backend_kwargs.get(cfg.proposer, {}))
        self.descriptor = create_descriptor(
            cfg.descriptor, **cfg.backend_kwargs.get(cfg.descriptor, {})
        )
        cache = TemplateCache(cache_dir) if cache_dir is not None else None
        sets = []
        for ins in instruments:
            if cache is not None:
                sets.append(cache.get_or_build(ins, renderer, cfg.templates, self.descriptor))
            else:
                sets.append(build_templates(ins, renderer, cfg.templates, self.descriptor))
        self.template_sets = {s.obj_id: s for s in sets}
        self.bank = TemplateBank.from_sets(sets)
        self.diameters = {ins.obj_id: ins.diameter for ins in instruments}
        self.lengths = {s.obj_id: s.median_length_mm for s in sets}

    def detect(self, frameset: FrameSet) -> DetectionOutput:
        cfg = self.config
        fs = frameset if cfg.use_depth else frameset.without_depth()
        t0 = time.perf_counter()
        scored: dict[int, list[Masklet]] = {}
        t_prop = 0.0
        for view in fs.views:
            ta = time.perf_counter()
            proposals = self.proposer.propose(view)
            t_prop += time.perf_counter() - ta
            scored[view.cam_id] = score_view(
                proposals, view, self.descriptor, self.bank, cfg.scoring
            )
        t1 = time.perf_counter()
        instances = associate(
            [m for ms in scored.values() for m in ms],
            {v.cam_id: v.camera for v in fs.views},
            self.diameters,
            cfg.association,
            depths={v.cam_id: v.depth for v in fs.views},
            lengths_mm=self.lengths,
        )
        t2 = time.perf_counter()
        return DetectionOutput(
            scored,
            instances,
            {
                "proposals": t_prop,
                "scoring": t1 - t0 - t_prop,
                "association": t2 - t1,
                "total": t2 - t0,
            },
        )
