"""toolsight.versions: library versions from package metadata, the GL renderer string."""

from __future__ import annotations

import importlib.metadata
import platform
import sys

import pytest

import toolsight
from toolsight import versions
from toolsight.render.base import Renderer


def test_library_versions_from_metadata() -> None:
    v = versions.library_versions()
    assert list(v) == [
        "python",
        "numpy",
        "scipy",
        "opencv",
        "onnxruntime",
        "moderngl",
        "trimesh",
        "toolsight",
    ]
    assert v["python"] == platform.python_version()
    assert v["numpy"] == importlib.metadata.version("numpy")
    assert v["toolsight"] == toolsight.__version__
    assert v["opencv"] is not None and v["moderngl"] is not None
    v["numpy"] = "changed"  # a fresh dict each call: callers cannot corrupt the cache
    assert versions.library_versions()["numpy"] == importlib.metadata.version("numpy")


def test_library_versions_does_not_import_onnxruntime() -> None:
    if "onnxruntime" in sys.modules:
        pytest.skip("another test imported onnxruntime already")
    versions._library_versions.cache_clear()
    versions.library_versions()
    assert "onnxruntime" not in sys.modules


def test_alternative_wheel_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    def version(dist: str) -> str:
        if dist == "onnxruntime-gpu":
            return "1.19.2"
        raise importlib.metadata.PackageNotFoundError(dist)

    monkeypatch.setattr(importlib.metadata, "version", version)
    assert versions._dist_version("onnxruntime") == "1.19.2 (onnxruntime-gpu)"
    assert versions._dist_version("trimesh") is None


def test_gl_renderer_of_a_renderer_and_standalone(renderer: Renderer) -> None:
    info = renderer.gl_info  # type: ignore[attr-defined]
    s = versions.gl_renderer(renderer)
    assert s == f"{info['GL_RENDERER']}; OpenGL {info['GL_VERSION']}; vendor {info['GL_VENDOR']}"
    assert versions.gl_renderer() == s  # same EGL device 0 without a renderer
    assert versions.gl_renderer(object()) == s  # a renderer without gl_info: the probe


def test_gl_renderer_is_cached_and_never_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    import moderngl

    calls = []

    def broken(**kwargs: object) -> None:
        calls.append(kwargs)
        raise Exception("libEGL.so.1: cannot open shared object file\n(details)")

    monkeypatch.setattr(versions, "_probed", {})
    monkeypatch.setattr(moderngl, "create_standalone_context", broken)
    s = versions.gl_renderer(device_index=3)
    assert s.startswith("unavailable: ") and "libEGL" in s and "\n" not in s
    assert versions.gl_renderer(device_index=3) == s and len(calls) == 1  # cached
    assert calls[0]["backend"] == "egl" and calls[0]["device_index"] == 3

    monkeypatch.setattr(versions, "_probed", {})
    monkeypatch.setitem(sys.modules, "moderngl", None)  # not installed
    assert versions.gl_renderer().startswith("unavailable: moderngl is not installed")
