"""Renderer interface: one API for CPU (Mesa llvmpipe EGL) and GPU (NVIDIA EGL) contexts."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import trimesh

from toolsight.geometry.camera import Camera
from toolsight.render.material import Material


@dataclass(frozen=True)
class Light:
    """Lighting for colour renders (camera-frame directional light + ambient, Blinn-Phong).

    Attributes:
        direction_cam: (3,) direction the light travels, OpenCV camera frame.
        ambient, diffuse: scalar intensities.
        specular: strength of the highlight; shininess: Blinn-Phong exponent.
    """

    direction_cam: tuple[float, float, float] = (0.3, 0.5, 1.0)
    ambient: float = 0.45
    diffuse: float = 0.65
    specular: float = 0.25
    shininess: float = 32.0


@dataclass(frozen=True)
class RenderItem:
    """One mesh instance in a scene: registered mesh key, pose, and its instance id (>= 1)."""

    mesh_key: str
    T_cam_from_obj: np.ndarray
    instance_id: int = 1


@dataclass
class RenderOutput:
    """Render passes, all (H, W) image-aligned, OpenCV pixel convention.

    rgb: (H, W, 3) uint8 or None; depth: (H, W) float32 camera z in mm, 0 = background;
    mask: (H, W) bool, any object; instance: (H, W) int32, 0 = background else RenderItem id;
    normals: (H, W, 3) float32 unit normals in the OpenCV camera frame or None.
    """

    depth: np.ndarray
    mask: np.ndarray
    instance: np.ndarray
    rgb: np.ndarray | None = None
    normals: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)


class Renderer(Protocol):
    """Offscreen renderer. Meshes (mm, trimesh with texture or vertex colours) are uploaded once
    under a key, then rendered any number of times with any intrinsics and image size.
    `toolsight.render.moderngl_renderer.ModernGLRenderer` documents each method."""

    def add_mesh(
        self, key: str, mesh: trimesh.Trimesh, material: Material | None = None
    ) -> None: ...

    def has_mesh(self, key: str) -> bool: ...

    def remove_mesh(self, key: str) -> None: ...

    def render(
        self,
        items: Sequence[RenderItem],
        camera: Camera,
        *,
        rgb: bool = True,
        normals: bool = False,
        light: Light | None = None,
        background: tuple[int, int, int] = (0, 0, 0),
    ) -> RenderOutput: ...

    def render_many(
        self,
        items_per_render: Sequence[Sequence[RenderItem]],
        cameras: Camera | Sequence[Camera],
        *,
        rgb: bool = True,
        normals: bool = False,
        light: Light | None = None,
        background: tuple[int, int, int] = (0, 0, 0),
    ) -> list[RenderOutput]: ...

    def release(self) -> None: ...
