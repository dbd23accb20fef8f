"""Domain "or" of the synthetic benchmark: a second validation domain, never used for tuning.

`SynthConfig(domain="or")` renders the same rig, sensor pipeline and ground truth as the
standard domain (`toolsight.data.synth`) with another look and other shapes:

- instruments: the six `toolsight.instruments.or_set` designs (obj_ids 21..26): a boxy power
  driver, opened scissors and reduction clamp crossing at a pivot, an open-ended wrench, a
  Hohmann retractor, a bone mallet. The models/ folder holds their albedo ("model" look); the
  images show the "scene" look with a baked environment reflection on the steel.
- materials and light: specular brushed steel with little albedo contrast, one strong OR lamp
  from above (elevation 65-89 degrees) with weak ambient, a darker room, dark frames.
- scenes: a non-woven blue / green drape with deep folds, alone or under a steel instrument tray
  or a patterned towel; clutter (laparotomy sponges, coiled tubing, a steel basin, the designs
  that are not registered); lying objects are put down on a 2 mm height field of everything
  already lying (`_HeightField`), often on top of each other (`OrDomain.stack_prob`), resting
  in the tilt that puts their centroid lowest, so contact and occlusion are common.
- depth: more missing depth on metal (`OrDomain.depth_noise`, clustered blobs and multipath
  bias from `depth_effects`), and specular highlights on metal mostly lose their depth.

Lying objects stay where they were put down (frame motion moves held instruments and hands
only), so there are no tracking sequences in this domain. Report figures on it; never tune
detection or pose constants on it, whatever the seed.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import trimesh
from PIL import Image

from toolsight.data.synth import scene as sc
from toolsight.data.synth.config import OR_BACKGROUNDS, OrDomain
from toolsight.data.synth.recording import (
    _T,
    IDS_PER_INSTRUMENT,
    Body,
    InstrumentAsset,
    Recording,
    Track,
    _Builder,
    _crop_texture,
    carry_glove,
    drift_held,
    move_free_gloves,
    resolve_names,
    rng_stream,
)
from toolsight.geometry.se3 import rotation_exp, transform_points
from toolsight.instruments._shapes import sweep
from toolsight.instruments.instrument import PART_NAMES, Instrument, sample_surface
from toolsight.instruments.or_set import OR_FIRST_OBJ_ID, OR_NAMES, or_instrument
from toolsight.render.base import Light, Renderer
from toolsight.render.material import Material

if TYPE_CHECKING:
    from toolsight.data.synth.config import SynthConfig

#: First element of the spawn key of the domain's scene stream (the standard streams are 0-4).
STREAM_OR_SCENE = 5

#: Non-woven drape colours (RGB uint8): light blue, navy, sage, dark green.
OR_DRAPE_COLORS: tuple[tuple[int, int, int], ...] = (
    (88, 140, 190),
    (30, 52, 96),
    (100, 138, 110),
    (34, 86, 66),
)
#: Towel styles: (base, pattern) RGB uint8 and pattern ("stripes" or "check").
OR_TOWEL_STYLES: tuple[tuple[tuple[int, int, int], tuple[int, int, int], str], ...] = (
    ((234, 234, 228), (62, 102, 172), "stripes"),
    ((82, 130, 178), (228, 230, 232), "check"),
    ((92, 142, 112), (226, 230, 224), "stripes"),
)

# Blinn-Phong overrides: polished and satin steel, grey polymer, black nylon, tray, cloth.
M_OR_STEEL = Material(specular=1.3, shininess=90.0)
M_OR_SATIN = Material(specular=0.55, shininess=28.0)
M_OR_GRIP = Material(specular=0.25, shininess=20.0)
M_OR_DARK = Material(specular=0.35, shininess=36.0)
M_OR_TRAY = Material(specular=1.0, shininess=60.0)
M_OR_CLOTH = Material(specular=0.03, shininess=4.0)
M_OR_TUBE = Material(specular=0.45, shininess=40.0)
#: Material of each instrument part kind (`PART_NAMES`).
OR_PART_MATERIALS: dict[str, Material] = {
    "steel": M_OR_STEEL,
    "satin": M_OR_SATIN,
    "grip": M_OR_GRIP,
    "dark": M_OR_DARK,
}
_METAL_KINDS = ("steel", "satin")
_STEEL_RGB = (176, 179, 184)


# --- instruments ---------------------------------------------------------------------------------


def select_instruments(
    spec: Sequence[str | int] | None,
) -> tuple[list[Instrument], list[Instrument], list[Callable[[], Instrument]]]:
    """The domain's instruments from `SynthConfig.instruments`: (registered models, look
    "model", in obj_id order; the same in look "scene", for rendering; factories of the scene
    looks of the other designs, the unregistered distractors).

    spec: design names of `OR_NAMES`, their obj_ids (21..26) or "all"; None = all designs.
    """
    expanded: list[str | int] = []
    for s in spec if spec is not None else OR_NAMES:
        if isinstance(s, str) and s == "all":
            expanded.extend(OR_NAMES)
        else:
            expanded.append(s)
    last_id = OR_FIRST_OBJ_ID + len(OR_NAMES) - 1
    names = resolve_names(
        expanded,
        OR_NAMES,
        OR_FIRST_OBJ_ID,
        "domain 'or' design names or obj_ids",
        f" for domain 'or'; its designs are {list(OR_NAMES)} "
        f"(obj_ids {OR_FIRST_OBJ_ID}..{last_id}) or 'all'",
    )
    models = [or_instrument(n, look="model") for n in names]
    scene = [or_instrument(n, look="scene") for n in names]
    others: list[Callable[[], Instrument]] = [_scene_factory(n) for n in OR_NAMES if n not in names]
    return models, scene, others


def _scene_factory(name: str) -> Callable[[], Instrument]:
    def build() -> Instrument:
        return or_instrument(name, look="scene")

    return build


class OrInstrumentAsset(InstrumentAsset):
    """An instrument for the renderer, split into its four part kinds ("steel", "satin",
    "grip", "dark", empty ones dropped) with the domain's materials (`OR_PART_MATERIALS`)."""

    @property
    def parts(self) -> list[tuple[str, str]]:
        if self._parts is None:
            self._parts = []
            inst = self.inst
            mesh = inst.render_mesh
            labels = inst.render_face_parts
            if labels is None:
                labels = np.zeros(len(mesh.faces), np.uint8)  # unlabelled: all steel
            for k, kind in enumerate(PART_NAMES):
                idx = np.flatnonzero(labels == k)
                if idx.size == 0:
                    continue
                if idx.size == len(labels):
                    sub = mesh
                else:
                    part = mesh.submesh([idx], append=True, repair=False)
                    assert isinstance(part, trimesh.Trimesh)
                    sub = _crop_texture(part)
                key = f"{self._prefix}/{inst.obj_id}/{kind}"
                self._renderer.add_mesh(key, sub, material=OR_PART_MATERIALS[kind])
                self._parts.append((key, kind))
        return self._parts


def upload_instrument(
    renderer: Renderer, inst: Instrument | Callable[[], Instrument], prefix: str
) -> OrInstrumentAsset:
    """`inst` (or a factory) for `renderer`: parts uploaded as `prefix/obj_id/kind` on first use."""
    return OrInstrumentAsset(renderer, inst, prefix, hard=False)


# --- support surfaces and the height field -------------------------------------------------------


@dataclass(frozen=True, eq=False)
class OrSupport(sc.DrapeSurface):
    """The drape, optionally with a layer on it over a rectangle: a tray (its floor at the
    absolute height `layer_z_mm`) or a towel (`layer_z_mm` thick, following the drape).

    Attributes:
        layer: "none", "tray" or "towel".
        layer_center: (x, y) centre of the layer's rectangle, mm.
        layer_yaw_rad: its rotation about z.
        layer_half_mm: (x, y) half sizes of the rectangle in its own frame, mm.
        layer_z_mm: tray floor height / towel thickness, mm.
    """

    layer: str = "none"
    layer_center: tuple[float, float] = (0.0, 0.0)
    layer_yaw_rad: float = 0.0
    layer_half_mm: tuple[float, float] = (0.0, 0.0)
    layer_z_mm: float = 0.0

    def inside(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: table points (N, 2) mm within the layer's rectangle."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2) - np.asarray(self.layer_center)
        c, s = np.cos(self.layer_yaw_rad), np.sin(self.layer_yaw_rad)
        u = c * p[:, 0] + s * p[:, 1]
        v = -s * p[:, 0] + c * p[:, 1]
        hx, hy = self.layer_half_mm
        return (np.abs(u) <= hx) & (np.abs(v) <= hy)

    def height(self, xy: np.ndarray) -> np.ndarray:
        z = super().height(xy)
        if self.layer == "none":
            return z
        inside = self.inside(xy)
        if self.layer == "tray":
            return np.where(inside, self.layer_z_mm, z)
        return np.where(inside, z + self.layer_z_mm, z)


class _HeightField:
    """Top of everything lying on the table: the support surface, raised by the surface
    points of each object put down (one grid cell around each point), on a `cell_mm` grid."""

    def __init__(
        self,
        surface: sc.DrapeSurface,
        half_mm: tuple[float, float] = (760.0, 520.0),
        cell_mm: float = 2.0,
    ) -> None:
        self.cell = float(cell_mm)
        self.origin = (-half_mm[0], -half_mm[1])
        self.nx = int(round(2 * half_mm[0] / cell_mm)) + 1
        self.ny = int(round(2 * half_mm[1] / cell_mm)) + 1
        gx, gy = np.meshgrid(
            self.origin[0] + self.cell * np.arange(self.nx),
            self.origin[1] + self.cell * np.arange(self.ny),
        )
        z = surface.height(np.stack([gx.ravel(), gy.ravel()], 1))
        self.z = z.reshape(self.ny, self.nx).astype(np.float32)

    def _cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix = np.clip(np.rint((xy[:, 0] - self.origin[0]) / self.cell), 0, self.nx - 1)
        iy = np.clip(np.rint((xy[:, 1] - self.origin[1]) / self.cell), 0, self.ny - 1)
        return iy.astype(np.int64), ix.astype(np.int64)

    def at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) heights (mm) at table points (N, 2)."""
        return self.z[self._cells(xy)]

    def add(self, points: np.ndarray) -> None:
        """Raise the field to world points (N, 3) mm (and their neighbouring cells)."""
        layer = np.full((self.ny, self.nx), -1e9, np.float32)
        np.maximum.at(layer, self._cells(points[:, :2]), points[:, 2].astype(np.float32))
        np.maximum(self.z, cv2.dilate(layer, np.ones((3, 3), np.uint8)), out=self.z)


def dense_points(mesh: trimesh.Trimesh) -> np.ndarray:
    """(N, 3) surface samples of `mesh` (about one per 4 mm^2, 1500..20000), fixed seed."""
    n = int(np.clip(float(mesh.area) / 4.0, 1500, 20000))
    return sample_surface(mesh, n, np.random.default_rng(0))[0]


# --- scene meshes --------------------------------------------------------------------------------


def nonwoven_texture(
    rng: np.random.Generator, rgb: tuple[int, int, int], width: int, height: int
) -> np.ndarray:
    """Non-woven drape texture (H, W, 3) uint8: fibrous streaks, mottling, an embossed dot
    grid and a few fluid stains."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    fibre = cv2.GaussianBlur(rng.standard_normal((height, width), dtype=np.float32), (0, 0), 0.8)
    streak = cv2.GaussianBlur(
        rng.standard_normal((height, width), dtype=np.float32), (0, 0), sigmaX=4.0, sigmaY=0.7
    )
    g = rng.standard_normal((height // 20 + 2, width // 20 + 2)).astype(np.float32)
    mottle = cv2.resize(g, (width, height), interpolation=cv2.INTER_CUBIC)
    emboss = np.cos(2 * np.pi * xx / 5.0) * np.cos(2 * np.pi * yy / 5.0)
    shade = 1.0 + 0.05 * fibre + 0.12 * streak + 0.06 * mottle + 0.03 * emboss
    img = np.asarray(rgb, np.float32)[None, None, :] * shade[..., None]
    for _ in range(int(rng.integers(0, 4))):
        cx, cy = rng.uniform(0.2, 0.8) * width, rng.uniform(0.2, 0.8) * height
        r = rng.uniform(5.0, 22.0)
        blob = np.exp(-(((xx - cx) ** 2 + ((yy - cy) * rng.uniform(0.5, 1.8)) ** 2) / (2 * r * r)))
        blob = np.clip(blob * 1.8 - 0.4 + 0.3 * fibre, 0.0, 1.0)[..., None]
        img = img * (1 - 0.75 * blob) + np.array([92.0, 30.0, 30.0], np.float32) * 0.75 * blob
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def towel_texture(
    rng: np.random.Generator, width: int, height: int, px_per_mm: float
) -> np.ndarray:
    """Patterned cotton towel (H, W, 3) uint8: stripes or checks over a waffle weave."""
    base, pattern, kind = OR_TOWEL_STYLES[int(rng.integers(len(OR_TOWEL_STYLES)))]
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    period = rng.uniform(45.0, 80.0) * px_per_mm
    band = rng.uniform(6.0, 14.0) * px_per_mm
    mark = (xx % period) < band
    if kind == "check":
        mark = mark | ((yy % period) < band)
    img = np.where(mark[..., None], np.asarray(pattern, np.float32), np.asarray(base, np.float32))
    waffle = np.sin(2 * np.pi * xx / 3.0) * np.sin(2 * np.pi * yy / 3.0)
    fibre = cv2.GaussianBlur(rng.standard_normal((height, width), dtype=np.float32), (0, 0), 0.7)
    img = img * (1.0 + 0.06 * waffle + 0.05 * fibre)[..., None]
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def towel_mesh(surface: OrSupport, texture: np.ndarray, step_mm: float = 10.0) -> trimesh.Trimesh:
    """The towel of `surface` (layer "towel"): a textured sheet over its rectangle following the
    drape, `layer_z_mm` above it."""
    hx, hy = surface.layer_half_mm
    u = np.linspace(-hx, hx, int(np.ceil(2 * hx / step_mm)) + 1)
    v = np.linspace(-hy, hy, int(np.ceil(2 * hy / step_mm)) + 1)
    uu, vv = np.meshgrid(u, v)
    c, s = np.cos(surface.layer_yaw_rad), np.sin(surface.layer_yaw_rad)
    x = surface.layer_center[0] + c * uu - s * vv
    y = surface.layer_center[1] + s * uu + c * vv
    xy = np.stack([x.ravel(), y.ravel()], 1)
    z = sc.DrapeSurface.height(surface, xy) + surface.layer_z_mm
    uv = np.stack([((uu + hx) / (2 * hx)).ravel(), ((vv + hy) / (2 * hy)).ravel()], 1)
    verts = np.concatenate([xy, z[:, None]], 1)
    return sc._textured(verts, sc._grid_faces(len(u), len(v)), uv, texture)


def _rounded_rect(hx: float, hy: float, r: float, n: int = 8) -> np.ndarray:
    """(N, 2) counter-clockwise loop of a rectangle with rounded corners (radius r), mm."""
    out = []
    for (cx, cy), a0 in (
        ((hx - r, -hy + r), -90.0),
        ((hx - r, hy - r), 0.0),
        ((-hx + r, hy - r), 90.0),
        ((-hx + r, -hy + r), 180.0),
    ):
        a = np.radians(np.linspace(a0, a0 + 90.0, n))
        out.append(np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1))
    return np.concatenate(out)


def _prism(loop: np.ndarray, z0: float, z1: float) -> trimesh.Trimesh:
    """Closed prism over a convex counter-clockwise loop (N, 2) from z0 to z1 (fans + sides)."""
    n = len(loop)
    c = loop.mean(axis=0)
    top = np.concatenate([[c], loop])
    verts = np.concatenate([np.c_[top, np.full(n + 1, z1)], np.c_[top, np.full(n + 1, z0)]])
    k = np.arange(n)
    fan = np.stack([np.zeros(n, np.int64), 1 + k, 1 + (k + 1) % n], 1)
    b = n + 1
    sides = np.concatenate(
        [
            np.stack([b + 1 + k, b + 1 + (k + 1) % n, 1 + (k + 1) % n], 1),
            np.stack([b + 1 + k, 1 + (k + 1) % n, 1 + k], 1),
        ]
    )
    faces = np.concatenate([fan, fan[:, ::-1] + b, sides])
    return trimesh.Trimesh(vertices=verts, faces=faces, process=False)


def _part_mesh(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def tray_mesh(rng: np.random.Generator) -> tuple[trimesh.Trimesh, tuple[float, float], float]:
    """Steel instrument tray standing on z = 0: (mesh, (x, y) inner half size mm, floor top
    height mm). A 1.2 mm floor, 1.6 mm walls and a rolled rim."""
    hx, hy = rng.uniform(200.0, 245.0), rng.uniform(135.0, 165.0)
    depth = rng.uniform(24.0, 40.0)
    loop = _rounded_rect(hx, hy, 22.0)
    floor = _prism(loop, 0.0, 1.2)
    wall_path = np.c_[loop, np.full(len(loop), depth / 2.0)]
    wall = sweep(wall_path, (0.8, depth / 2.0), material=0, segments=8, closed=True, power=8.0)
    rim = sweep(np.c_[loop, np.full(len(loop), depth)], 2.2, material=0, segments=10, closed=True)
    mesh = sc._concat(
        [floor, _part_mesh(wall.vertices, wall.faces), _part_mesh(rim.vertices, rim.faces)]
    )
    return sc._paint(mesh, _STEEL_RGB, rng, jitter=4.0), (hx - 1.0, hy - 1.0), 1.2


def lap_sponge_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """Laparotomy sponge: a crumpled cloth pad resting on z = 0, white with a blue radiopaque
    stripe (textured)."""
    ext = [rng.uniform(100.0, 170.0), rng.uniform(90.0, 160.0), rng.uniform(4.0, 9.0)]
    v, faces = sc.bumpy_pad(rng, ext, 4, (-1.5, 2.5))
    v[:, 2] -= v[:, 2].min()
    w, h = 256, 256
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    fibre = cv2.GaussianBlur(rng.standard_normal((h, w), dtype=np.float32), (0, 0), 0.8)
    weave = np.sin(2 * np.pi * xx / 4.0) * np.sin(2 * np.pi * yy / 4.0)
    img = np.full((h, w, 3), 236.0, np.float32) * (1.0 + 0.05 * weave + 0.05 * fibre)[..., None]
    x0 = rng.uniform(0.15, 0.75) * w
    stripe = (xx > x0) & (xx < x0 + 0.06 * w)
    img[stripe] = np.array([64.0, 104.0, 196.0]) * (1.0 + 0.05 * fibre[stripe])[:, None]
    tex = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    uv = (v[:, :2] - v[:, :2].min(axis=0)) / np.ptp(v[:, :2], axis=0)
    return sc._textured(v, faces, uv, tex)


def tubing_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """Silicone tubing lying on z = 0: a loose planar coil with a straight tail."""
    radius = rng.uniform(3.5, 5.0)
    turns = rng.uniform(1.1, 1.9)
    r0 = rng.uniform(35.0, 60.0)
    pitch = 2.0 * radius + rng.uniform(5.0, 12.0)
    th = np.linspace(0.0, 2 * np.pi * turns, int(90 * turns))
    r = r0 + pitch * th / (2 * np.pi)
    coil = np.stack([r * np.cos(th), r * np.sin(th), np.full_like(th, radius)], 1)
    d = coil[-1] - coil[-2]
    d /= np.linalg.norm(d)
    tail = coil[-1] + np.linspace(0.0, rng.uniform(80.0, 200.0), 12)[1:, None] * d
    part = sweep(np.concatenate([coil, tail]), radius, material=0, segments=12)
    colors = ((214, 222, 222), (104, 142, 196), (226, 214, 170))
    return sc._paint(
        _part_mesh(part.vertices, part.faces), colors[int(rng.integers(len(colors)))], rng, 4.0
    )


def basin_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """Steel gallipot / basin standing on z = 0: a revolved bowl with a rolled rim."""
    rb = rng.uniform(28.0, 40.0)
    rt = rb + rng.uniform(12.0, 22.0)
    h = rng.uniform(30.0, 50.0)
    outline = np.array(
        [
            [0.0, 0.0],
            [rb, 0.0],
            [rt, h],
            [rt + 2.5, h + 1.0],
            [rt + 1.0, h + 2.2],
            [rt - 1.0, h],
            [rb - 1.0, 1.2],
            [0.0, 1.2],
        ]
    )
    mesh = trimesh.creation.revolve(outline, sections=48)
    if mesh.volume < 0:
        mesh.invert()
    return sc._paint(mesh, _STEEL_RGB, rng, jitter=3.0)


def or_room_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """The standard room (`synth_scene.room_mesh`) in darker, greener tones."""
    room = sc.room_mesh(rng)
    visual = room.visual
    image = getattr(getattr(visual, "material", None), "image", None)
    assert isinstance(visual, trimesh.visual.TextureVisuals) and isinstance(image, Image.Image)
    arr = np.asarray(image.convert("RGB"), np.float32) * np.array([0.5, 0.6, 0.57], np.float32)
    material = trimesh.visual.material.SimpleMaterial(
        image=Image.fromarray(np.clip(np.rint(arr), 0, 255).astype(np.uint8))
    )
    room.visual = trimesh.visual.TextureVisuals(uv=np.array(visual.uv), material=material)
    return room


# --- one recording -------------------------------------------------------------------------------

#: Tilt grids (pitch, roll; radians) of `_OrBuilder.settle`: absolute, then offsets around the
#: best tilt so far.
_TILT_STAGES: tuple[tuple[np.ndarray, np.ndarray], ...] = tuple(
    (np.radians(np.arange(-p, p + 1e-6, dp)), np.radians(np.arange(-r, r + 1e-6, dr)))
    for p, dp, r, dr in ((24.0, 4.0, 12.0, 6.0), (3.0, 1.0, 4.5, 1.5), (0.75, 0.25, 0.75, 0.375))
)
_NO_TILT = ((np.zeros(1), np.zeros(1)),)
#: Gap left between an object put down and what it rests on, mm (no z-fighting).
CONTACT_GAP_MM = 0.3


class _OrBuilder(_Builder):
    """Samples one recording of domain "or"; every draw comes from `rng` in a fixed order."""

    def __init__(
        self, rec: int, cfg: SynthConfig, renderer: Renderer, rng: np.random.Generator
    ) -> None:
        super().__init__(rec, cfg, renderer, rng)
        od = cfg.or_domain
        self.od = od
        self.base = replace(
            sc.sample_drape_surface(rng, od.fold_mm), flat_radius_mm=od.flat_radius_mm
        )
        self.support = OrSupport(self.base.waves, self.base.ridges, self.base.flat_radius_mm)
        self.drape = self.support
        self.kind = od.backgrounds[int(rng.integers(len(od.backgrounds)))]
        self.site_half = (float(cfg.site_radius_mm[0]), float(cfg.site_radius_mm[1]))
        self.field: _HeightField | None = None
        self.piles: list[np.ndarray] = []  # (N, 2) world xy of each lying object
        self._dense: dict[int, np.ndarray] = {}

    def dense_of(self, asset: InstrumentAsset) -> np.ndarray:
        key = id(asset)
        if key not in self._dense:
            self._dense[key] = dense_points(asset.inst.render_mesh)
        return self._dense[key]

    # --- static scenery ---

    def scenery(self) -> list[Body]:
        rng, cfg = self.rng, self.cfg
        base_rgb = np.asarray(OR_DRAPE_COLORS[int(rng.integers(len(OR_DRAPE_COLORS)))], float)
        c = np.clip(base_rgb + rng.uniform(-8.0, 8.0, 3), 0, 255).astype(int)
        w = int(cfg.drape_texture_px)
        tex = nonwoven_texture(rng, (int(c[0]), int(c[1]), int(c[2])), w, int(w * 0.7))
        bodies = [
            Body(
                [
                    (
                        self.upload("drape", sc.drape_mesh(self.base, tex), M_OR_CLOTH),
                        self.new_id(),
                        False,
                    )
                ],
                np.eye(4),
            ),
            Body(
                [(self.upload("room", or_room_mesh(rng), M_OR_CLOTH), self.new_id(), False)],
                np.eye(4),
            ),
            Body(
                [(self.upload("base", sc.table_base_mesh(), M_OR_DARK), self.new_id(), False)],
                np.eye(4),
            ),
        ]
        layer_points: np.ndarray | None = None
        centre = rng.uniform(-30.0, 30.0, 2)
        yaw = float(rng.uniform(-0.2, 0.2))
        if self.kind == "tray":
            mesh, (hx, hy), floor = tray_mesh(rng)
            probe = transform_points(
                _T(sc.rotation_z(yaw), centre[0], centre[1], 0.0),
                np.pad(_rounded_rect(hx, hy, 22.0), ((0, 0), (0, 1))),
            )
            z0 = float(np.max(self.base.height(probe[:, :2]))) + 1.5
            T = _T(sc.rotation_z(yaw), centre[0], centre[1], z0)
            self.support = replace(
                self.support,
                layer="tray",
                layer_center=(float(centre[0]), float(centre[1])),
                layer_yaw_rad=yaw,
                layer_half_mm=(hx, hy),
                layer_z_mm=z0 + floor,
            )
            key = self.upload("tray", mesh, M_OR_TRAY)
            bodies.append(Body([(key, self.new_id(), True)], T))
            pts = transform_points(T, dense_points(mesh))
            layer_points = pts[pts[:, 2] > z0 + floor + 2.0]  # walls and rim, not the floor
            self.site_half = (min(self.site_half[0], hx - 45.0), min(self.site_half[1], hy - 35.0))
        elif self.kind == "towel":
            half = (float(rng.uniform(300.0, 380.0)), float(rng.uniform(210.0, 260.0)))
            self.support = replace(
                self.support,
                layer="towel",
                layer_center=(float(centre[0]), float(centre[1])),
                layer_yaw_rad=yaw,
                layer_half_mm=half,
                layer_z_mm=2.5,
            )
            tw = max(int(cfg.drape_texture_px) // 2, 64)
            px_per_mm = tw / (2 * half[0])
            tex = towel_texture(rng, tw, max(int(tw * half[1] / half[0]), 16), px_per_mm)
            key = self.upload("towel", towel_mesh(self.support, tex), M_OR_CLOTH)
            bodies.append(Body([(key, self.new_id(), False)], np.eye(4)))
        self.drape = self.support
        self.field = _HeightField(self.support)
        if layer_points is not None:
            self.field.add(layer_points)
            self.occupy(layer_points)
            self.piles.append(layer_points[::7, :2])
        return bodies

    # --- putting objects down ---

    def settle(
        self,
        dense: np.ndarray,
        R0: np.ndarray,
        xy: np.ndarray,
        axis: np.ndarray,
        stages: tuple[tuple[np.ndarray, np.ndarray], ...] = _TILT_STAGES,
    ) -> np.ndarray:
        """T_world_from_obj of an object (surface samples `dense` (N, 3), object frame) put
        down above `xy` from rotation `R0`: among tilts of R0 (pitch about the horizontal axis
        across `axis`, roll about it; `stages` of grids) the one whose centroid comes to rest
        lowest on the height field (small tilts preferred on a tie)."""
        assert self.field is not None
        a = R0 @ axis
        a[2] = 0.0
        n = float(np.linalg.norm(a))
        a = a / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])
        h = np.cross(np.array([0.0, 0.0, 1.0]), a)
        c = dense.mean(axis=0)
        coarse = dense[:: max(1, len(dense) // 4000)]
        best = (np.inf, 0.0, 0.0)
        for pitches, rolls in stages:  # coarse to fine, around the best so far
            p0, r0 = best[1], best[2]
            for pitch in p0 + pitches:
                Rp = rotation_exp(h * pitch)
                for roll in r0 + rolls:
                    R = Rp @ rotation_exp(a * roll) @ R0
                    P = coarse @ R.T
                    P[:, :2] += xy
                    z = float(np.max(self.field.at(P[:, :2]) - P[:, 2]))
                    cost = z + float(R[2] @ c) + 0.5 * (abs(pitch) + abs(roll))
                    if cost < best[0]:
                        best = (cost, float(pitch), float(roll))
        R = rotation_exp(h * best[1]) @ rotation_exp(a * best[2]) @ R0
        P = dense @ R.T
        P[:, :2] += xy
        z = float(np.max(self.field.at(P[:, :2]) - P[:, 2])) + CONTACT_GAP_MM
        return _T(R, float(xy[0]), float(xy[1]), z)

    def put_down(
        self,
        shape: sc.RestShape,
        dense: np.ndarray,
        rotation: Callable[[float], np.ndarray],
        half_xy: tuple[float, float],
        stack: bool,
    ) -> np.ndarray | None:
        """A resting pose: on top of something already lying (`stack`, when there is
        something), else on a free spot within +-half_xy; None when no free spot is found.
        The object is then part of the height field and occupies its place."""
        rng = self.rng
        T: np.ndarray | None = None
        if stack and self.piles:
            for _ in range(20):
                target = self.piles[int(rng.integers(len(self.piles)))]
                R0 = rotation(rng.uniform(0.0, 2 * np.pi))
                xy = (
                    target[int(rng.integers(len(target)))]
                    - (R0 @ dense[int(rng.integers(len(dense)))])[:2]
                )
                if np.any(np.abs(xy) > np.asarray(half_xy) + 80.0):
                    continue
                T = self.settle(dense, R0, xy, shape.long_axis)
                break
        if T is None:
            for _ in range(30):
                R0 = rotation(rng.uniform(0.0, 2 * np.pi))
                xy = rng.uniform(-np.asarray(half_xy), np.asarray(half_xy))
                flat = self.settle(dense, R0, xy, shape.long_axis, _NO_TILT)
                if not self.is_free(transform_points(flat, shape.points)):
                    continue  # occupied (cheap test before the tilt search)
                cand = self.settle(dense, R0, xy, shape.long_axis)
                if self.is_free(transform_points(cand, shape.points)):
                    T = cand
                    break
        if T is None:
            return None
        assert self.field is not None
        pts = transform_points(T, shape.points)
        self.occupy(pts)
        self.field.add(transform_points(T, dense))
        self.piles.append(pts[:, :2])
        return T

    def instrument_parts(
        self, asset: InstrumentAsset, first_id: int | None
    ) -> list[tuple[str, int, bool]]:
        out = []
        for j, (key, kind) in enumerate(asset.parts):
            iid = self.new_id() if first_id is None else first_id + j
            out.append((key, iid, kind in _METAL_KINDS))
        return out

    # --- content ---

    def clutter(self, others: list[InstrumentAsset]) -> list[Body]:
        """Unregistered objects put down first (instruments may rest on them): the designs
        not registered (each at most once), laparotomy sponges, coiled tubing, a basin."""
        rng, cfg = self.rng, self.cfg
        pool = list(others)
        area = (1.4 * self.site_half[0], 1.4 * self.site_half[1])
        out = []
        lo, hi = cfg.distractors
        for d in range(int(rng.integers(lo, hi + 1))):
            kinds = ["instrument", "sponge", "tubing", "basin"]
            p = [0.4, 0.3, 0.18, 0.12] if pool else [0.0, 0.5, 0.3, 0.2]
            kind = kinds[int(rng.choice(len(kinds), p=p))]
            if kind == "instrument":
                asset = pool.pop(int(rng.integers(len(pool))))
                stack = bool(rng.random() < self.od.stack_prob)
                T = self.put_down(
                    asset.shape, self.dense_of(asset), self.lying(asset.shape), area, stack
                )
                if T is not None:
                    out.append(Body(self.instrument_parts(asset, None), T))
                continue
            if kind == "sponge":
                mesh, mat, metal = lap_sponge_mesh(rng), M_OR_CLOTH, False
            elif kind == "tubing":
                mesh, mat, metal = tubing_mesh(rng), M_OR_TUBE, False
            else:
                mesh, mat, metal = basin_mesh(rng), M_OR_TRAY, True
            T = self.put_down(sc.rest_shape(mesh), dense_points(mesh), sc.rotation_z, area, False)
            if T is not None:
                out.append(Body([(self.upload(f"dis{d}", mesh, mat), self.new_id(), metal)], T))
        return out

    def instruments(self, registered: list[InstrumentAsset]) -> list[Track]:
        """Registered instruments: lying ones are put down first (often on top of what lies
        there already), then the held ones; hands hold some of the held ones."""
        rng, cfg = self.rng, self.cfg
        lo, hi = self.od.instruments_per_frame
        n = min(int(rng.integers(lo, hi + 1)), len(registered))
        chosen = sorted(int(i) for i in rng.choice(len(registered), size=n, replace=False))
        lying = [bool(rng.random() >= self.od.air_prob) for _ in chosen]
        poses: dict[int, np.ndarray] = {}
        for k, ai in enumerate(chosen):
            if lying[k]:
                asset = registered[ai]
                stack = bool(rng.random() < self.od.stack_prob)
                T = self.put_down(
                    asset.shape,
                    self.dense_of(asset),
                    self.lying(asset.shape),
                    self.site_half,
                    stack,
                )
                if T is None:
                    lying[k] = False
                else:
                    poses[k] = T
        for k, ai in enumerate(chosen):
            if not lying[k]:
                poses[k] = self.place_air(registered[ai].shape, self.site_half)
        tracks = []
        for k, ai in enumerate(chosen):
            asset = registered[ai]
            parts = self.instrument_parts(asset, 1 + IDS_PER_INSTRUMENT * k)
            track = Track(asset, Body(parts, poses[k]), lying[k])
            self.instrument_xy.append(transform_points(poses[k], asset.shape.points)[:, :2])
            if not lying[k] and rng.random() < cfg.hold_prob:
                self.attach_glove(track, f"hglove{k}")
            tracks.append(track)
        return tracks

    def light(self) -> tuple[np.ndarray, Light]:
        """The OR lamp: one strong directional light from above, weak ambient."""
        rng, od = self.rng, self.od
        el = np.radians(rng.uniform(*od.lamp_elevation_deg))
        az = rng.uniform(0.0, 2 * np.pi)
        d_world = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        amb, dif = rng.uniform(*od.lamp_ambient), rng.uniform(*od.lamp_diffuse)
        return d_world, Light(ambient=amb, diffuse=dif, specular=0.3, shininess=40.0)


def build_recording(
    rec: int,
    cfg: SynthConfig,
    renderer: Renderer,
    registered: list[InstrumentAsset],
    others: list[InstrumentAsset],
) -> Recording:
    """Sample recording `rec` of domain "or" from its own random stream and upload its meshes
    (keys `rec{rec}/...`, listed in `keys`); see `synth_recording.build_recording`."""
    b = _OrBuilder(rec, cfg, renderer, rng_stream(cfg.seed, STREAM_OR_SCENE, rec))
    static = b.scenery()
    static += b.clutter(others)
    tracks = b.instruments(registered)
    free = b.free_gloves()
    d_world, light = b.light()
    return Recording(
        static, tracks, free, d_world, light, b.drape, background=(52, 56, 58), keys=b.keys
    )


def advance(scene: Recording, rng: np.random.Generator, cfg: SynthConfig) -> None:
    """One frame of small motion: held instruments (and their hands) drift and rotate, staying
    at least 20 mm above the support, free hands move; lying objects stay put (they may rest on
    each other)."""
    for tr in scene.tracks:
        if tr.lying:
            continue
        drift_held(tr, scene.drape, rng, cfg)
        carry_glove(tr)
    move_free_gloves(scene, rng, cfg)


#: Written to the root of every domain-"or" dataset (`domain.json`).
DOMAIN_NOTE: dict[str, object] = {
    "domain": "or",
    "use": "validation only: report figures on it, never tune detection or pose constants on it",
}


def write_domain_note(root: Path) -> Path:
    """Write `DOMAIN_NOTE` as `root/domain.json` (marks a dataset as domain "or")."""
    path = Path(root) / "domain.json"
    path.write_text(json.dumps(DOMAIN_NOTE, indent=1) + "\n", encoding="utf-8")
    return path


def drop_glare(
    depth: np.ndarray,
    rendered_rgb: np.ndarray,
    metal: np.ndarray,
    rng: np.random.Generator,
    domain: OrDomain,
) -> np.ndarray:
    """Sensor depth (H, W) float32 mm with the specular highlights on metal (rendered colour
    >= `glare_level` in a channel) lost with probability `glare_dropout` (0 = missing)."""
    glare = metal & (rendered_rgb.max(axis=2) >= domain.glare_level)
    lost = glare & (rng.random(depth.shape, dtype=np.float32) < domain.glare_dropout)
    out = depth.copy()
    out[lost] = 0.0
    return out


__all__ = [
    "DOMAIN_NOTE",
    "OR_BACKGROUNDS",
    "OR_DRAPE_COLORS",
    "OR_PART_MATERIALS",
    "OrDomain",
    "OrInstrumentAsset",
    "OrSupport",
    "advance",
    "build_recording",
    "drop_glare",
    "select_instruments",
    "upload_instrument",
    "write_domain_note",
]
