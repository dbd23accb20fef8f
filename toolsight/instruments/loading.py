"""Load instrument CAD models (OBJ/PLY/STL/GLB/GLTF) into `Instrument`s, in mm, BOP-centred.

Visuals: a single textured geometry keeps its texture (PBR materials become `SimpleMaterial`
with the base-colour image). A scene with several geometries is concatenated into one mesh;
when all of them are textured with in-range UVs, trimesh packs their images into one atlas,
otherwise (mixed kinds, repeating UVs outside [0, 1], or a failed pack) every part is baked to
per-vertex colours (bilinear texture samples at the vertex UVs). Face colours become vertex
colours on unshared vertices; a mesh without any colour gets a uniform steel grey.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError

from toolsight.geometry.conventions import units_to_mm
from toolsight.instruments._meshops import (
    copy_mesh,
    decimate_mesh,
    material_image,
    vertex_rgba,
)
from toolsight.instruments.instrument import Instrument, compute_mesh_hash
from toolsight.instruments.model_info import ContinuousSymmetry, ModelInfo

#: File extensions `load_instrument` reads.
SUPPORTED_EXTENSIONS: tuple[str, ...] = (".obj", ".ply", ".stl", ".glb", ".gltf")

#: Largest extent (mm) expected of a hand-held instrument; outside it `load_instrument` warns.
PLAUSIBLE_EXTENT_MM: tuple[float, float] = (20.0, 600.0)


class InstrumentError(ValueError):
    """An instrument model cannot be loaded or built (the message says which file and why)."""


class ImplausibleSizeWarning(UserWarning):
    """The model's size in mm is unlikely for a hand-held instrument: check `units`."""


SymmetryDiscreteLike = np.ndarray | Sequence[float] | Sequence[Sequence[float]]
SymmetryContinuousLike = ContinuousSymmetry | Mapping[str, Sequence[float]]


def _as_discrete(syms: Iterable[SymmetryDiscreteLike]) -> tuple[np.ndarray, ...]:
    out = []
    for i, S in enumerate(syms):
        arr = np.asarray(S, dtype=np.float64)
        if arr.size != 16:
            raise InstrumentError(
                f"symmetries_discrete[{i}] must be a (4, 4) transform (16 values), "
                f"got {arr.size} values"
            )
        arr = arr.reshape(4, 4)
        R = arr[:3, :3]
        if not np.all(np.isfinite(arr)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
            raise InstrumentError(f"symmetries_discrete[{i}] rotation part is not orthonormal")
        out.append(arr)
    return tuple(out)


def _as_continuous(syms: Iterable[SymmetryContinuousLike]) -> tuple[ContinuousSymmetry, ...]:
    out = []
    for i, s in enumerate(syms):
        if isinstance(s, ContinuousSymmetry):
            axis, offset = s.axis, s.offset
        else:
            try:
                axis = tuple(float(a) for a in s["axis"])  # type: ignore[assignment]
                offset = tuple(float(o) for o in s.get("offset", (0.0, 0.0, 0.0)))  # type: ignore[assignment]
            except (KeyError, TypeError, ValueError):
                raise InstrumentError(
                    f"symmetries_continuous[{i}] must be a ContinuousSymmetry or a BOP dict "
                    "{'axis': [x, y, z], 'offset': [x, y, z]}"
                ) from None
        a = np.asarray(axis, dtype=np.float64)
        o = np.asarray(offset, dtype=np.float64)
        if (
            a.shape != (3,)
            or o.shape != (3,)
            or not np.isfinite(a).all()
            or not np.isfinite(o).all()
        ):
            raise InstrumentError(
                f"symmetries_continuous[{i}]: axis and offset need 3 finite values"
            )
        norm = float(np.linalg.norm(a))
        if norm < 1e-12:
            raise InstrumentError(f"symmetries_continuous[{i}]: axis must be non-zero")
        a = a / norm
        out.append(
            ContinuousSymmetry(
                (float(a[0]), float(a[1]), float(a[2])), (float(o[0]), float(o[1]), float(o[2]))
            )
        )
    return tuple(out)


def mesh_diameter(vertices: np.ndarray) -> float:
    """Exact max pairwise distance of (N, 3) points, mm.

    Only convex-hull vertices can be extreme; of those, only points p with
    |p - c| + max_q |q - c| >= d0 (d0: a two-sweep lower bound) can be in a longer pair, and the
    survivors are compared all-pairs in blocks (|p|^2 + |q|^2 - 2 p.q via matrix products, the
    winning pair re-measured directly).
    """
    pts = np.unique(np.asarray(vertices, dtype=np.float64).reshape(-1, 3), axis=0)
    if len(pts) < 2:
        return 0.0
    try:
        pts = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):
        pass  # degenerate (flat or collinear): use all points
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2.0
    r = np.linalg.norm(pts - centre, axis=1)
    d_i = np.linalg.norm(pts - pts[int(np.argmax(r))], axis=1)
    j = int(np.argmax(d_i))
    d_j = np.linalg.norm(pts - pts[j], axis=1)
    best = max(float(d_i[j]), float(d_j.max()))
    cand = pts[r + r.max() >= best * (1.0 - 1e-12)]
    sq = np.einsum("ij,ij->i", cand, cand)
    block = max(1, 2_000_000 // len(cand))
    for s in range(0, len(cand), block):
        d2 = sq[s : s + block, None] + sq[None, :] - 2.0 * (cand[s : s + block] @ cand.T)
        a, b = np.unravel_index(int(np.argmax(d2)), d2.shape)
        if d2[a, b] > best * best * (1.0 - 1e-9):
            best = max(best, float(np.linalg.norm(cand[s + a] - cand[b])))
    return best


def compute_model_info(
    mesh: trimesh.Trimesh,
    symmetries_discrete: Iterable[SymmetryDiscreteLike] = (),
    symmetries_continuous: Iterable[SymmetryContinuousLike] = (),
) -> ModelInfo:
    """BOP models_info of `mesh` (mm): diameter = max vertex distance (exact, via the convex
    hull), bbox corner/size from the vertices, and the given symmetries (object frame, mm)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if len(v) == 0:
        raise InstrumentError("cannot compute model info of an empty mesh")
    lo, hi = v.min(axis=0), v.max(axis=0)
    return ModelInfo(
        diameter=mesh_diameter(v),
        min_xyz=(float(lo[0]), float(lo[1]), float(lo[2])),
        size_xyz=(float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(hi[2] - lo[2])),
        symmetries_discrete=_as_discrete(symmetries_discrete),
        symmetries_continuous=_as_continuous(symmetries_continuous),
    )


def _normalise_visual(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Return `mesh` with a TextureVisuals(SimpleMaterial with RGB image) or vertex colours."""
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        image = material_image(visual.material)
        if image is not None and visual.uv is not None and len(visual.uv) == len(mesh.vertices):
            rgb = image if image.mode == "RGB" else image.convert("RGB")
            mat = trimesh.visual.material.SimpleMaterial(image=rgb)
            mesh.visual = trimesh.visual.TextureVisuals(uv=np.asarray(visual.uv), material=mat)
            return mesh
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=vertex_rgba(mesh))
        return mesh
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "face":
        fc = np.asarray(visual.face_colors, dtype=np.uint8)
        if np.all(fc == fc[0]):
            vc = np.tile(fc[0], (len(mesh.vertices), 1))
            mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=vc)
            return mesh
        v = np.asarray(mesh.vertices)[np.asarray(mesh.faces).reshape(-1)]
        f = np.arange(len(v), dtype=np.int64).reshape(-1, 3)
        return trimesh.Trimesh(v, f, vertex_colors=np.repeat(fc, 3, axis=0), process=False)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=vertex_rgba(mesh))
    return mesh


def _weld(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge duplicate vertices; vertices with different UVs (seams), loaded normals (creases)
    or vertex colours stay split."""
    if isinstance(mesh.visual, trimesh.visual.TextureVisuals):
        mesh.merge_vertices()
        return mesh
    v = np.asarray(mesh.vertices, dtype=np.float64)
    colors = vertex_rgba(mesh)
    key = np.c_[np.round(v * 1e8).astype(np.int64), colors.astype(np.int64)]
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep the first-occurrence vertex order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    keep = first[order]
    faces = rank[inverse.reshape(-1)][np.asarray(mesh.faces)]
    return trimesh.Trimesh(v[keep], faces, vertex_colors=colors[keep], process=False)


def _uv_in_range(mesh: trimesh.Trimesh) -> bool:
    visual = mesh.visual
    if not isinstance(visual, trimesh.visual.TextureVisuals) or visual.uv is None:
        return False
    uv = np.asarray(visual.uv)
    return bool(np.all(uv >= -1e-3) and np.all(uv <= 1.0 + 1e-3))


def _concatenate(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """One mesh from several normalised ones, keeping textures when they can be packed."""
    if len(meshes) == 1:
        return meshes[0]
    textured = [isinstance(m.visual, trimesh.visual.TextureVisuals) for m in meshes]
    if all(textured) and all(_uv_in_range(m) for m in meshes):
        try:
            out = trimesh.util.concatenate(meshes)
            if (
                isinstance(out, trimesh.Trimesh)
                and isinstance(out.visual, trimesh.visual.TextureVisuals)
                and out.visual.uv is not None
                and len(out.visual.uv) == len(out.vertices)
                and material_image(out.visual.material) is not None
            ):
                return _normalise_visual(out)
        except Exception:  # noqa: BLE001 - any packing failure falls back to vertex colours
            pass
    baked = [
        trimesh.Trimesh(
            np.asarray(m.vertices), np.asarray(m.faces), vertex_colors=vertex_rgba(m), process=False
        )
        for m in meshes
    ]
    out = trimesh.util.concatenate(baked)
    assert isinstance(out, trimesh.Trimesh)
    return out


def _ply_texture_file(path: Path) -> str | None:
    """The `comment TextureFile <name>` of a PLY header, or None."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    for raw in head.split(b"end_header")[0].splitlines():
        line = raw.decode("ascii", "replace").strip()
        if line.lower().startswith("comment") and "texturefile" in line.lower():
            return line[line.lower().index("texturefile") + len("texturefile") :].strip()
    return None


def _read_meshes(path: Path) -> list[trimesh.Trimesh]:
    use_ply_colors = False
    if path.suffix.lower() == ".ply":
        tex = _ply_texture_file(path)
        # a PLY whose texture is missing falls back to its vertex colours
        use_ply_colors = tex is None or not (path.parent / tex).is_file()
    try:
        scene = trimesh.load_scene(str(path), process=False, skip_materials=use_ply_colors)
    except Exception as e:  # noqa: BLE001 - trimesh raises many types; re-raise typed
        raise InstrumentError(f"could not read instrument mesh {path}: {e}") from e
    geoms = scene.dump(concatenate=False) if isinstance(scene, trimesh.Scene) else [scene]
    meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.vertices) > 0]
    if not meshes:
        if any(isinstance(g, trimesh.PointCloud) and len(g.vertices) > 0 for g in geoms):
            raise InstrumentError(
                f"instrument mesh {path} has no faces (it is a point cloud); a triangle mesh "
                "is needed"
            )
        raise InstrumentError(f"instrument mesh {path} is empty (no vertices)")
    if use_ply_colors:
        for m in meshes:
            if not isinstance(m.visual, trimesh.visual.TextureVisuals):
                continue
            c = np.asarray(m.vertex_attributes.get("color", np.zeros((0, 3))), dtype=np.uint8)
            if c.ndim == 2 and len(c) == len(m.vertices) and c.shape[1] in (3, 4):
                m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=c)
            else:
                m.visual = trimesh.visual.ColorVisuals(m)
    with_faces = [m for m in meshes if len(m.faces) > 0]
    if not with_faces:
        raise InstrumentError(
            f"instrument mesh {path} has no faces (it is a point cloud); a triangle mesh is needed"
        )
    return with_faces


def _check_finite(mesh: trimesh.Trimesh, label: object) -> None:
    """`InstrumentError` naming `label` when a vertex of `mesh` is NaN or inf."""
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise InstrumentError(
            f"instrument mesh {label} has {int(bad.sum())} non-finite (NaN/inf) vertices, "
            f"first at index {int(np.flatnonzero(bad)[0])}"
        )


def instrument_from_mesh(
    mesh: trimesh.Trimesh,
    *,
    obj_id: int,
    name: str,
    source: str | None = None,
    scale_to_mm: float = 1.0,
    symmetries_discrete: Iterable[SymmetryDiscreteLike] = (),
    symmetries_continuous: Iterable[SymmetryContinuousLike] = (),
    decimate_faces: int | None = 5000,
    center: bool = True,
    face_parts: np.ndarray | None = None,
) -> Instrument:
    """Build an `Instrument` from an in-memory mesh (its arrays are copied and it is not
    modified; a texture image is shared, not copied).

    mesh: triangles with any trimesh visual; coordinates times `scale_to_mm` are mm.
    symmetries_*: in the returned object frame (mm, after centring), as in BOP models_info.
    decimate_faces: face budget of `render_mesh` (None: a plain copy of `mesh`).
    center: translate so the bbox centre is at the origin (BOP convention).
    face_parts: optional (F,) per-face material labels (see `PART_NAMES`).
    """
    if isinstance(obj_id, bool) or not isinstance(obj_id, int | np.integer) or obj_id < 1:
        raise InstrumentError(f"obj_id must be an integer >= 1, got {obj_id!r}")
    if decimate_faces is not None and int(decimate_faces) < 4:
        raise InstrumentError(f"decimate_faces must be >= 4 or None, got {decimate_faces}")
    if not isinstance(mesh, trimesh.Trimesh):
        raise InstrumentError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if not np.isfinite(scale_to_mm) or float(scale_to_mm) <= 0.0:
        raise InstrumentError(f"scale_to_mm must be finite and > 0, got {scale_to_mm}")
    label = source or f"memory:{name}"
    if len(mesh.vertices) == 0:
        raise InstrumentError(f"instrument mesh {label} is empty (no vertices)")
    if len(mesh.faces) == 0:
        raise InstrumentError(f"instrument mesh {label} has no faces (it is a point cloud)")
    _check_finite(mesh, label)
    m = _normalise_visual(copy_mesh(mesh))
    m.apply_scale(float(scale_to_mm))
    offset = np.zeros(3)
    if center:
        lo, hi = m.bounds
        offset = -(lo + hi) / 2.0
        m.apply_translation(offset)
    if face_parts is not None:
        face_parts = np.asarray(face_parts, dtype=np.uint8).copy()
        if face_parts.shape != (len(m.faces),):
            raise InstrumentError(
                f"face_parts must have shape ({len(m.faces)},), got {face_parts.shape}"
            )
    if decimate_faces is not None and len(m.faces) > int(decimate_faces):
        render, src_face = decimate_mesh(m, int(decimate_faces))
        render_parts = None if face_parts is None else face_parts[src_face]
    else:
        render = copy_mesh(m)
        render_parts = None if face_parts is None else face_parts.copy()
    info = compute_model_info(m, symmetries_discrete, symmetries_continuous)
    return Instrument(
        obj_id=int(obj_id),
        name=str(name),
        mesh=m,
        render_mesh=render,
        info=info,
        source=label,
        mesh_hash=compute_mesh_hash(m, render),
        face_parts=face_parts,
        render_face_parts=render_parts,
        source_offset_mm=(float(offset[0]), float(offset[1]), float(offset[2])),
    )


def load_instrument(
    path: str | os.PathLike[str],
    *,
    units: str,
    obj_id: int,
    name: str | None = None,
    symmetries_discrete: Iterable[SymmetryDiscreteLike] = (),
    symmetries_continuous: Iterable[SymmetryContinuousLike] = (),
    decimate_faces: int | None = 5000,
    center: bool = True,
) -> Instrument:
    """Load a CAD model file as an `Instrument` in mm.

    path: .obj (with .mtl/texture), .ply, .stl, .glb or .gltf.
    units: the file's length unit, "mm", "cm" or "m" (required: files do not say reliably).
    obj_id: BOP object id >= 1; name: defaults to the file stem.
    symmetries_*: (4, 4) transforms / `ContinuousSymmetry` or BOP dicts, in the returned object
        frame (mm, after centring; `Instrument.source_offset_mm` gives that shift).
    decimate_faces: face budget of `render_mesh`; center: BOP-centre the bbox.

    Raises `InstrumentError` (a ValueError) for a missing file, an unsupported extension, an
    unreadable or empty file, a point cloud and non-finite vertices; warns with
    `ImplausibleSizeWarning` when the largest extent is outside `PLAUSIBLE_EXTENT_MM`.
    """
    p = Path(path)
    try:
        scale = units_to_mm(units)
    except ValueError as e:
        raise InstrumentError(f"units: {e}") from None
    ext = p.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise InstrumentError(
            f"unsupported instrument mesh format {ext or '(no extension)'!r} for {p}; "
            f"supported: {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    if not p.is_file():
        raise InstrumentError(f"instrument mesh file not found: {p}")
    meshes = [_normalise_visual(m) for m in _read_meshes(p)]
    for m in meshes:
        _check_finite(m, p)
    mesh = _concatenate([_weld(m) for m in meshes])
    extents_mm = np.asarray(mesh.extents, dtype=np.float64) * scale
    lo, hi = PLAUSIBLE_EXTENT_MM
    if not lo <= float(extents_mm.max()) <= hi:
        warnings.warn(
            f"instrument mesh {p}: extents {np.round(extents_mm, 2).tolist()} mm with "
            f"units={units!r} (largest {extents_mm.max():.2f} mm) are implausible for a hand-held "
            f"instrument (expected {lo:g}-{hi:g} mm); check the units",
            ImplausibleSizeWarning,
            stacklevel=2,
        )
    return instrument_from_mesh(
        mesh,
        obj_id=obj_id,
        name=name if name is not None else p.stem,
        source=str(p),
        scale_to_mm=scale,
        symmetries_discrete=symmetries_discrete,
        symmetries_continuous=symmetries_continuous,
        decimate_faces=decimate_faces,
        center=center,
    )


def save_instrument_ply(instrument: Instrument, path: str | os.PathLike[str]) -> Path:
    """Write `instrument.mesh` as a BOP-style binary PLY in mm (x y z nx ny nz red green blue,
    plus texture_u texture_v and `comment TextureFile <stem>.png` beside it when textured;
    colours are then the texture sampled at the vertex UVs). Returns the PLY path."""
    p = Path(path)
    if p.suffix.lower() != ".ply":
        raise InstrumentError(f"save_instrument_ply needs a .ply path, got {p}")
    mesh = instrument.mesh
    v = np.asarray(mesh.vertices, dtype=np.float32)
    n = np.asarray(mesh.vertex_normals, dtype=np.float32)
    f = np.asarray(mesh.faces, dtype=np.int32)
    rgb = vertex_rgba(mesh)[:, :3]
    visual = mesh.visual
    image = (
        material_image(visual.material)
        if isinstance(visual, trimesh.visual.TextureVisuals) and visual.uv is not None
        else None
    )
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    header = ["ply", "format binary_little_endian 1.0", "comment created by toolsight"]
    safe_name = instrument.name.encode("ascii", "replace").decode("ascii").replace("\n", " ")
    header.append(f"comment obj_id {instrument.obj_id} name {safe_name} units mm")
    tex_name = None
    if image is not None:
        tex_name = p.stem + ".png"
        header.append(f"comment TextureFile {tex_name}")
        fields += [("texture_u", "f4"), ("texture_v", "f4")]
    header.append(f"element vertex {len(v)}")
    ply_types = {"f4": "float", "u1": "uchar"}
    header += [f"property {ply_types[t]} {name}" for name, t in fields]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    vert = np.empty(len(v), dtype=[(name, "<" + t) for name, t in fields])
    for j, axis in enumerate("xyz"):
        vert[axis] = v[:, j]
        vert["n" + axis] = n[:, j]
    for j, c in enumerate(("red", "green", "blue")):
        vert[c] = rgb[:, j]
    if tex_name is not None:
        uv = np.asarray(visual.uv, dtype=np.float32)  # type: ignore[union-attr]
        vert["texture_u"] = uv[:, 0]
        vert["texture_v"] = uv[:, 1]
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())
    if tex_name is not None and image is not None:
        image.convert("RGB").save(p.with_name(tex_name))
    return p


__all__ = [
    "ImplausibleSizeWarning",
    "InstrumentError",
    "PLAUSIBLE_EXTENT_MM",
    "SUPPORTED_EXTENSIONS",
    "compute_model_info",
    "instrument_from_mesh",
    "load_instrument",
    "mesh_diameter",
    "save_instrument_ply",
]
