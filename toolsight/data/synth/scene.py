"""Scene content of the synthetic benchmark: procedural meshes (drape, room, table, poles,
gloves, gauze, sponges, tubes, clamps) and pose samplers for objects lying on the drape or
held above it.

World frame as in `toolsight.data.synth.rig`: the table top is z = 0 (mm), z up, the surgeon on
the -y side, the floor at z = -`TABLE_HEIGHT_MM`. Meshes are in mm with vertex colours or a
texture (trimesh), ready for `Renderer.add_mesh`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from toolsight.geometry.se3 import make_T, rotation_exp

#: Table top half size (x, y), mm; the drape hangs over its edges.
TABLE_HALF_MM: tuple[float, float] = (900.0, 500.0)
#: Table top height above the floor, mm.
TABLE_HEIGHT_MM = 900.0
#: How far the drape hangs down over the table edges, mm.
DRAPE_HANG_MM = 420.0

#: Glove colours (RGB uint8): blue, green, beige, white.
GLOVE_COLORS: tuple[tuple[int, int, int], ...] = (
    (72, 112, 196),
    (86, 150, 112),
    (222, 194, 160),
    (232, 232, 226),
)
#: Surgical drape base colours (RGB uint8): blue, green, teal.
DRAPE_COLORS: tuple[tuple[int, int, int], ...] = ((46, 92, 150), (56, 122, 100), (40, 106, 128))
#: Brushed steel (RGB uint8) of procedural metal objects.
STEEL_RGB: tuple[int, int, int] = (172, 175, 180)


# --- small mesh helpers --------------------------------------------------------------------------


def _paint(
    mesh: trimesh.Trimesh,
    rgb: tuple[int, int, int] | np.ndarray,
    rng: np.random.Generator | None = None,
    jitter: float = 0.0,
) -> trimesh.Trimesh:
    """Set (V, 4) uint8 vertex colours `rgb`, each vertex jittered by +-`jitter` grey levels."""
    n = len(mesh.vertices)
    c = np.tile(np.asarray(rgb, dtype=np.float64).reshape(1, 3), (n, 1))
    if rng is not None and jitter > 0:
        c += rng.uniform(-jitter, jitter, size=(n, 1))
    rgba = np.concatenate([np.clip(np.rint(c), 0, 255), np.full((n, 1), 255.0)], axis=1)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=rgba.astype(np.uint8))
    return mesh


def _concat(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Concatenate vertex-coloured meshes, keeping their colours."""
    out = trimesh.util.concatenate(meshes)
    assert isinstance(out, trimesh.Trimesh)
    return out


def _capsule(
    radius: float, length: float, start: np.ndarray, direction: np.ndarray
) -> trimesh.Trimesh:
    """Capsule of `radius` whose axis runs `length` mm from `start` along `direction`."""
    cap = trimesh.creation.capsule(height=max(length, 1e-3), radius=radius, count=[10, 10])
    # trimesh capsules run along +z from z = 0 to z = height (sphere caps beyond)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    T = make_T(_rotation_to(np.array([0.0, 0.0, 1.0]), d), start)
    cap.apply_transform(T)
    return cap


def _rotation_to(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation (3, 3) taking unit vector `a` to unit vector `b`."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return rotation_exp(np.pi * perp / np.linalg.norm(perp))
    return rotation_exp(v / s * np.arctan2(s, c))


def rotation_z(angle_rad: float) -> np.ndarray:
    """Rotation (3, 3) about the world z axis."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _grid_faces(nu: int, nv: int) -> np.ndarray:
    """Triangles (F, 3) of an nu x nv vertex grid stored row-major (v rows, u columns)."""
    i = np.arange(nv - 1)[:, None] * nu + np.arange(nu - 1)[None, :]
    i = i.reshape(-1)
    a, b, c, d = i, i + 1, i + nu, i + nu + 1
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int64)


def _textured(
    vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, image: np.ndarray
) -> trimesh.Trimesh:
    """Mesh with an RGB uint8 (H, W, 3) texture (rows top first, uv v = 0 at the bottom)."""
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(image))
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return mesh


# --- drape ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DrapeSurface:
    """Height of the (gently folded) drape over the table top: z = h(x, y), mm.

    The folds are flat near the site (the working area, where instruments rest) and grow
    towards the table edges.

    Attributes:
        waves: (K, 4) rows (amplitude mm, kx, ky rad/mm, phase).
        ridges: (R, 6) rows (x, y mm, angle rad, height mm, half-width mm, half-length mm).
        flat_radius_mm: radius around the origin where the folds are damped.
    """

    waves: np.ndarray
    ridges: np.ndarray
    flat_radius_mm: float = 300.0

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Drape height at table points (N, 2) mm -> (N,) mm (clamped to the table top)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        hx, hy = TABLE_HALF_MM
        x = np.clip(p[:, 0], -hx, hx)
        y = np.clip(p[:, 1], -hy, hy)
        z = np.zeros(len(p))
        for amp, kx, ky, ph in self.waves:
            z += amp * (np.sin(kx * x + ky * y + ph) + 1.0)
        for cx, cy, ang, hgt, wid, ln in self.ridges:
            dx, dy = x - cx, y - cy
            c, s = np.cos(ang), np.sin(ang)
            along = c * dx + s * dy
            across = -s * dx + c * dy
            z += hgt * np.exp(-0.5 * (across / wid) ** 2 - 0.5 * (along / ln) ** 2)
        r = np.hypot(x, y)
        r0 = self.flat_radius_mm
        t = np.clip((r - r0) / r0, 0.0, 1.0)
        w = 0.1 + 0.9 * t * t * (3.0 - 2.0 * t)
        return z * w


def sample_drape_surface(rng: np.random.Generator, fold_mm: float = 8.0) -> DrapeSurface:
    """Random gentle folds: a few long waves plus wrinkles (ridges) of up to `fold_mm`."""
    k = 3
    lam = rng.uniform(250.0, 700.0, size=k)
    ang = rng.uniform(0.0, np.pi, size=k)
    waves = np.stack(
        [
            rng.uniform(0.1, 0.35, size=k) * fold_mm,
            2 * np.pi / lam * np.cos(ang),
            2 * np.pi / lam * np.sin(ang),
            rng.uniform(0.0, 2 * np.pi, size=k),
        ],
        axis=1,
    )
    n_r = int(rng.integers(3, 8))
    hx, hy = TABLE_HALF_MM
    ridges = np.stack(
        [
            rng.uniform(-hx, hx, size=n_r),
            rng.uniform(-hy, hy, size=n_r),
            rng.uniform(0.0, np.pi, size=n_r),
            rng.uniform(0.3, 1.0, size=n_r) * fold_mm,
            rng.uniform(8.0, 25.0, size=n_r),
            rng.uniform(60.0, 250.0, size=n_r),
        ],
        axis=1,
    )
    return DrapeSurface(waves=waves, ridges=ridges)


def cloth_texture(
    rng: np.random.Generator, rgb: tuple[int, int, int], width: int, height: int, stains: int = 0
) -> np.ndarray:
    """Woven cloth texture (H, W, 3) uint8: thread pattern, fibre noise, mottling, optional
    reddish-brown stains."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    period = 3.0
    weave = np.sin(2 * np.pi * xx / period) * np.sin(2 * np.pi * yy / period)
    fibre: np.ndarray = cv2.GaussianBlur(
        rng.standard_normal((height, width), dtype=np.float32), (0, 0), 0.7
    )
    g = rng.standard_normal((height // 32 + 2, width // 32 + 2)).astype(np.float32)
    mottle = cv2.resize(g, (width, height), interpolation=cv2.INTER_CUBIC)
    shade = 1.0 + 0.05 * weave + 0.06 * fibre + 0.05 * mottle
    img = np.asarray(rgb, dtype=np.float32)[None, None, :] * shade[..., None]
    for _ in range(stains):
        cx, cy = rng.uniform(0.1, 0.9) * width, rng.uniform(0.1, 0.9) * height
        r = rng.uniform(4.0, 14.0)
        blob = np.exp(-(((xx - cx) ** 2 + ((yy - cy) * rng.uniform(0.6, 1.6)) ** 2) / (2 * r * r)))
        blob = np.clip(blob * 1.6 - 0.3 + 0.2 * fibre, 0.0, 1.0)
        stain = np.array([110.0, 38.0, 32.0], np.float32)
        img = img * (1 - 0.8 * blob[..., None]) + stain * 0.8 * blob[..., None]
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def drape_mesh(
    surface: DrapeSurface, texture: np.ndarray, step_mm: float = 20.0
) -> trimesh.Trimesh:
    """Textured drape covering the table top (heights from `surface`) and hanging
    `DRAPE_HANG_MM` down over its edges; UVs follow the unfolded cloth."""
    hx, hy = TABLE_HALF_MM
    ex_max = DRAPE_HANG_MM
    su = np.arange(-hx - ex_max, hx + ex_max + 1e-6, step_mm)
    sv = np.arange(-hy - ex_max, hy + ex_max + 1e-6, step_mm)
    s, t = np.meshgrid(su, sv)
    ex = np.maximum(np.abs(s) - hx, 0.0)
    ey = np.maximum(np.abs(t) - hy, 0.0)
    x = np.sign(s) * (np.minimum(np.abs(s), hx) + 0.12 * ex)
    y = np.sign(t) * (np.minimum(np.abs(t), hy) + 0.12 * ey)
    top = surface.height(np.stack([np.clip(x, -hx, hx), np.clip(y, -hy, hy)], -1).reshape(-1, 2))
    z = top.reshape(s.shape) - np.hypot(ex, ey)
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    uv = np.stack(
        [(s - su[0]) / (su[-1] - su[0]), (t - sv[0]) / (sv[-1] - sv[0])], axis=-1
    ).reshape(-1, 2)
    return _textured(verts, _grid_faces(len(su), len(sv)), uv, texture)


def tile_texture(
    rng: np.random.Generator, size: int, tiles: int, base: float = 160.0
) -> np.ndarray:
    """Grey floor tiles with dark grout, per-tile brightness variation: (size, size, 3) uint8."""
    n = tiles
    per = size / n
    levels = base + rng.uniform(-12.0, 12.0, size=(n, n))
    idx = (np.arange(size) / per).astype(np.int64).clip(0, n - 1)
    img = levels[idx[:, None], idx[None, :]]
    img = img + 4.0 * rng.standard_normal((size, size))
    pos = np.arange(size) % per
    grout = (pos < 1.0) | (pos > per - 1.0)
    img[grout, :] = 95.0
    img[:, grout] = 95.0
    tint = np.array([1.0, 1.01, 1.03])
    return np.clip(np.rint(img[..., None] * tint), 0, 255).astype(np.uint8)


def room_mesh(rng: np.random.Generator, half_mm: float = 3500.0) -> trimesh.Trimesh:
    """Tiled floor (z = -TABLE_HEIGHT_MM) and four walls, one textured mesh."""
    zf = -TABLE_HEIGHT_MM
    top = zf + 3000.0
    h = half_mm
    tex_size = 512
    tiles = int(round(2 * h / 300.0))
    floor = tile_texture(rng, tex_size, tiles)
    # the atlas: floor in the top part, a plain wall band below it
    wall_rgb = np.array([196.0, 202.0, 198.0]) + rng.uniform(-15.0, 15.0, size=3)
    wall = np.tile(wall_rgb, (64, tex_size, 1))
    wall += 3.0 * rng.standard_normal(wall.shape)
    atlas = np.concatenate([floor, np.clip(np.rint(wall), 0, 255).astype(np.uint8)], axis=0)
    v_floor_lo = 64.0 / atlas.shape[0]  # uv v = 0 at the bottom row
    verts = [[-h, -h, zf], [h, -h, zf], [h, h, zf], [-h, h, zf]]
    uvs = [[0, v_floor_lo], [1, v_floor_lo], [1, 1], [0, 1]]
    faces = [[0, 1, 2], [0, 2, 3]]
    corners = [(-h, -h), (h, -h), (h, h), (-h, h)]
    vw = 0.5 * v_floor_lo
    for i in range(4):
        (x0, y0), (x1, y1) = corners[i], corners[(i + 1) % 4]
        b = len(verts)
        verts += [[x0, y0, zf], [x1, y1, zf], [x1, y1, top], [x0, y0, top]]
        uvs += [[0.1, vw], [0.9, vw], [0.9, vw], [0.1, vw]]
        faces += [[b, b + 1, b + 2], [b, b + 2, b + 3]]
    return _textured(np.array(verts, float), np.array(faces), np.array(uvs, float), atlas)


def table_base_mesh() -> trimesh.Trimesh:
    """Dark column under the table top (hidden by the drape from most views)."""
    box = trimesh.creation.box(extents=[700.0, 400.0, TABLE_HEIGHT_MM - 300.0])
    box.apply_translation([0.0, 0.0, -TABLE_HEIGHT_MM + (TABLE_HEIGHT_MM - 300.0) / 2])
    return _paint(box, (62, 64, 68))


# --- distractors, poles, gloves ------------------------------------------------------------------


def pole_mesh(diameter_mm: float, length_mm: float, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
    """Tripod-leg-like cylinder along +z from z = 0 to z = length, with a rubber foot."""
    r = diameter_mm / 2.0
    cyl = trimesh.creation.cylinder(radius=r, height=length_mm, sections=24)
    cyl.apply_translation([0.0, 0.0, length_mm / 2.0])
    foot = trimesh.creation.cylinder(radius=r * 1.25, height=30.0, sections=24)
    foot.apply_translation([0.0, 0.0, 15.0])
    return _concat([_paint(cyl, rgb), _paint(foot, (30, 30, 32))])


def glove_mesh(rgb: tuple[int, int, int], rng: np.random.Generator) -> trimesh.Trimesh:
    """Gloved hand: ellipsoid palm, capsule fingers and thumb, forearm (sleeve in the same
    colour). Frame: palm centre at the origin, fingers along +x, palm facing -z, the forearm
    leaving towards -x and up."""
    scale = rng.uniform(0.9, 1.1)
    palm = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    palm.apply_scale([46.0 * scale, 42.0 * scale, 15.0 * scale])
    parts = [palm]
    curl = np.radians(rng.uniform(10.0, 40.0))
    for k, (y, ln) in enumerate(
        zip((-25.0, -8.5, 8.5, 25.0), (58.0, 72.0, 68.0, 54.0), strict=True)
    ):
        d = np.array([np.cos(curl), 0.0, -np.sin(curl)])
        start = np.array([38.0 * scale, y * scale, -2.0])
        parts.append(_capsule((8.5 - 0.4 * (k == 3)) * scale, ln * scale * 0.8, start, d))
    thumb_d = np.array([0.6, -0.75, -0.28])
    parts.append(_capsule(9.5 * scale, 45.0 * scale, np.array([5.0, -36.0 * scale, -4.0]), thumb_d))
    arm_d = np.array([-np.cos(np.radians(25.0)), 0.0, np.sin(np.radians(25.0))])
    parts.append(_capsule(27.0 * scale, 240.0, np.array([-40.0 * scale, 0.0, 4.0]), arm_d))
    out = _concat([_paint(p, rgb) for p in parts])
    return _paint(out, rgb, rng, jitter=6.0)


def bumpy_pad(
    rng: np.random.Generator, extents: list[float], subdivisions: int, bump_mm: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """A pad (gauze, a sponge): a box of `extents` (3,) mm centred at the origin, subdivided
    `subdivisions` times, its top vertices raised by uniform(*bump_mm) mm each.
    Returns (V, 3) vertices, mm, and (F, 3) faces."""
    box = trimesh.creation.box(extents=extents)
    for _ in range(subdivisions):
        box = box.subdivide()
    v = np.array(box.vertices)
    top = v[:, 2] > 0
    v[top, 2] += rng.uniform(*bump_mm, size=int(top.sum()))
    return v, np.asarray(box.faces)


def gauze_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """Folded gauze pad: a thin box with a bumpy top, off-white with fibre noise."""
    ext = [rng.uniform(60.0, 105.0), rng.uniform(55.0, 100.0), rng.uniform(3.0, 8.0)]
    v, faces = bumpy_pad(rng, ext, 3, (-0.8, 1.2))
    box = trimesh.Trimesh(vertices=v, faces=faces, process=False)
    box.apply_translation([0.0, 0.0, -float(v[:, 2].min())])
    base = np.array([236.0, 235.0, 228.0]) + rng.uniform(-8.0, 4.0)
    return _paint(box, tuple(base.astype(int)), rng, jitter=10.0)


def sponge_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """Sponge / block: a box resting on z = 0."""
    ext = [rng.uniform(35.0, 65.0), rng.uniform(25.0, 45.0), rng.uniform(12.0, 28.0)]
    box = trimesh.creation.box(extents=ext)
    box = box.subdivide().subdivide()
    box.apply_translation([0.0, 0.0, ext[2] / 2.0])
    colors = ((222, 204, 140), (96, 134, 204), (230, 230, 222), (200, 90, 80))
    return _paint(box, colors[int(rng.integers(len(colors)))], rng, jitter=12.0)


def tube_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """Suction tube lying on z = 0: a ring swept along a planar wavy centreline."""
    radius = rng.uniform(3.5, 7.0)
    length = rng.uniform(180.0, 380.0)
    n, sec = 48, 12
    s = np.linspace(0.0, length, n)
    amp = rng.uniform(0.0, 0.25) * length
    freq = rng.uniform(0.5, 1.5)
    ph = rng.uniform(0, 2 * np.pi)
    cl = np.stack(
        [s - length / 2, amp * np.sin(2 * np.pi * freq * s / length + ph), np.zeros(n)], 1
    )
    cl[:, 1] -= cl[:, 1].mean()
    tang = np.gradient(cl, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    side = np.cross(tang, up)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    a = np.linspace(0, 2 * np.pi, sec, endpoint=False)
    ring = np.cos(a)[None, :, None] * side[:, None, :] + np.sin(a)[None, :, None] * up
    verts = (cl[:, None, :] + radius * ring).reshape(-1, 3)
    verts[:, 2] += radius
    faces = []
    for i in range(n - 1):
        for j in range(sec):
            a0, a1 = i * sec + j, i * sec + (j + 1) % sec
            b0, b1 = a0 + sec, a1 + sec
            faces += [[a0, a1, b1], [a0, b1, b0]]
    mesh = trimesh.Trimesh(vertices=verts, faces=np.array(faces), process=False)
    colors = ((226, 230, 232), (96, 144, 212), (170, 210, 190), (236, 226, 170))
    return _paint(mesh, colors[int(rng.integers(len(colors)))], rng, jitter=5.0)


def clamp_mesh(rng: np.random.Generator, rgb: tuple[int, int, int] = STEEL_RGB) -> trimesh.Trimesh:
    """Steel clamp lying on z = 0: two crossed arms with finger rings and jaws."""
    length = rng.uniform(110.0, 160.0)
    open_deg = rng.uniform(4.0, 14.0)
    parts = []
    for sgn in (-1.0, 1.0):
        arm = trimesh.creation.box(extents=[length, 4.0, 3.5])
        R = rotation_z(np.radians(sgn * open_deg / 2.0))
        arm.apply_transform(make_T(R, np.array([0.0, 0.0, 1.75])))
        parts.append(arm)
        ring = trimesh.creation.torus(
            major_radius=9.0, minor_radius=2.0, major_sections=20, minor_sections=8
        )
        end = R @ np.array([-length / 2 - 8.0, 0.0, 0.0])
        ring.apply_translation(end + np.array([0.0, sgn * 6.0, 2.0]))
        parts.append(ring)
    jaw = trimesh.creation.box(extents=[22.0, 6.0, 4.0])
    jaw.apply_translation([length / 2 - 6.0, 0.0, 2.0])
    parts.append(jaw)
    pivot = trimesh.creation.cylinder(radius=4.0, height=5.0, sections=16)
    pivot.apply_translation([length * 0.1, 0.0, 2.5])
    parts.append(pivot)
    out = _concat([_paint(p, rgb) for p in parts])
    return _paint(out, rgb, rng, jitter=6.0)


# --- placement -----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RestShape:
    """Placement geometry of a mesh (object frame, mm).

    Attributes:
        hull_vertices: (H, 3) convex hull vertices (the lowest point is one of them).
        facet_normals: (F, 3) outward unit normals of the hull's planar facets.
        facet_areas: (F,) their areas, mm^2.
        long_axis: (3,) unit principal axis of the vertices.
        points: (P, 3) surface points for collision tests.
        half_thickness_mm: half of the extent perpendicular to the long axis.
        half_length_mm: half of the extent along the long axis.
    """

    hull_vertices: np.ndarray
    facet_normals: np.ndarray
    facet_areas: np.ndarray
    long_axis: np.ndarray
    points: np.ndarray
    half_thickness_mm: float
    half_length_mm: float


def rest_shape(mesh: trimesh.Trimesh, max_points: int = 600) -> RestShape:
    """Hull facets, principal axis and collision points of `mesh` (mm)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    hull = mesh.convex_hull
    normals = np.asarray(hull.facets_normal, dtype=np.float64)
    areas = np.asarray(hull.facets_area, dtype=np.float64)
    # faces that are not part of a multi-face facet are facets of their own
    in_facet = np.zeros(len(hull.faces), bool)
    for f in hull.facets:
        in_facet[f] = True
    single = np.flatnonzero(~in_facet)
    normals = np.concatenate([normals.reshape(-1, 3), hull.face_normals[single]])
    areas = np.concatenate([areas.reshape(-1), hull.area_faces[single]])
    c = v - v.mean(axis=0)
    _, _, vt = np.linalg.svd(c[:: max(1, len(c) // 4000)], full_matrices=False)
    axis = vt[0] / np.linalg.norm(vt[0])
    along = c @ axis
    perp = np.linalg.norm(c - along[:, None] * axis, axis=1)
    step = max(1, len(v) // max_points)
    return RestShape(
        hull_vertices=np.asarray(hull.vertices, dtype=np.float64),
        facet_normals=normals,
        facet_areas=areas,
        long_axis=axis,
        points=v[::step].copy(),
        half_thickness_mm=float(np.percentile(perp, 95)),
        half_length_mm=float(0.5 * (along.max() - along.min())),
    )


def lying_rotation(shape: RestShape, rng: np.random.Generator, yaw_rad: float) -> np.ndarray:
    """R_world_from_obj (3, 3) of an object resting on a hull facet whose normal is roughly
    perpendicular to its long axis (so the long axis lies roughly horizontal), area-weighted;
    the long axis points at `yaw_rad` in the table plane."""
    a = shape.long_axis
    n = shape.facet_normals
    ok = np.abs(n @ a) < 0.25
    if not ok.any():
        ok = np.ones(len(n), bool)
    w = shape.facet_areas * ok
    i = int(rng.choice(len(n), p=w / w.sum()))
    down = n[i] / np.linalg.norm(n[i])
    a_h = a - (a @ down) * down
    a_h /= np.linalg.norm(a_h)
    b = np.cross(down, a_h)
    w_down = np.array([0.0, 0.0, -1.0])
    w_a = np.array([np.cos(yaw_rad), np.sin(yaw_rad), 0.0])
    w_b = np.cross(w_down, w_a)
    return np.stack([w_a, w_b, w_down], 1) @ np.stack([a_h, b, down], 1).T


def air_rotation(
    shape: RestShape, rng: np.random.Generator, yaw_rad: float, pitch_deg: tuple[float, float]
) -> np.ndarray:
    """R_world_from_obj (3, 3) of a held object: long axis at `yaw_rad`, tipped down by a pitch
    drawn from `pitch_deg` (the +long-axis end is the lower one), random roll about it."""
    pitch = np.radians(rng.uniform(*pitch_deg))
    d = np.array([np.cos(pitch) * np.cos(yaw_rad), np.cos(pitch) * np.sin(yaw_rad), -np.sin(pitch)])
    R0 = _rotation_to(shape.long_axis, d)
    return rotation_exp(d * rng.uniform(0.0, 2 * np.pi)) @ R0


def settle_height(
    shape: RestShape, R: np.ndarray, xy: np.ndarray, drape: DrapeSurface, clearance_mm: float = 0.0
) -> float:
    """Translation z (mm) that puts the lowest hull point of the object (rotation `R`, origin
    above `xy`) `clearance_mm` above the drape (no hull point below it)."""
    p = shape.hull_vertices @ R.T
    p[:, :2] += np.asarray(xy, dtype=np.float64)[None, :2]
    return float(np.max(drape.height(p[:, :2]) - p[:, 2])) + clearance_mm


def collides(points_world: np.ndarray, others: list[cKDTree], margin_mm: float) -> bool:
    """Whether any of `points_world` (N, 3) lies within `margin_mm` of the points of `others`."""
    for tree in others:
        d, _ = tree.query(points_world, k=1, distance_upper_bound=margin_mm)
        if np.any(np.isfinite(d)):
            return True
    return False
