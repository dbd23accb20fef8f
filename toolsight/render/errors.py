"""Typed errors of the render package."""

from __future__ import annotations

from toolsight.registry import BackendUnavailableError


class RendererUnavailableError(BackendUnavailableError):
    """No OpenGL context could be created (missing EGL / driver / moderngl); the text says how
    to fix it."""
