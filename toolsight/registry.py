"""Backends chosen by name (docs/architecture.md code rule 6), written once for the renderer,
proposal, descriptor and coarse-pose registries.

A `Registry` maps a name to a factory(**kwargs); factories import their heavy dependency
lazily (`lazy_factory`) and fail with a `BackendUnavailableError` subclass whose text says
what to install. An unknown name is a `ValueError` naming the known ones.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any, Generic, TypeVar

T = TypeVar("T")
C = TypeVar("C")


class BackendUnavailableError(RuntimeError):
    """A registered backend cannot be created (missing module, extra or model file)."""


class Registry(Generic[T]):
    """Constant name -> factory(**kwargs) -> T table; backends are added in code, not at
    runtime.

    Args:
        kind: what the names name, for messages ("descriptor", "renderer backend", ...).
        factories: name -> factory.
    """

    def __init__(self, kind: str, factories: Mapping[str, Callable[..., T]]) -> None:
        self.kind = kind
        self._factories = dict(factories)

    def names(self) -> list[str]:
        """Registered names, sorted (whether or not their dependencies are installed)."""
        return sorted(self._factories)

    def check(self, name: str) -> None:
        """Raise ValueError, listing the known names, unless `name` is registered."""
        if name not in self._factories:
            raise ValueError(f"unknown {self.kind} {name!r}; available: {self.names()}")

    def create(self, name: str, **kwargs: Any) -> T:
        """The backend `name` made with `kwargs` (see `check` for an unknown name)."""
        self.check(name)
        return self._factories[name](**kwargs)


def lazy_factory(
    module: str, attr: str, hint: str, error: type[BackendUnavailableError]
) -> Callable[..., Any]:
    """factory(**kwargs) -> `module.attr(**kwargs)`, importing `module` on first call; raises
    `error` (with `hint`, what to install) when it cannot be imported or lacks `attr`."""

    def factory(**kwargs: Any) -> Any:
        try:
            mod = importlib.import_module(module)
        except ImportError as e:
            raise error(
                f"backend {attr!r} needs module {module!r}, which could not be imported ({e}). "
                f"{hint}"
            ) from e
        cls = getattr(mod, attr, None)
        if cls is None:
            raise error(f"module {module!r} does not define {attr!r}. {hint}")
        return cls(**kwargs)

    return factory


def config_from_kwargs(kwargs: dict[str, Any], config_type: type[C], what: str) -> C:
    """`kwargs["config"]` (a `config_type`) or a `config_type` made from the other keywords,
    not both; `what` names the backend in the error of an unknown field (ValueError)."""
    config = kwargs.pop("config", None)
    name = config_type.__name__
    if config is not None and kwargs:
        raise ValueError(f"pass config= or {name} fields, not both (got {sorted(kwargs)})")
    if config is None:
        try:
            config = config_type(**kwargs)
        except TypeError as e:
            raise ValueError(f"{what}: {e}") from None
    if not isinstance(config, config_type):
        raise ValueError(f"config must be a {name}, got {type(config).__name__}")
    return config


__all__ = ["BackendUnavailableError", "Registry", "config_from_kwargs", "lazy_factory"]
