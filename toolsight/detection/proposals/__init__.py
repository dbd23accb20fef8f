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

import importlib
from collections.abc import Callable
from typing import Any

from toolsight.detection.proposals.base import Proposer


class ProposerUnavailableError(RuntimeError):
    """A registered backend cannot be created (missing module, extra or model file)."""


def _classical(**kwargs: Any) -> Proposer:
    from toolsight.detection.proposals.classical import ClassicalProposer, ClassicalProposerConfig

    config = kwargs.pop("config", None)
    if config is not None and kwargs:
        raise ValueError(
            f"pass config= or ClassicalProposerConfig fields, not both (got {sorted(kwargs)})"
        )
    if config is None:
        try:
            config = ClassicalProposerConfig(**kwargs)
        except TypeError as e:
            raise ValueError(f"classical proposer: {e}") from None
    if not isinstance(config, ClassicalProposerConfig):
        raise ValueError(f"config must be a ClassicalProposerConfig, got {type(config).__name__}")
    return ClassicalProposer(config)


def _lazy(modules: tuple[str, ...], attr: str, hint: str) -> Callable[..., Proposer]:
    def factory(**kwargs: Any) -> Proposer:
        errors: list[str] = []
        for module in modules:
            try:
                mod = importlib.import_module(module)
            except ImportError as e:
                errors.append(f"{module!r}: {e}")
                continue
            cls = getattr(mod, attr, None)
            if cls is None:
                errors.append(f"{module!r} does not define {attr!r}")
                continue
            return cls(**kwargs)
        raise ProposerUnavailableError(
            f"proposal backend needs {attr!r} from one of {list(modules)}, none usable "
            f"({'; '.join(errors)}). {hint}"
        )

    return factory


#: name -> factory(**kwargs) -> Proposer. Constant: backends are added here, not at runtime.
_FACTORIES: dict[str, Callable[..., Proposer]] = {
    "classical": _classical,
    "sam2": _lazy(
        ("toolsight.detection.proposals.sam2",),
        "Sam2Proposer",
        "Install the 'onnx' extra (pip install toolsight[onnx]) and pass the paths of a local "
        "SAM2 ONNX export (see MODEL_CONTRACTS.md), or use the 'classical' backend.",
    ),
}


def available_proposers() -> list[str]:
    """Registered backend names (whether or not their dependencies are installed)."""
    return sorted(_FACTORIES)


def create_proposer(name: str = "classical", **kwargs: Any) -> Proposer:
    """Create a proposal backend by name; kwargs go to the backend (classical: `config=` a
    `ClassicalProposerConfig`, or its fields as keywords).

    Raises:
        ValueError: unknown name or bad options. ProposerUnavailableError: the backend cannot be
        created (e.g. `sam2` without its module or model files).
    """
    if name not in _FACTORIES:
        raise ValueError(f"unknown proposer {name!r}; available: {available_proposers()}")
    return _FACTORIES[name](**kwargs)


__all__ = [
    "Proposer",
    "ProposerUnavailableError",
    "available_proposers",
    "create_proposer",
]
