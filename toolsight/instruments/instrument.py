"""`Instrument`: one registered CAD model (mesh in mm, BOP-centred) with its models_info."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np
import trimesh

from toolsight.instruments.model_info import ModelInfo, symmetry_transforms

#: Material classes of per-face part labels (`Instrument.face_parts` indexes this tuple).
PART_NAMES: tuple[str, ...] = ("steel", "satin", "grip", "dark")


@dataclass(frozen=True, eq=False)
class Instrument:
    """A registered instrument model. Treat the meshes as read-only: `mesh_hash` describes them.

    Attributes:
        obj_id: BOP object id (>= 1).
        name: human-readable name.
        mesh: full-resolution mesh, mm, BOP-centred (bbox centre at the origin). Its visual is
            either `TextureVisuals` (UVs + `SimpleMaterial` with an RGB PIL `image`) or
            `ColorVisuals` with (V, 4) uint8 vertex colours.
        render_mesh: decimated copy for fast rendering (<= the decimation target faces), same
            frame and, as far as practical, the same visual kind (texture stays texture).
        info: BOP models_info (diameter, bbox, symmetries) in the object frame, mm.
        source: file path the mesh came from, or "bundled:<name>" / "memory:<name>".
        mesh_hash: sha256 hex digest of vertices, faces and visual data of `mesh` and
            `render_mesh`; stable across runs, meant as a template-cache key.
        face_parts: (F,) uint8 material class per face of `mesh` (index into `PART_NAMES`),
            or None when unknown (loaded files).
        render_face_parts: (F_render,) uint8, the same for `render_mesh`, or None.
        source_offset_mm: (3,) translation applied after scaling to mm:
            x_obj = x_file * units_to_mm(units) + source_offset_mm.
    """

    obj_id: int
    name: str
    mesh: trimesh.Trimesh
    render_mesh: trimesh.Trimesh
    info: ModelInfo
    source: str
    mesh_hash: str
    face_parts: np.ndarray | None = None
    render_face_parts: np.ndarray | None = None
    source_offset_mm: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        if int(self.obj_id) < 1:
            raise ValueError(f"obj_id must be >= 1, got {self.obj_id}")
        if self.face_parts is not None and len(self.face_parts) != len(self.mesh.faces):
            raise ValueError(
                f"face_parts must have one entry per mesh face ({len(self.mesh.faces)}), "
                f"got {len(self.face_parts)}"
            )
        if self.render_face_parts is not None and len(self.render_face_parts) != len(
            self.render_mesh.faces
        ):
            raise ValueError(
                f"render_face_parts must have one entry per render_mesh face "
                f"({len(self.render_mesh.faces)}), got {len(self.render_face_parts)}"
            )

    @property
    def vertices(self) -> np.ndarray:
        """(V, 3) float64, mm, object frame (a copy)."""
        return np.array(self.mesh.vertices, dtype=np.float64)

    @property
    def diameter(self) -> float:
        """Max distance between two model vertices, mm."""
        return float(self.info.diameter)

    @property
    def render_key(self) -> str:
        """The name of this model's `render_mesh` in a renderer (`Renderer.add_mesh`): its
        obj_id and mesh hash, so that two versions of one instrument never share a mesh."""
        return f"obj{self.obj_id}:{self.mesh_hash[:16]}"

    def points(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """`n` points sampled uniformly (by area) on the surface: (n, 3) float64, mm."""
        return self.points_with_normals(n, rng)[0]

    def points_with_normals(
        self, n: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Area-uniform surface samples and their face normals: ((n, 3) mm, (n, 3) unit)."""
        return sample_surface(self.mesh, n, rng)

    def symmetries(self, max_step: float = 0.01) -> np.ndarray:
        """(K, 4, 4) float64 symmetry transforms, identity first (continuous ones discretised so
        a point at the model radius moves at most `max_step * diameter` per step)."""
        return symmetry_transforms(self.info, max_step)


def sample_surface(
    mesh: trimesh.Trimesh, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform samples on `mesh`: ((n, 3) float64 points, (n, 3) float64 face normals)."""
    if int(n) < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    if len(tri) == 0:
        raise ValueError("mesh has no faces to sample")
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    total = float(area.sum())
    p = area / total if total > 0 else np.full(len(area), 1.0 / len(area))
    face = rng.choice(len(tri), size=int(n), p=p)
    r = rng.random((int(n), 2))
    flip = r.sum(axis=1) > 1.0
    r[flip] = 1.0 - r[flip]
    t = tri[face]
    pts = t[:, 0] + r[:, :1] * (t[:, 1] - t[:, 0]) + r[:, 1:] * (t[:, 2] - t[:, 0])
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[face]
    return pts, normals


def _update_array(h: hashlib._Hash, tag: str, arr: np.ndarray) -> None:
    arr = np.ascontiguousarray(arr)
    h.update(f"{tag}:{arr.dtype.str}:{arr.shape};".encode())
    h.update(arr.tobytes())


def _update_mesh(h: hashlib._Hash, mesh: trimesh.Trimesh, images: dict[int, bytes]) -> None:
    # Rounding (and `+ 0.0`, which turns -0.0 into 0.0) keeps the hash stable against
    # last-bit differences in the float maths that built the mesh.
    _update_array(h, "v", np.round(np.asarray(mesh.vertices, dtype=np.float64), 6) + 0.0)
    _update_array(h, "f", np.asarray(mesh.faces, dtype=np.int64))
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        h.update(b"texture;")
        if visual.uv is not None:
            _update_array(h, "uv", np.round(np.asarray(visual.uv, dtype=np.float64), 7) + 0.0)
        image = getattr(visual.material, "image", None)
        if image is not None:
            if id(image) not in images:  # mesh and render_mesh usually share one image
                images[id(image)] = hashlib.sha256(np.asarray(image).tobytes()).digest()
            h.update(f"img:{image.mode}:{image.size};".encode())
            h.update(images[id(image)])
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
        _update_array(h, "vc", np.asarray(visual.vertex_colors, dtype=np.uint8))
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "face":
        _update_array(h, "fc", np.asarray(visual.face_colors, dtype=np.uint8))
    else:
        h.update(b"novisual;")


def compute_mesh_hash(mesh: trimesh.Trimesh, render_mesh: trimesh.Trimesh | None = None) -> str:
    """sha256 hex digest of the geometry and visual data of `mesh` (and `render_mesh`)."""
    h = hashlib.sha256(b"toolsight-mesh-v1;")
    images: dict[int, bytes] = {}
    _update_mesh(h, mesh, images)
    if render_mesh is not None:
        h.update(b"render;")
        _update_mesh(h, render_mesh, images)
    return h.hexdigest()
