"""Versions of the libraries that shape the numbers, and the OpenGL renderer that drew them.

Timings and accuracies depend on numpy / OpenCV / onnxruntime / moderngl builds and on the GL
implementation (Mesa llvmpipe on CPU vs NVIDIA EGL): results record both.

`library_versions()` reads package metadata only (it imports none of the optional packages);
`gl_renderer(renderer)` asks the given renderer's context, or else opens a small headless EGL
context once per process and caches the answer; without EGL it returns "unavailable: <why>".
"""

from __future__ import annotations

import functools
import importlib.metadata
import platform
import threading
from collections.abc import Mapping
from typing import Any

#: Distributions that provide each module (alternative wheels that clash), the project's own
#: dependency first; the first one installed is reported.
_DISTRIBUTIONS: dict[str, tuple[str, ...]] = {
    "numpy": ("numpy",),
    "scipy": ("scipy",),
    "opencv": (
        "opencv-python-headless",
        "opencv-python",
        "opencv-contrib-python-headless",
        "opencv-contrib-python",
    ),
    "onnxruntime": ("onnxruntime", "onnxruntime-gpu"),
    "moderngl": ("moderngl",),
    "trimesh": ("trimesh",),
}
#: `ctx.info` keys `gl_info` returns.
GL_KEYS = ("GL_VENDOR", "GL_RENDERER", "GL_VERSION")
UNAVAILABLE = "unavailable"


def _dist_version(name: str) -> str | None:
    dists = _DISTRIBUTIONS[name]
    for dist in dists:
        try:
            version = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
        return version if dist == dists[0] else f"{version} ({dist})"
    return None


@functools.lru_cache(maxsize=1)
def _library_versions() -> tuple[tuple[str, str | None], ...]:
    from toolsight import __version__

    out: dict[str, str | None] = {"python": platform.python_version()}
    out.update({name: _dist_version(name) for name in _DISTRIBUTIONS})
    if out["opencv"] is None:  # a cv2 built from source / conda: no wheel metadata
        try:
            import cv2

            out["opencv"] = str(cv2.__version__)
        except ImportError:
            pass
    out["toolsight"] = __version__
    return tuple(out.items())


def library_versions() -> dict[str, str | None]:
    """{name: version or None when not installed} of python, numpy, scipy, opencv,
    onnxruntime, moderngl, trimesh and toolsight (a fresh dict; computed once per process).

    An alternative wheel is named after the version: "1.19.2 (onnxruntime-gpu)",
    "4.10.0.84 (opencv-python)" (plain versions: onnxruntime, opencv-python-headless).
    """
    return dict(_library_versions())


def _context_info(ctx: Any) -> dict[str, str]:
    return {k: str(ctx.info[k]) for k in GL_KEYS}


def gl_info_string(info: Mapping[str, Any]) -> str:
    """'<GL_RENDERER>; OpenGL <GL_VERSION>; vendor <GL_VENDOR>' of a `ctx.info`-like dict."""
    return f"{info['GL_RENDERER']}; OpenGL {info['GL_VERSION']}; vendor {info['GL_VENDOR']}"


_probe_lock = threading.Lock()
_probed: dict[int, str] = {}


def _probe(device_index: int) -> str:
    """GL string of a throw-away headless EGL context (same request as `ModernGLRenderer`)."""
    try:
        import moderngl
    except ImportError as err:
        return f"{UNAVAILABLE}: moderngl is not installed ({err})"
    try:
        create: Any = moderngl.create_standalone_context
        ctx = create(backend="egl", require=330, device_index=int(device_index))
    except Exception as err:  # glcontext raises plain Exceptions for missing libraries
        return f"{UNAVAILABLE}: no headless OpenGL 3.3 EGL context ({err})".replace("\n", " ")
    try:
        return gl_info_string(_context_info(ctx))
    except Exception as err:
        return f"{UNAVAILABLE}: could not read the context's info ({err})"
    finally:
        ctx.release()


def gl_renderer(renderer: object | None = None, *, device_index: int = 0) -> str:
    """The GL renderer string, '<GL_RENDERER>; OpenGL <GL_VERSION>; vendor <GL_VENDOR>', e.g.
    'llvmpipe (LLVM 15.0.6, 256 bits); OpenGL 4.5 (Core Profile) Mesa 22.3.6; vendor
    Mesa/X.org', or 'unavailable: <reason>' (never raises).

    Args:
        renderer: a live renderer with a `gl_info` dict (`ModernGLRenderer`): its context is
            asked, nothing is created. Otherwise (None, another backend, a released renderer)
            a small headless EGL context on `device_index` is opened once per process and
            released; the answer is cached.
        device_index: EGL device of that standalone context (as `ModernGLRenderer`'s).
    """
    if renderer is not None:
        try:
            info = getattr(renderer, "gl_info", None)  # raises once the renderer is released
            if isinstance(info, Mapping):
                return gl_info_string(info)
        except Exception:  # released, or a broken context: probe instead
            pass
    key = int(device_index)
    with _probe_lock:
        if key not in _probed:
            _probed[key] = _probe(key)
        return _probed[key]


__all__ = ["GL_KEYS", "UNAVAILABLE", "gl_info_string", "gl_renderer", "library_versions"]
