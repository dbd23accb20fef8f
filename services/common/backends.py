"""Core objects the stages hold, built from the model store and cached per process.

Every stage builds its `toolsight` objects with the same functions and settings as the
in-process path (`DetectionConfig` / `PipelineConfig` defaults, only the requested fields
replaced), so a frame set gives the same numbers through the services.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol, TypeVar

import redis

from services.common.frames import FrameStore
from services.common.model_store import ModelStore, UnknownInstrumentError
from services.common.settings import Settings
from services.common.stage_api import PoseOptions
from toolsight.detection.pipeline import DetectionConfig, Detector
from toolsight.detection.templates import TemplateConfig
from toolsight.instruments import Instrument
from toolsight.pose.pipeline import PipelineConfig, PosePipeline
from toolsight.render import Renderer, create_renderer

_WEIGHTED = {"sam2", "dinov2", "foundationpose"}

T = TypeVar("T")


class NotReadyError(RuntimeError):
    """An instrument is not (yet) ready to be used."""


def template_config(settings: Settings) -> TemplateConfig:
    return TemplateConfig(n_views=settings.template_views)


def detection_config(
    settings: Settings, proposer: str, descriptor: str, use_depth: bool
) -> DetectionConfig:
    kwargs: dict[str, dict[str, object]] = {
        name: {"models_dir": str(settings.models_dir)}
        for name in (proposer, descriptor)
        if name in _WEIGHTED
    }
    return DetectionConfig(
        proposer=proposer,
        descriptor=descriptor,
        backend_kwargs=kwargs,
        templates=template_config(settings),
        use_depth=use_depth,
    )


def pipeline_config(options: PoseOptions, models_dir: Path | str | None = None) -> PipelineConfig:
    """The pose settings of a request; `models_dir` is where ONNX-backed coarse backends
    (foundationpose) read their files."""
    base = PipelineConfig()
    kwargs: dict[str, dict[str, object]] = {}
    if models_dir is not None and options.coarse_backend in _WEIGHTED:
        kwargs[options.coarse_backend] = {"models_dir": str(models_dir)}
    return replace(
        base,
        max_instances_per_class=options.max_instances_per_class,
        min_instance_score=options.min_instance_score,
        coarse=replace(base.coarse, backend=options.coarse_backend, backend_kwargs=kwargs),
        refine=options.refine,
        use_depth=options.use_depth,
    )


class StageBackends:
    """One renderer (this thread's GL context), the model store, and LRU caches of detectors
    and pose pipelines keyed by their instruments and settings. Use from one thread.

    The EGL renderer is opened at construction (a stage that cannot render is not ready),
    unless `lazy_renderer`: then on first use (the association stage renders only to build
    missing template sets)."""

    def __init__(
        self, settings: Settings, renderer: Renderer | None = None, *, lazy_renderer: bool = False
    ) -> None:
        self.settings = settings
        self.store = ModelStore(settings.model_store)
        self._renderer = renderer
        if renderer is None and not lazy_renderer:
            self._renderer = create_renderer("egl")
        self._detectors: OrderedDict[tuple[Any, ...], Detector] = OrderedDict()
        self._poses: OrderedDict[tuple[Any, ...], PosePipeline] = OrderedDict()

    @property
    def renderer(self) -> Renderer:
        """The stage's renderer (opened here on first use when constructed lazily)."""
        if self._renderer is None:
            self._renderer = create_renderer("egl")
        return self._renderer

    def instruments(self, instrument_ids: Sequence[str]) -> list[tuple[dict[str, Any], Instrument]]:
        """(meta, Instrument) of each id, in the given order; all must be ready."""
        out = []
        for iid in instrument_ids:
            meta = self.store.get(iid)
            if meta.get("status") != "ready":
                raise NotReadyError(f"instrument {iid} is {meta.get('status')}, not ready")
            out.append((meta, self.store.instrument(meta)))
        if not out:
            raise NotReadyError("no instrument to look for")
        return out

    def detector(
        self, instrument_ids: Sequence[str], proposer: str, descriptor: str, use_depth: bool
    ) -> Detector:
        items = self.instruments(instrument_ids)
        key = (
            tuple((m["id"], m["created_at"]) for m, _ in items),
            proposer,
            descriptor,
            use_depth,
        )
        return _cached(
            self._detectors,
            key,
            lambda: Detector(
                [ins for _, ins in items],
                self.renderer,
                detection_config(self.settings, proposer, descriptor, use_depth),
                cache_dir=self.store.templates_dir,
            ),
            4,
        )

    def pose_pipeline(
        self, instrument_ids: Sequence[str], obj_id: int, options: PoseOptions
    ) -> PosePipeline:
        """A pipeline holding the instrument with `obj_id` (one of `instrument_ids`): a pose
        depends only on its own instrument, so pipelines are kept per instrument."""
        items = [(m, i) for m, i in self.instruments(instrument_ids) if i.obj_id == obj_id]
        if not items:
            raise UnknownInstrumentError(f"no requested instrument has obj_id {obj_id}")
        meta, ins = items[0]
        config = pipeline_config(options, self.settings.models_dir)
        key = (meta["id"], meta["created_at"], repr(config))
        return _cached(self._poses, key, lambda: PosePipeline([ins], self.renderer, config), 16)


def _cached(
    cache: OrderedDict[tuple[Any, ...], T], key: tuple[Any, ...], make: Callable[[], T], size: int
) -> T:
    """`cache[key]`, made by `make()` on a miss; least recently used entries beyond `size`
    are dropped."""
    hit = cache.get(key)
    if hit is not None:
        cache.move_to_end(key)
        return hit
    value = cache[key] = make()
    while len(cache) > size:
        cache.popitem(last=False)
    return value


class StageContext(Protocol):
    """What a stage backend is built from (`services.common.app.ServiceContext`)."""

    settings: Settings
    redis: redis.Redis


class StageBackend:
    """The base of a stage service's backend (`ctx.backend`, its `init`): the core objects
    (`stages`) and the frame store (`frames`) every stage computes with. A stage that renders
    only now and then sets `lazy_renderer` (see `StageBackends`)."""

    lazy_renderer = False

    def __init__(self, ctx: StageContext) -> None:
        s = ctx.settings
        self.stages = StageBackends(s, lazy_renderer=self.lazy_renderer)
        self.frames = FrameStore(ctx.redis, s.namespace, s.frame_ttl_s)
