"""Instrument CAD models: loading (mm, BOP-centred), models_info, symmetries, bundled set."""

from toolsight.instruments._meshops import decimate_mesh, sample_texture, vertex_rgba
from toolsight.instruments.bundled import (
    ALL_NAMES,
    BUNDLED_GRIP_RGB,
    BUNDLED_NAMES,
    HELD_OUT_NAMES,
    SPLITS,
    STEEL_GRIP_RGB,
    STYLES,
    bundled_instrument,
    bundled_instruments,
    split_names,
)
from toolsight.instruments.instrument import (
    PART_NAMES,
    Instrument,
    compute_mesh_hash,
    sample_surface,
)
from toolsight.instruments.loading import (
    PLAUSIBLE_EXTENT_MM,
    SUPPORTED_EXTENSIONS,
    ImplausibleSizeWarning,
    InstrumentError,
    compute_model_info,
    instrument_from_mesh,
    load_instrument,
    mesh_diameter,
    save_instrument_ply,
)
from toolsight.instruments.model_info import ContinuousSymmetry, ModelInfo, symmetry_transforms

__all__ = [
    "ALL_NAMES",
    "BUNDLED_GRIP_RGB",
    "BUNDLED_NAMES",
    "HELD_OUT_NAMES",
    "PART_NAMES",
    "PLAUSIBLE_EXTENT_MM",
    "SPLITS",
    "STEEL_GRIP_RGB",
    "STYLES",
    "SUPPORTED_EXTENSIONS",
    "ContinuousSymmetry",
    "ImplausibleSizeWarning",
    "Instrument",
    "InstrumentError",
    "ModelInfo",
    "bundled_instrument",
    "bundled_instruments",
    "compute_mesh_hash",
    "compute_model_info",
    "decimate_mesh",
    "instrument_from_mesh",
    "load_instrument",
    "mesh_diameter",
    "sample_surface",
    "sample_texture",
    "save_instrument_ply",
    "split_names",
    "symmetry_transforms",
    "vertex_rgba",
]
