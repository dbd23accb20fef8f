"""Association service (docs/architecture.md step 4): `toolsight.detection.association.associate`
on the scored masklets of every view of a frame set, as `Detector.associate_views` does.

The association needs only each instrument's diameter and the median apparent length of its
templates (`TemplateSet.median_length_mm`): no proposer and no template bank is built; the
descriptor (named by the request, e.g. the DINOv2 ONNX model) is created on first use, only to
find the instruments' template sets in the cache (built there on a miss, as the detector would);
the EGL renderer is opened only for such a miss.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

from services.common.app import ServiceContext, StageRoute, stage_app_factory, stage_timing
from services.common.backends import StageBackend, detection_config
from services.common.codec import instance_to_payload, masklet_from_payload
from services.common.stage_api import ASSOCIATE, AssociateRequest, AssociateResponse
from toolsight.detection.descriptors import create_descriptor
from toolsight.detection.descriptors.base import Descriptor
from toolsight.detection.pipeline import DetectionConfig, associate_views
from toolsight.detection.templates import TemplateCache

#: (diameters, median template lengths) kept for this many instrument sets
_SIZES_KEPT = 16


class _Backend(StageBackend):
    #: the renderer is needed only to build a template set missing from the cache
    lazy_renderer = True

    def __init__(self, ctx: ServiceContext) -> None:
        super().__init__(ctx)
        self._descriptors: dict[str, Descriptor] = {}
        self._sizes: OrderedDict[tuple[Any, ...], tuple[dict[int, float], dict[int, float]]]
        self._sizes = OrderedDict()

    def _descriptor(self, config: DetectionConfig) -> Descriptor:
        """The descriptor backend of `config`, created once per name."""
        name = config.descriptor
        if name not in self._descriptors:
            kwargs = config.backend_kwargs.get(name, {})
            self._descriptors[name] = create_descriptor(name, **kwargs)
        return self._descriptors[name]

    def sizes(
        self, instrument_ids: Sequence[str], config: DetectionConfig
    ) -> tuple[dict[int, float], dict[int, float]]:
        """obj_id -> diameter, mm, and obj_id -> median template length, mm (`Detector.diameters`
        and `Detector.lengths` of these instruments with `config`'s descriptor and templates)."""
        items = self.stages.instruments(instrument_ids)
        key = (tuple((m["id"], m["created_at"]) for m, _ in items), config.descriptor)
        sizes = self._sizes.get(key)
        if sizes is not None:
            self._sizes.move_to_end(key)
            return sizes
        desc = self._descriptor(config)
        cache = TemplateCache(self.stages.store.templates_dir)
        sets = [
            cache.get_or_build(ins, self.stages.renderer, config.templates, desc)
            for _, ins in items
        ]
        sizes = (
            {ins.obj_id: ins.diameter for _, ins in items},
            {s.obj_id: s.median_length_mm for s in sets},
        )
        self._sizes[key] = sizes
        while len(self._sizes) > _SIZES_KEPT:
            self._sizes.popitem(last=False)
        return sizes

    def associate(self, req: AssociateRequest) -> AssociateResponse:
        t0 = time.perf_counter()
        frameset = self.frames.get(req.frameset_key)
        # the proposer is unused by association: the detector's config with the classical one
        config = detection_config(self.stages.settings, "classical", req.descriptor, req.use_depth)
        diameters, lengths = self.sizes(req.instrument_ids, config)
        scored = {v.cam_id: [masklet_from_payload(m) for m in v.masklets] for v in req.views}
        instances = associate_views(
            scored, frameset, diameters, lengths, config.association, req.use_depth
        )
        return AssociateResponse(
            instances=[instance_to_payload(i) for i in instances], **stage_timing(t0)
        )


ROUTES = [StageRoute(ASSOCIATE, "associate", _Backend.associate)]
create_app = stage_app_factory(
    "association", "Multi-view association of scored masklets into 3D instances.", _Backend, ROUTES
)


app = create_app()
