"""Descriptor backends behind one interface, chosen by name (docs/architecture.md code rule 6).

- `classical` (default): silhouette + profile + HOG + weak hue + metric size, no weights.
- `dinov2`: DINOv2 CLS token through ONNX Runtime. Its factory imports
  `toolsight.detection.descriptors.dinov2` lazily and calls `DinoV2Descriptor(**kwargs)`; that
  module (and the ONNX adapter it uses in `toolsight.models`) is provided separately.
"""

from __future__ import annotations

from typing import Any

from toolsight.detection.descriptors.base import (
    Descriptor,
    MaskedCrop,
    crop_masklet,
    median_masked_depth,
)
from toolsight.registry import BackendUnavailableError, Registry, config_from_kwargs, lazy_factory


class DescriptorUnavailableError(BackendUnavailableError):
    """A registered backend cannot be created (missing module, extra or model file)."""


def _classical(**kwargs: Any) -> Descriptor:
    from toolsight.detection.descriptors.classical import ClassicalConfig, ClassicalDescriptor

    return ClassicalDescriptor(config_from_kwargs(kwargs, ClassicalConfig, "classical descriptor"))


_REGISTRY: Registry[Descriptor] = Registry(
    "descriptor",
    {
        "classical": _classical,
        "dinov2": lazy_factory(
            "toolsight.detection.descriptors.dinov2",
            "DinoV2Descriptor",
            "Install the 'onnx' extra (pip install toolsight[onnx]) and pass model_path= to a "
            "local DINOv2 ONNX export (see docs/models.md).",
            DescriptorUnavailableError,
        ),
    },
)


def available_descriptors() -> list[str]:
    """Registered backend names (whether or not their dependencies are installed)."""
    return _REGISTRY.names()


def create_descriptor(name: str = "classical", **kwargs: Any) -> Descriptor:
    """Create a descriptor backend by name; kwargs go to the backend (classical: `config=` a
    `ClassicalConfig`, or its fields as keywords).

    Raises:
        ValueError: unknown name. DescriptorUnavailableError: the backend cannot be created.
    """
    return _REGISTRY.create(name, **kwargs)


__all__ = [
    "Descriptor",
    "DescriptorUnavailableError",
    "MaskedCrop",
    "available_descriptors",
    "create_descriptor",
    "crop_masklet",
    "median_masked_depth",
]
