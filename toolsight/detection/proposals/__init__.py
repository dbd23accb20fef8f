"""Masklet proposal backends behind one interface, chosen by name (docs/architecture.md code
rule 6).

- `classical` (default, no weights): contrast to the local drape colour and height above the
  support plane; multi-level connected components plus a region hierarchy, filtered by size
  and metric extent (see `toolsight.detection.proposals.classical`).
- `sam2`: SAM2 automatic mask generation through ONNX Runtime. Its factory imports
  `toolsight.detection.proposals.sam2` lazily and calls its `Sam2Proposer(**kwargs)` (model
  files and ONNX Runtime via `toolsight.models.sam2`); errors about missing files come from it.
"""

from __future__ import annotations

from typing import Any

from toolsight.detection.proposals.base import Proposer
from toolsight.registry import BackendUnavailableError, Registry, config_from_kwargs, lazy_factory


class ProposerUnavailableError(BackendUnavailableError):
    """A registered backend cannot be created (missing module, extra or model file)."""


def _classical(**kwargs: Any) -> Proposer:
    from toolsight.detection.proposals.classical import ClassicalProposer, ClassicalProposerConfig

    return ClassicalProposer(
        config_from_kwargs(kwargs, ClassicalProposerConfig, "classical proposer")
    )


_REGISTRY: Registry[Proposer] = Registry(
    "proposer",
    {
        "classical": _classical,
        "sam2": lazy_factory(
            "toolsight.detection.proposals.sam2",
            "Sam2Proposer",
            "Install the 'onnx' extra (pip install toolsight[onnx]) and pass the paths of a "
            "local SAM2 ONNX export (see docs/models.md), or use the 'classical' backend.",
            ProposerUnavailableError,
        ),
    },
)


def available_proposers() -> list[str]:
    """Registered backend names (whether or not their dependencies are installed)."""
    return _REGISTRY.names()


def create_proposer(name: str = "classical", **kwargs: Any) -> Proposer:
    """Create a proposal backend by name; kwargs go to the backend (classical: `config=` a
    `ClassicalProposerConfig`, or its fields as keywords).

    Raises:
        ValueError: unknown name or bad options. ProposerUnavailableError: the backend cannot be
        created (e.g. `sam2` without its module or model files).
    """
    return _REGISTRY.create(name, **kwargs)


__all__ = [
    "Proposer",
    "ProposerUnavailableError",
    "available_proposers",
    "create_proposer",
]
