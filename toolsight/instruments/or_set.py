"""The domain-"or" instrument set: six procedural designs for a second validation domain.

These designs (`OR_NAMES`, obj_ids `OR_FIRST_OBJ_ID` + position, built in `_or_builders`) only
appear in datasets of `SynthConfig(domain="or")`; like the held-out bundled set they must never
be used while tuning a method, only for reporting how figures carry over to another domain.

Look: mostly brushed steel with little albedo contrast between parts (satin and polished
steel, dark grey polymer grips, black nylon / anodised parts), a 1024x1024 atlas of 2x2 tiles
indexed like `PART_NAMES` (placed with the bundled `_Atlas`). `look="model"` is the albedo only:
the registered CAD model written to a dataset's models/. `look="scene"` is what the OR domain
renders: the same geometry and UVs with an approximate environment reflection baked into the
steel and satin tiles (soft bright and dark bands along the brushing direction, like a
reflected lamp and room), so the images show reflections the model does not have.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import trimesh
from PIL import Image

from toolsight.instruments._meshops import copy_mesh
from toolsight.instruments._or_builders import OR_BUILDERS
from toolsight.instruments._shapes import DARK, GRIP, SATIN, STEEL, instrument_from_build
from toolsight.instruments.bundled import _TILE, _Atlas, _smooth_noise
from toolsight.instruments.instrument import Instrument, compute_mesh_hash

#: Domain-"or" designs in obj_id order (obj_id = `OR_FIRST_OBJ_ID` + position).
OR_NAMES: tuple[str, ...] = tuple(OR_BUILDERS)
#: obj_id of the first design (ids 21..26: apart from the bundled 1..12).
OR_FIRST_OBJ_ID = 21
#: Names accepted by `or_instrument(look=...)`.
LOOKS: tuple[str, ...] = ("model", "scene")

#: Base colours of the tiles (RGB uint8): brushed steel, satin steel, grey polymer, black.
OR_TILE_RGB: dict[int, tuple[int, int, int]] = {
    STEEL: (152, 155, 160),
    SATIN: (162, 164, 167),
    GRIP: (70, 72, 76),
    DARK: (40, 40, 43),
}


def or_obj_id(name: str) -> int:
    """obj_id of a domain-"or" design."""
    if name not in OR_NAMES:
        raise ValueError(f"name must be one of {', '.join(OR_NAMES)}; got {name!r}")
    return OR_FIRST_OBJ_ID + OR_NAMES.index(name)


@functools.lru_cache(maxsize=1)
def _luminance(seed: int = 4321) -> np.ndarray:
    """(4, T, T) float32 relative albedo of the tiles: brushed steel (streaks along v), satin
    (fine grain), ribbed polymer, black; lower contrast than the bundled tiles."""
    rng = np.random.default_rng(seed)
    T = _TILE
    grain = rng.standard_normal((4, T, T), dtype=np.float32)
    yy = np.arange(T, dtype=np.float32)[:, None]
    lum = np.empty((4, T, T), dtype=np.float32)
    lum[STEEL] = 1.0 + 0.05 * _smooth_noise(rng, (16, T), T) + 0.015 * grain[STEEL]
    lum[SATIN] = 1.0 + 0.02 * _smooth_noise(rng, (T // 2, T // 2), T) + 0.015 * grain[SATIN]
    ribs = np.broadcast_to(np.sin(2 * np.pi * yy / 5.0), (T, T))
    lum[GRIP] = 1.0 + 0.06 * ribs + 0.03 * _smooth_noise(rng, (8, 8), T) + 0.03 * grain[GRIP]
    lum[DARK] = 1.0 + 0.04 * _smooth_noise(rng, (24, T), T) + 0.03 * grain[DARK]
    lum.setflags(write=False)
    return lum


@functools.lru_cache(maxsize=1)
def _reflection(seed: int = 8765) -> np.ndarray:
    """(2, T, T) float32 gain of the baked environment reflection on the steel and satin
    tiles: bands across u (the cross-section perimeter), constant along v (the path), gently
    wandering, in about [0.6, 1.45] (satin: softer)."""
    rng = np.random.default_rng(seed)
    T = _TILE
    x = np.arange(T, dtype=np.float32)[None, :] + 5.0 * _smooth_noise(rng, (4, 4), T)
    out = np.empty((2, T, T), dtype=np.float32)
    for k, (sharp, lo, hi) in enumerate(((2.6, 0.6, 1.45), (1.2, 0.8, 1.2))):
        s = np.zeros((T, T), np.float32)
        for period, amp in ((44.0, 0.6), (19.0, 0.35), (83.0, 0.3)):
            s += amp * np.sin(2 * np.pi * x / period + rng.uniform(0.0, 2 * np.pi))
        out[k] = lo + (hi - lo) * (0.5 + 0.5 * np.tanh(sharp * s))
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=2)
def _texture(look: str) -> Image.Image:
    """The 1024x1024 RGB atlas of one look (see the module docstring)."""
    T = _TILE
    lum = _luminance()
    out = np.empty((2 * T, 2 * T, 3), dtype=np.uint8)
    for k in range(4):
        tile = lum[k][..., None] * np.asarray(OR_TILE_RGB[k], dtype=np.float32)
        if look == "scene" and k in (STEEL, SATIN):
            tile = tile * _reflection()[0 if k == STEEL else 1][..., None]
        r, c = k // 2, k % 2
        out[r * T : (r + 1) * T, c * T : (c + 1) * T] = np.clip(tile + 0.5, 0, 255).astype(np.uint8)
    return Image.fromarray(out, mode="RGB")


@functools.lru_cache(maxsize=16)
def _build(name: str, decimate_faces: int | None) -> Instrument:
    index = OR_NAMES.index(name)
    return instrument_from_build(
        OR_BUILDERS[name](_Atlas(np.random.default_rng(3000 + index))),
        _texture("model"),
        obj_id=OR_FIRST_OBJ_ID + index,
        name=name,
        source=f"or:{name}",
        decimate_faces=decimate_faces,
    )


def _with_image(mesh: trimesh.Trimesh, image: Image.Image) -> trimesh.Trimesh:
    out = copy_mesh(mesh)
    visual = out.visual
    assert isinstance(visual, trimesh.visual.TextureVisuals)
    material = trimesh.visual.material.SimpleMaterial(image=image)
    out.visual = trimesh.visual.TextureVisuals(uv=np.array(visual.uv), material=material)
    return out


def or_instrument(
    name: str, *, look: str = "model", decimate_faces: int | None = 5000
) -> Instrument:
    """One domain-"or" design (a fresh copy; built once per argument set and cached).

    name: one of `OR_NAMES`; look: "model" (albedo texture: the registered model) or "scene"
    (the same mesh with the baked reflection, for rendering the domain's images).
    """
    if name not in OR_NAMES:
        raise ValueError(f"name must be one of {', '.join(OR_NAMES)}; got {name!r}")
    if look not in LOOKS:
        raise ValueError(f"look must be one of {', '.join(LOOKS)}; got {look!r}")
    inst = _build(name, None if decimate_faces is None else int(decimate_faces))
    image = _texture(look)
    mesh = _with_image(inst.mesh, image)
    render = _with_image(inst.render_mesh, image)
    return replace(
        inst,
        mesh=mesh,
        render_mesh=render,
        source=inst.source if look == "model" else f"{inst.source}?look={look}",
        mesh_hash=inst.mesh_hash if look == "model" else compute_mesh_hash(mesh, render),
        face_parts=None if inst.face_parts is None else inst.face_parts.copy(),
        render_face_parts=None if inst.render_face_parts is None else inst.render_face_parts.copy(),
    )


def or_instruments(*, look: str = "model", decimate_faces: int | None = 5000) -> list[Instrument]:
    """All domain-"or" designs in obj_id order."""
    return [or_instrument(n, look=look, decimate_faces=decimate_faces) for n in OR_NAMES]


__all__ = [
    "LOOKS",
    "OR_FIRST_OBJ_ID",
    "OR_NAMES",
    "OR_TILE_RGB",
    "or_instrument",
    "or_instruments",
    "or_obj_id",
]
