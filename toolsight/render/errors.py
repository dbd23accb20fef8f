"""Typed errors of the render package."""

from __future__ import annotations


class RendererUnavailableError(RuntimeError):
    """No OpenGL context could be created (missing EGL / driver / moderngl); the text says how
    to fix it."""
