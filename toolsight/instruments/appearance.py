"""Whether an instrument model carries an appearance to compare with images.

A vendor's CAD file is often plain geometry (STL, or a PLY/OBJ with one colour): its renders are
shading only, and comparing their grey levels with a photo says little about the pose. The
verification (`toolsight.pose.verify`) uses the appearance figure only for textured models.
"""

from __future__ import annotations

import numpy as np
import trimesh

#: std of the surface albedo's luminance (0..1) below which a model counts as untextured: plain
#: colour CAD files have ~0; painted grips, markings and dark/bright parts give > 0.05.
UNTEXTURED_MAX_STD = 0.02

_cache: dict[str, float] = {}


def albedo_luminance_std(mesh: trimesh.Trimesh) -> float:
    """Std of the luminance (0..1) of the mesh's surface colour, sampled where its vertices map
    (texture at the UVs, or vertex colours); 0 for a mesh without colours."""
    v = mesh.visual
    if isinstance(v, trimesh.visual.TextureVisuals) and v.uv is not None:
        image = getattr(getattr(v, "material", None), "image", None)
        if image is None:
            return 0.0
        img = np.asarray(image.convert("L"), dtype=np.float64) / 255.0
        h, w = img.shape
        uv = np.asarray(v.uv, dtype=np.float64)
        x = np.clip(np.mod(uv[:, 0], 1.0) * (w - 1), 0, w - 1).astype(np.intp)
        y = np.clip((1.0 - np.mod(uv[:, 1], 1.0)) * (h - 1), 0, h - 1).astype(np.intp)
        return float(img[y, x].std())
    if isinstance(v, trimesh.visual.ColorVisuals) and v.kind == "vertex":
        rgb = np.asarray(v.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        return float((rgb @ np.array([0.299, 0.587, 0.114])).std())
    return 0.0


def is_textured(mesh: trimesh.Trimesh, key: str | None = None) -> bool:
    """Whether the mesh's albedo varies (std above `UNTEXTURED_MAX_STD`); cached under `key`
    (e.g. the instrument's mesh hash) when given."""
    if key is not None and key in _cache:
        return _cache[key] > UNTEXTURED_MAX_STD
    s = albedo_luminance_std(mesh)
    if key is not None:
        _cache[key] = s
    return s > UNTEXTURED_MAX_STD


__all__ = ["UNTEXTURED_MAX_STD", "albedo_luminance_std", "is_textured"]
