"""Fixtures shared by the test modules (a module may define its own to override one)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from toolsight.render import create_renderer
from toolsight.render.base import Renderer


@pytest.fixture(scope="module")
def renderer() -> Iterator[Renderer]:
    """One offscreen EGL renderer per test module."""
    r = create_renderer("egl")
    yield r
    r.release()
