"""Descriptor backends behind one interface, chosen by name (docs/architecture.md code rule 6).

- `classical` (default): silhouette + profile + HOG + weak hue + metric size, no weights.
- `dinov2`: DINOv2 CLS token through ONNX Runtime. Its factory imports
  `toolsight.detection.descriptors.dinov2` lazily and calls `DinoV2Descriptor(**kwargs)`; that
  module (and the ONNX adapter it uses in `toolsight.models`) is provided separately.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from toolsight.detection.descriptors.base import (
    Descriptor,
    MaskedCrop,
    crop_masklet,
    median_masked_depth,
)


class DescriptorUnavailableError(RuntimeError):
    """A registered backend cannot be created (missing module, extra or model file)."""


def _classical(**kwargs: Any) -> Descriptor:
    from toolsight.detection.descriptors.classical import ClassicalConfig, ClassicalDescriptor

    config = kwargs.pop("config", None)
    if config is not None and kwargs:
        raise ValueError(f"pass config= or ClassicalConfig fields, not both (got {sorted(kwargs)})")
    if config is None:
        try:
            config = ClassicalConfig(**kwargs)
        except TypeError as e:
            raise ValueError(f"classical descriptor: {e}") from None
    if not isinstance(config, ClassicalConfig):
        raise ValueError(f"config must be a ClassicalConfig, got {type(config).__name__}")
    return ClassicalDescriptor(config)


def _lazy(module: str, attr: str, hint: str) -> Callable[..., Descriptor]:
    def factory(**kwargs: Any) -> Descriptor:
        try:
            mod = importlib.import_module(module)
        except ImportError as e:
            raise DescriptorUnavailableError(
                f"descriptor backend needs module {module!r}, which could not be imported "
                f"({e}). {hint}"
            ) from e
        cls = getattr(mod, attr, None)
        if cls is None:
            raise DescriptorUnavailableError(f"module {module!r} does not define {attr!r}")
        return cls(**kwargs)

    return factory


#: name -> factory(**kwargs) -> Descriptor. Constant: backends are added here, not at runtime.
_FACTORIES: dict[str, Callable[..., Descriptor]] = {
    "classical": _classical,
    "dinov2": _lazy(
        "toolsight.detection.descriptors.dinov2",
        "DinoV2Descriptor",
        "Install the 'onnx' extra (pip install toolsight[onnx]) and pass model_path= to a local "
        "DINOv2 ONNX export (see MODEL_CONTRACTS.md).",
    ),
}


def available_descriptors() -> list[str]:
    """Registered backend names (whether or not their dependencies are installed)."""
    return sorted(_FACTORIES)


def create_descriptor(name: str = "classical", **kwargs: Any) -> Descriptor:
    """Create a descriptor backend by name; kwargs go to the backend (classical: `config=` a
    `ClassicalConfig`, or its fields as keywords).

    Raises:
        ValueError: unknown name. DescriptorUnavailableError: the backend cannot be created.
    """
    if name not in _FACTORIES:
        raise ValueError(f"unknown descriptor {name!r}; available: {available_descriptors()}")
    return _FACTORIES[name](**kwargs)


__all__ = [
    "Descriptor",
    "DescriptorUnavailableError",
    "MaskedCrop",
    "available_descriptors",
    "create_descriptor",
    "crop_masklet",
    "median_masked_depth",
]
