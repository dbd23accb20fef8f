"""Registration of one instrument: load its mesh, render + describe its templates into the
model store's TemplateCache, build its sparse viewpoint model for tracking next to them, and
track status pending -> rendering -> ready / failed."""

from __future__ import annotations

import logging
from typing import Any

from services.common.backends import template_config
from services.common.model_store import ModelStore
from services.common.settings import Settings
from toolsight.detection.templates import TemplateCache
from toolsight.render import Renderer
from toolsight.tracking.sparse_model import SparseModelStore

log = logging.getLogger("services.templates")


def register_instrument(
    store: ModelStore, renderer: Renderer, settings: Settings, instrument_id: str
) -> dict[str, Any]:
    """Render the templates of a pending instrument; returns its final metadata.

    Progress: 0.05 started, 0.3 mesh loaded (models_info known), 0.3-0.95 while the templates
    are rendered and described (per chunk of views), 1.0 templates and the sparse viewpoint
    model cached.
    A mesh that does not load, or a render that fails, leaves status `failed` with `error`.
    """
    from toolsight.detection.descriptors import create_descriptor

    store.update(instrument_id, status="rendering", progress=0.05, error=None)
    try:
        meta = store.get(instrument_id)
        ins, warns = store.load(meta)
        store.update(
            instrument_id,
            progress=0.3,
            models_info=ins.info.to_bop_dict(),
            mesh_hash=ins.mesh_hash,
            source_offset_mm=list(ins.source_offset_mm),
            warnings=warns,
            diameter_mm=ins.diameter,
        )
        kw = {"models_dir": str(settings.models_dir)} if settings.descriptor != "classical" else {}
        descriptor = create_descriptor(settings.descriptor, **kw)
        cache = TemplateCache(store.templates_dir)
        config = template_config(settings)

        def on_progress(fraction: float) -> None:
            # templates are the bulk of a registration: 0.3 -> 0.95 of the reported progress
            store.update(instrument_id, progress=round(0.3 + 0.65 * fraction, 3))

        ts = cache.get_or_build(ins, renderer, config, descriptor, progress=on_progress)
        key = cache.key_for(ins, config, descriptor)
        # tracking's sparse viewpoint model (toolsight.tracking, method "sparse")
        SparseModelStore(store.templates_dir).get(renderer, f"sparse:{ins.mesh_hash[:16]}", ins)
        return store.update(
            instrument_id,
            status="ready",
            progress=1.0,
            templates={
                "descriptor": descriptor.name,
                "descriptor_version": descriptor.version,
                "n_views": ts.n_views,
                "cache_key": key,
            },
        )
    except Exception as e:
        log.exception("registration failed")
        return store.update(
            instrument_id, status="failed", error=f"{type(e).__name__}: {e}", progress=1.0
        )
