"""Offscreen rendering behind one interface, backends chosen by name (`create_renderer`).

The moderngl/EGL backend is imported lazily, so importing this package needs no GL stack.
"""

from __future__ import annotations

from typing import Any

from toolsight.registry import Registry
from toolsight.render.base import Light, Renderer, RenderItem, RenderOutput
from toolsight.render.errors import RendererUnavailableError
from toolsight.render.material import MATTE, STEEL, Material

__all__ = [
    "MATTE",
    "STEEL",
    "Light",
    "Material",
    "RenderItem",
    "RenderOutput",
    "Renderer",
    "RendererUnavailableError",
    "available_backends",
    "create_renderer",
]


def _create_egl(**kwargs: Any) -> Renderer:
    try:
        import moderngl  # noqa: F401
    except ImportError as err:
        raise RendererUnavailableError(
            "the 'egl' renderer needs moderngl: `pip install moderngl` (and on Debian/Ubuntu "
            "`apt-get install libegl1 libgl1-mesa-dri libegl-mesa0 libgbm1`)"
        ) from err
    from toolsight.render.moderngl_renderer import ModernGLRenderer

    return ModernGLRenderer(**kwargs)


_REGISTRY: Registry[Renderer] = Registry("renderer backend", {"egl": _create_egl})


def available_backends() -> list[str]:
    """Names accepted by `create_renderer`."""
    return _REGISTRY.names()


def create_renderer(backend: str = "egl", **kwargs: Any) -> Renderer:
    """Create a renderer by backend name.

    Args:
        backend: "egl" (moderngl, headless EGL: Mesa llvmpipe on CPU, NVIDIA EGL on GPU nodes).
        **kwargs: backend options, for "egl" see `ModernGLRenderer` (near, far in mm,
            device_index, max_cached_sizes, max_batch_pixels, default_color).

    Raises:
        ValueError: unknown backend name (the message lists the known ones).
        RendererUnavailableError (a RuntimeError): the backend's libraries or EGL are missing;
            the message names the packages to install.
    """
    return _REGISTRY.create(backend, **kwargs)
