"""Coarse-pose backends behind one interface, chosen by name (`create_coarse_backend`).

A backend turns the views of one instance into a `CoarseSession` that the multi-view driver
(`toolsight.pose.coarse`) calls with batches of hypotheses:

- `prescore(T_cam_from_obj (N, V, 4, 4))` -> (N, V) cheap scores of every hypothesis in every
  view, or None when the backend has no cheap score (then every hypothesis is refined);
- `refine(view_index, T_cam_from_obj (N, 4, 4))` -> `RefineOutput`: N hypotheses refined in
  that view's camera frame (one batched call per view; FoundationPose: the refiner network on
  160x160 crops);
- `score(T_cam_from_obj (N, V, 4, 4))` -> (N, V): one call over all N*V (hypothesis, view)
  pairs (FoundationPose: one scorer pass over the whole sequence); higher is better.
- optional `refine_all(T_cam_from_obj (N, V, 4, 4))` -> one `RefineOutput` per view: the same
  as `refine` for every view, batched (the driver uses it when present).

Factories import their heavy dependencies lazily, so importing this package is cheap.
"""

from __future__ import annotations

from typing import Any

from toolsight.pose.backends.base import CoarseBackend, CoarseSession, RefineOutput, SessionInputs
from toolsight.registry import BackendUnavailableError, Registry, lazy_factory


class CoarseBackendUnavailableError(BackendUnavailableError, ValueError):
    """A registered coarse backend cannot be created (missing extra or model files); also a
    ValueError, the type these errors had before the shared registry."""


def _create_classical(**kwargs: Any) -> CoarseBackend:
    from toolsight.pose.backends.classical import ClassicalBackend

    return ClassicalBackend(**kwargs)


_REGISTRY: Registry[CoarseBackend] = Registry(
    "coarse pose backend",
    {
        "classical": _create_classical,
        "foundationpose": lazy_factory(
            "toolsight.pose.backends.foundationpose",
            "FoundationPoseBackend",
            "The 'foundationpose' coarse backend needs onnxruntime (`pip install "
            "toolsight[onnx]`) and the refiner / scorer ONNX files.",
            CoarseBackendUnavailableError,
        ),
    },
)


def available_coarse_backends() -> list[str]:
    """Names accepted by `create_coarse_backend`."""
    return _REGISTRY.names()


def check_coarse_backend(name: str) -> None:
    """Raise ValueError (listing the available backends) unless `name` is a coarse backend."""
    _REGISTRY.check(name)


def create_coarse_backend(name: str = "classical", **kwargs: Any) -> CoarseBackend:
    """Create a coarse-pose backend by name.

    Args:
        name: "classical" (training-free silhouette / depth alignment, no weights) or
            "foundationpose" (ONNX refiner + scorer, `toolsight.pose.backends.foundationpose`).
        **kwargs: backend options: `config=ClassicalBackendConfig(...)` for "classical";
            `models_dir=...` (and the other `FoundationPoseBackend` arguments) for
            "foundationpose".

    Raises:
        ValueError: unknown name (the message lists the available ones).
        CoarseBackendUnavailableError (a ValueError): a backend whose optional dependency is
            missing.
    """
    return _REGISTRY.create(name, **kwargs)


__all__ = [
    "CoarseBackend",
    "CoarseBackendUnavailableError",
    "CoarseSession",
    "RefineOutput",
    "SessionInputs",
    "available_coarse_backends",
    "check_coarse_backend",
    "create_coarse_backend",
]
