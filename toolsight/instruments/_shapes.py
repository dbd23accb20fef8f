"""Swept-surface building blocks with UVs for the procedurally generated instruments.

Every part is a superellipse cross-section swept along a 3D path (a tube, a flat bar, a blade,
a ring), closed with caps, with texture coordinates in millimetres: u along the cross-section
perimeter, v along the path ("turned" parts use a constant u so their colour depends on v only,
which keeps a surface of revolution rotationally symmetric in appearance too). Common parts
have their own helpers (`turned`, `y_strip`, `z_pin`, sections from `semi_axes` / `taper_mm`);
`instrument_from_build` makes an `Instrument` of a builder's placed parts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import trimesh
from PIL import Image

from toolsight.instruments.instrument import PART_NAMES, Instrument
from toolsight.instruments.loading import instrument_from_mesh
from toolsight.instruments.model_info import ContinuousSymmetry

#: Material indices into `PART_NAMES` (and atlas tiles).
STEEL, SATIN, GRIP, DARK = (PART_NAMES.index(n) for n in ("steel", "satin", "grip", "dark"))


@dataclass
class Part:
    """One closed surface. vertices (N, 3) mm; faces (M, 3) int64 outward CCW; uv_mm (N, 2)
    texture coordinates in mm; material: index into `PART_NAMES`; uv: (N, 2) atlas UVs once
    placed (trimesh convention, v up), else None."""

    vertices: np.ndarray
    faces: np.ndarray
    uv_mm: np.ndarray
    material: int
    uv: np.ndarray | None = None

    def transformed(self, T: np.ndarray) -> Part:
        """A rigidly moved copy sharing the UVs (so the texture moves with it)."""
        R, t = T[:3, :3], T[:3, 3]
        v = self.vertices @ R.T + t
        faces = self.faces if np.linalg.det(R) > 0 else self.faces[:, ::-1]
        uv = None if self.uv is None else self.uv.copy()
        return Part(v, faces.copy(), self.uv_mm.copy(), self.material, uv)


class Placer(Protocol):
    """Something that places a part's mm UVs into the texture atlas (sets `Part.uv`)."""

    def place(self, part: Part) -> Part: ...


#: What an instrument builder returns: (placed parts, discrete symmetries (4, 4), continuous).
Build = tuple[list[Part], list[np.ndarray], list[ContinuousSymmetry]]


#: (4, 4) rotation by 180 degrees about x.
R_X_PI = np.diag([1.0, -1.0, -1.0, 1.0])


def x_turned_pair(half: list[Part], shared: list[Part]) -> Build:
    """A build of one half, its copy rotated by 180 degrees about x (sharing the UVs) and the
    `shared` parts, with that rotation declared as its discrete symmetry."""
    parts = half + [p.transformed(R_X_PI) for p in half] + shared
    return parts, [R_X_PI.copy()], []


def instrument_from_build(
    build: Build,
    image: Image.Image,
    *,
    obj_id: int,
    name: str,
    source: str,
    decimate_faces: int | None,
) -> Instrument:
    """The instrument of a builder's placed parts: one mesh textured with the atlas `image`
    and per-face material labels (`Instrument.face_parts`), with the build's symmetries."""
    parts, disc, cont = build
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets, strict=True)])
    uv = np.concatenate([p.uv for p in parts if p.uv is not None])
    face_parts = np.concatenate([np.full(len(p.faces), p.material, np.uint8) for p in parts])
    material = trimesh.visual.material.SimpleMaterial(image=image)
    mesh = trimesh.Trimesh(
        vertices,
        faces,
        visual=trimesh.visual.TextureVisuals(uv=uv, material=material),
        process=False,
    )
    return instrument_from_mesh(
        mesh,
        obj_id=obj_id,
        name=name,
        source=source,
        symmetries_discrete=disc,
        symmetries_continuous=cont,
        decimate_faces=decimate_faces,
        face_parts=face_parts,
    )


def asymmetric(at: Placer, parts: Sequence[Part]) -> Build:
    """A build of `parts` placed in this order, with no symmetry declared."""
    return [at.place(p) for p in parts], [], []


def bezier(ctrl: np.ndarray | list[list[float]], n: int) -> np.ndarray:
    """(n, 3) points on the Bezier curve with control points ctrl (K, 3) (de Casteljau)."""
    c = np.asarray(ctrl, dtype=np.float64)
    t = np.linspace(0.0, 1.0, n)[:, None, None]
    pts = np.broadcast_to(c[None], (n,) + c.shape).copy()
    while pts.shape[1] > 1:
        pts = (1 - t) * pts[:, :-1] + t * pts[:, 1:]
    return pts[:, 0]


def polyline(points: np.ndarray | list[list[float]], n: int) -> np.ndarray:
    """(n, 3) points evenly spaced by arc length along the polyline through `points`."""
    p = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, p[:, j]) for j in range(3)], axis=1)


def arc_length(path: np.ndarray) -> np.ndarray:
    """(N,) cumulative arc length of an (N, 3) path, mm."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])


def along_x(x0: float, x1: float, n: int, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    """(n, 3) evenly spaced points on the segment from (x0, y, z) to (x1, y, z), mm."""
    return polyline([[x0, y, z], [x1, y, z]], n)


def circle_xy(cx: float, cy: float, radius: float, n: int) -> np.ndarray:
    """(n, 3) points on a circle in the xy-plane (z = 0), first point not repeated, mm."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + radius * np.cos(a), cy + radius * np.sin(a), np.zeros(n)], axis=1)


def arc_xz(cx: float, cz: float, radius: float, a0: float, a1: float, n: int) -> np.ndarray:
    """(n, 3) points on a circular arc in the xz-plane (y = 0) from angle a0 to a1 (degrees,
    measured from +x towards +z) around (cx, cz), mm."""
    a = np.radians(np.linspace(a0, a1, n))
    return np.stack([cx + radius * np.cos(a), np.zeros(n), cz + radius * np.sin(a)], axis=1)


def profile(s: np.ndarray, knots: Sequence[float], values: Sequence[float]) -> np.ndarray:
    """(N,) piecewise-linear profile over normalised arc length s / s[-1] (s: (N,) mm)."""
    return np.interp(s / s[-1], knots, values)


#: One semi-axis of a swept section: a constant (mm), a linear taper (start, end) mm over the
#: arc length, or (N,) mm per path point.
SemiAxis = float | tuple[float, float] | np.ndarray


def _semi_axis(value: SemiAxis, s: np.ndarray) -> np.ndarray:
    """(N,) one `SemiAxis` over arc-length samples s (N,) mm."""
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, tuple):
        return profile(s, [0, 1], value)
    return np.full(len(s), float(value))


def semi_axes(path: np.ndarray, a: SemiAxis, b: SemiAxis) -> np.ndarray:
    """(N, 2) `sweep` radii (a, b) along an (N, 3) path, mm, each a `SemiAxis`."""
    s = arc_length(path)
    return np.stack([_semi_axis(a, s), _semi_axis(b, s)], 1)


def taper_mm(path: np.ndarray, knots_mm: Sequence[float], values: Sequence[float]) -> np.ndarray:
    """(N,) piecewise-linear values along an (N, 3) path at arc lengths `knots_mm` from its
    start and then at its end (len(values) = len(knots_mm) + 1), mm."""
    s = arc_length(path)
    return np.interp(s, [*knots_mm, s[-1]], values)


def dome(s: np.ndarray, length: float, r_end: float, r_full: float, where: str) -> np.ndarray:
    """Quarter-ellipse radius profile rising from r_end to r_full over `length` mm at the
    'start' or 'end' of arc-length samples s (N,); r_full elsewhere."""
    total = float(s[-1])
    d = s if where == "start" else total - s
    x = np.clip(d / max(length, 1e-9), 0.0, 1.0)
    return r_end + (r_full - r_end) * np.sqrt(1.0 - (1.0 - x) ** 2)


def _superellipse(theta: np.ndarray, power: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(theta), np.sin(theta)
    # exact zeros at the axes: |c| ** (2 / power) would blow cos(pi / 2) ~ 6e-17 up to ~1e-7
    c = np.where(np.abs(c) < 1e-12, 0.0, c)
    s = np.where(np.abs(s) < 1e-12, 0.0, s)
    e = 2.0 / power
    return np.sign(c) * np.abs(c) ** e, np.sign(s) * np.abs(s) ** e


def _frames(path: np.ndarray, up: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    if closed:
        tang = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0)
    else:
        tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    b = up[None, :] - (tang @ up)[:, None] * tang
    nb = np.linalg.norm(b, axis=1, keepdims=True)
    if np.any(nb < 1e-6):
        raise ValueError("sweep path is parallel to `up` somewhere; pick another up vector")
    b /= nb
    n = np.cross(b, tang)
    return n, b


def sweep(
    path: np.ndarray,
    radii: np.ndarray | tuple[float, float] | float,
    *,
    material: int,
    segments: int = 24,
    up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    power: float = 2.0,
    closed: bool = False,
    turned: bool = False,
    camber: np.ndarray | float = 0.0,
) -> Part:
    """Sweep a superellipse cross-section along `path`.

    path: (N, 3) mm; for a closed loop do not repeat the first point.
    radii: scalar, (2,) or (N, 2) semi-axes (a, b) in mm: a along n = b_dir x tangent, b along
        b_dir = `up` made orthogonal to the tangent (for a path in the xy-plane and up = z:
        a is the in-plane half-width, b the half-thickness).
    power: superellipse exponent (2 = ellipse, larger = boxier).
    closed: a loop (a ring); otherwise the ends get flat caps.
    turned: constant u (colour varies along the path only: for surfaces of revolution).
    camber: scalar or (N,) mm: bows the cross-section, moving each point along the a-direction
        by camber * (its b-coordinate / b) ** 2, so a thin section (small a) becomes a curved
        shell (a spoon, a gouge); the end caps are then fanned from the ring centroid.
    """
    path = np.asarray(path, dtype=np.float64)
    n_ring = len(path)
    r = _radii(radii, n_ring)
    S = int(segments)
    nrm, bin_ = _frames(path, np.asarray(up, dtype=np.float64), closed)
    theta = np.linspace(0.0, 2.0 * np.pi, S, endpoint=False)
    cx, cy = _superellipse(theta, power)
    # seam column duplicated (S + 1 columns) so u can run 0..perimeter without wrapping
    cols = S if turned else S + 1
    cxx = np.concatenate([cx, cx[:1]])[:cols]
    cyy = np.concatenate([cy, cy[:1]])[:cols]
    ring_pts = path if not closed else np.concatenate([path, path[:1]])
    rr = r if not closed else np.concatenate([r, r[:1]])
    nn = nrm if not closed else np.concatenate([nrm, nrm[:1]])
    bb = bin_ if not closed else np.concatenate([bin_, bin_[:1]])
    R = len(ring_pts)
    off_a = rr[:, 0:1] * cxx[None, :]
    bow = np.broadcast_to(np.asarray(camber, dtype=np.float64), (n_ring,))
    if np.any(bow != 0.0):
        bow = bow if not closed else np.concatenate([bow, bow[:1]])
        off_a = off_a + bow[:, None] * cyy[None, :] ** 2
    off_b = rr[:, 1:2] * cyy[None, :]
    verts = (
        ring_pts[:, None, :] + off_a[..., None] * nn[:, None, :] + off_b[..., None] * bb[:, None, :]
    )
    v_mm = arc_length(ring_pts)
    if turned:
        u_mm = np.zeros((R, cols))
    else:
        seg = np.linalg.norm(np.diff(verts, axis=1), axis=2)
        u_mm = np.concatenate([np.zeros((R, 1)), np.cumsum(seg, axis=1)], axis=1)
    uv = np.stack([u_mm, np.broadcast_to(v_mm[:, None], (R, cols))], axis=2)
    V = [verts.reshape(-1, 3)]
    U = [uv.reshape(-1, 2)]
    F = [_tube_faces(R, cols, S)]
    n_v = R * cols
    if not closed:
        for end, sign in ((0, -1.0), (R - 1, 1.0)):
            ring = verts[end, :S]
            centre = ring_pts[end] if bow[end] == 0.0 else ring.mean(axis=0)
            if turned:
                rad = np.linalg.norm(ring - centre, axis=1)
                cap_uv = np.stack([np.zeros(S + 1), v_mm[end] + np.concatenate([[0.0], rad])], 1)
            else:
                local = np.stack([off_a[end, :S], off_b[end, :S]], axis=1)
                cap_uv = np.concatenate([[[0.0, 0.0]], local]) + rr[end].max()
            V.append(np.concatenate([centre[None], ring]))
            U.append(cap_uv)
            F.append(_cap_fan(S, sign) + n_v)
            n_v += S + 1
    part = Part(np.concatenate(V), np.concatenate(F).astype(np.int64), np.concatenate(U), material)
    return _orient_outward(part)


def y_strip(
    path: np.ndarray,
    half_thickness: float,
    half_width: np.ndarray,
    *,
    material: int,
    segments: int,
    power: float,
    camber: np.ndarray | float = 0.0,
) -> Part:
    """A flat strip (a tine, a bar, a blade) along an (N, 3) path in the xz-plane:
    `half_thickness` mm in that plane across the path, `half_width` (N,) mm along y; `camber`
    bows it into a shell (see `sweep`)."""
    return sweep(
        path,
        semi_axes(path, half_thickness, half_width),
        material=material,
        segments=segments,
        up=(0.0, 1.0, 0.0),
        power=power,
        camber=camber,
    )


def turned(
    path: np.ndarray,
    knots: Sequence[float],
    radii: Sequence[float],
    *,
    material: int,
    segments: int,
) -> Part:
    """A surface of revolution about an (N, 3) path with turned texture: radius `radii` (mm) at
    `knots` of the normalised arc length (see `profile`)."""
    r = profile(arc_length(path), knots, radii)
    return sweep(path, r, material=material, segments=segments, turned=True)


def z_pin(x: float, z0: float, z1: float, radius: float, *, material: int, segments: int) -> Part:
    """A turned cylinder of `radius` along z at (x, 0) from z0 to z1 (a screw head, a nut), mm."""
    path = polyline([[x, 0.0, z0], [x, 0.0, z1]], 3)
    up = (1.0, 0.0, 0.0)
    return sweep(path, radius, material=material, segments=segments, up=up, turned=True)


def _radii(radii: np.ndarray | tuple[float, float] | float, n_ring: int) -> np.ndarray:
    """`sweep`'s radii as (n_ring, 2) semi-axes, mm."""
    r_in = np.asarray(radii, dtype=np.float64)
    if r_in.ndim == 0:
        return np.full((n_ring, 2), float(r_in))
    if r_in.shape == (2,):
        return np.tile(r_in, (n_ring, 1))
    if r_in.shape == (n_ring,):
        return np.stack([r_in, r_in], axis=1)
    if r_in.shape == (n_ring, 2):
        return r_in.copy()
    raise ValueError(
        f"radii must be a scalar, (2,), ({n_ring},) or ({n_ring}, 2), got {r_in.shape}"
    )


def _tube_faces(R: int, cols: int, S: int) -> np.ndarray:
    """Triangles (2 (R - 1) S, 3) between consecutive rings of a (R, cols) vertex grid."""
    idx = np.arange(R * cols).reshape(R, cols)
    i0 = idx[:-1, :S]
    i1 = idx[1:, :S]
    j = (np.arange(S) + 1) % cols
    i0n = idx[:-1, j]
    i1n = idx[1:, j]
    return np.concatenate(
        [np.stack([i0, i0n, i1n], -1).reshape(-1, 3), np.stack([i0, i1n, i1], -1).reshape(-1, 3)]
    )


def _cap_fan(S: int, sign: float) -> np.ndarray:
    """(S, 3) fan from a centre vertex (0) to a ring of S (1..S); reversed for sign < 0."""
    k = np.arange(S)
    fan = np.stack([np.zeros(S, np.int64), 1 + k, 1 + (k + 1) % S], axis=1)
    if sign < 0:
        fan = fan[:, ::-1]
    return fan


def _orient_outward(part: Part) -> Part:
    """Flip the winding if the closed part's signed volume is negative."""
    t = part.vertices[part.faces]
    vol = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum()
    if vol < 0:
        part.faces = part.faces[:, ::-1].copy()
    return part
