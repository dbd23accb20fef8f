"""Mesh helpers for instruments: closest points, texture sampling, visual baking, decimation."""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

#: Vertex colour for meshes that come without any colour (light steel grey, RGBA).
DEFAULT_RGBA: tuple[int, int, int, int] = (180, 182, 186, 255)


def copy_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Copy of the vertex/face/UV/colour arrays; a texture material (and its image) is shared,
    not duplicated (treat it as read-only)."""
    visual = mesh.visual
    v = np.array(mesh.vertices, dtype=np.float64)
    f = np.array(mesh.faces, dtype=np.int64)
    if isinstance(visual, trimesh.visual.TextureVisuals) and visual.uv is not None:
        tex = trimesh.visual.TextureVisuals(uv=np.array(visual.uv), material=visual.material)
        return trimesh.Trimesh(v, f, visual=tex, process=False)
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
        return trimesh.Trimesh(v, f, vertex_colors=np.array(visual.vertex_colors), process=False)
    return mesh.copy()


def sample_texture(image: Image.Image | np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup with wrap-around, trimesh/OpenGL UV convention (v = 0 at the
    bottom row). image: PIL image or (H, W, C) uint8; uv: (N, 2) float. Returns (N, 4) uint8."""
    arr = np.asarray(image.convert("RGBA") if isinstance(image, Image.Image) else image)
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.shape[2] == 3:
        arr = np.concatenate([arr, np.full(arr.shape[:2] + (1,), 255, arr.dtype)], axis=2)
    h, w = arr.shape[:2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    # texel centres at (i + 0.5) / size
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0i = x0.astype(np.int64) % w
    y0i = y0.astype(np.int64) % h
    x1i = (x0i + 1) % w
    y1i = (y0i + 1) % h
    a = arr.astype(np.float64)
    c = (
        a[y0i, x0i] * (1 - fx) * (1 - fy)
        + a[y0i, x1i] * fx * (1 - fy)
        + a[y1i, x0i] * (1 - fx) * fy
        + a[y1i, x1i] * fx * fy
    )
    return np.clip(np.round(c), 0, 255).astype(np.uint8)


def material_image(material: object) -> Image.Image | None:
    """The colour texture of a trimesh material (Simple `image` or PBR `baseColorTexture`)."""
    for attr in ("image", "baseColorTexture"):
        img = getattr(material, attr, None)
        if isinstance(img, Image.Image):
            return img
    return None


def material_rgba(material: object) -> np.ndarray:
    """(4,) float64 in [0, 1]: the material's base colour factor (white when unknown)."""
    for attr in ("baseColorFactor", "diffuse", "main_color"):
        c = getattr(material, attr, None)
        if c is not None:
            c = np.asarray(c, dtype=np.float64).reshape(-1)
            if c.size >= 3:
                c = np.concatenate([c[:3], c[3:4] if c.size > 3 else [255.0]])
                return c / 255.0 if c.max() > 1.0 else c
    return np.ones(4)


def vertex_rgba(mesh: trimesh.Trimesh) -> np.ndarray:
    """(V, 4) uint8 vertex colours of any visual: textures sampled bilinearly at the vertex
    UVs (times the material colour), face colours averaged, none -> `DEFAULT_RGBA`."""
    visual = mesh.visual
    n = len(mesh.vertices)
    if isinstance(visual, trimesh.visual.TextureVisuals):
        image = material_image(visual.material)
        factor = material_rgba(visual.material)
        if image is not None and visual.uv is not None and len(visual.uv) == n:
            c = sample_texture(image, np.asarray(visual.uv)).astype(np.float64)
            # SimpleMaterial.diffuse is a lighting coefficient, not a tint, for textured OBJs
            if not isinstance(visual.material, trimesh.visual.material.SimpleMaterial):
                c = c * factor[None, :]
            return np.clip(np.round(c), 0, 255).astype(np.uint8)
        rgba = np.clip(np.round(factor * 255.0), 0, 255).astype(np.uint8)
        return np.tile(rgba, (n, 1))
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.defined:
        return np.asarray(visual.vertex_colors, dtype=np.uint8)[:, :4].copy()
    return np.tile(np.array(DEFAULT_RGBA, dtype=np.uint8), (n, 1))


class ProbeTree:
    """KD-tree over probe points of triangles (F, 3, 3): every centroid, plus a barycentric
    grid on triangles much larger than the median, so a nearby large triangle is not missed."""

    def __init__(self, triangles: np.ndarray) -> None:
        tri = np.asarray(triangles, dtype=np.float64)
        edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
        med = max(float(np.median(edge)), 1e-12)
        level = np.clip(np.ceil(edge / (2.0 * med)), 1, 8).astype(np.int64)
        pts = [tri.mean(axis=1)]
        owner = [np.arange(len(tri), dtype=np.int64)]
        for m in range(2, 9):
            sel = np.flatnonzero(level == m)
            if len(sel) == 0:
                continue
            i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
            keep = i + j <= m
            w = np.stack([i[keep], j[keep], m - i[keep] - j[keep]], axis=1) / m  # (G, 3)
            w = 0.9 * w + 0.1 / 3.0  # pull the grid slightly inside the triangle
            pts.append(np.einsum("gk,fkj->fgj", w, tri[sel]).reshape(-1, 3))
            owner.append(np.repeat(sel, len(w)))
        self.owner = np.concatenate(owner)
        self.tree = cKDTree(np.concatenate(pts), balanced_tree=False, compact_nodes=False)


def closest_points(
    triangles: np.ndarray, points: np.ndarray, k: int = 16, tree: ProbeTree | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Approximate closest surface points: candidate triangles are the owners of the k nearest
    probe points (`ProbeTree`); the closest point on each candidate is exact.

    triangles: (F, 3, 3) float64; points: (N, 3) float64.
    Returns (closest (N, 3), face index (N,) int64, barycentric (N, 3)).
    """
    tri = np.asarray(triangles, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if tree is None:
        tree = ProbeTree(tri)
    k = int(min(k, len(tree.owner)))
    _, idx = tree.tree.query(pts, k=k)
    cand = tree.owner[np.asarray(idx, dtype=np.int64).reshape(len(pts), k)]
    t = tri[cand]  # (N, k, 3, 3)
    q, bary = _closest_on_triangles(t, np.broadcast_to(pts[:, None, :], cand.shape + (3,)))
    d = np.linalg.norm(q - pts[:, None, :], axis=2)
    best = np.argmin(d, axis=1)
    rows = np.arange(len(pts))
    return q[rows, best], cand[rows, best], bary[rows, best]


def _closest_on_triangles(tri: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on triangles tri (..., 3, 3) to points p (..., 3), with barycentrics."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    bary = barycentric(tri, p)
    inside = np.all(bary >= 0.0, axis=-1)
    best_q = np.einsum("...i,...ij->...j", bary, tri)
    best_d = np.where(inside, np.linalg.norm(best_q - p, axis=-1), np.inf)
    best_bary = np.where(inside[..., None], bary, 0.0)
    for i, (s, e) in enumerate(((a, b), (b, c), (c, a))):
        se = e - s
        den = np.maximum(np.einsum("...j,...j->...", se, se), 1e-300)
        tt = np.clip(np.einsum("...j,...j->...", p - s, se) / den, 0.0, 1.0)
        q = s + tt[..., None] * se
        d = np.linalg.norm(q - p, axis=-1)
        better = d < best_d
        bb = np.zeros(bary.shape)
        bb[..., i] = 1.0 - tt
        bb[..., (i + 1) % 3] = tt
        best_q = np.where(better[..., None], q, best_q)
        best_bary = np.where(better[..., None], bb, best_bary)
        best_d = np.where(better, d, best_d)
    return best_q, best_bary


def barycentric(tri: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (..., 3) of p (..., 3) projected onto the planes of tri
    (..., 3, 3); values outside [0, 1] mean the projection lies outside (extrapolation)."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("...j,...j->...", v0, v0)
    d01 = np.einsum("...j,...j->...", v0, v1)
    d11 = np.einsum("...j,...j->...", v1, v1)
    d20 = np.einsum("...j,...j->...", v2, v0)
    d21 = np.einsum("...j,...j->...", v2, v1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-300
    den = np.where(ok, den, 1.0)
    v = np.where(ok, (d11 * d20 - d01 * d21) / den, 1.0 / 3.0)
    w = np.where(ok, (d00 * d21 - d01 * d20) / den, 1.0 / 3.0)
    return np.stack([1.0 - v - w, v, w], axis=-1)


def _cluster_decimate(
    vertices: np.ndarray, faces: np.ndarray, target_faces: int
) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a grid whose cell size is bisected until <= target_faces remain."""
    lo_v = vertices.min(axis=0)
    ext = float(np.max(vertices.max(axis=0) - lo_v))

    def run(cell: float) -> tuple[np.ndarray, np.ndarray]:
        keys = np.floor((vertices - lo_v) / cell).astype(np.int64)
        _, inv = np.unique(keys, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        n_cells = int(inv.max()) + 1
        counts = np.bincount(inv, minlength=n_cells).astype(np.float64)
        new_v = (
            np.stack(
                [np.bincount(inv, weights=vertices[:, j], minlength=n_cells) for j in range(3)],
                axis=1,
            )
            / counts[:, None]
        )
        f = inv[faces]
        good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
        f = f[good]
        # drop duplicate faces regardless of winding, keep the first
        _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
        f = f[np.sort(first)]
        used = np.unique(f)
        remap = np.full(n_cells, -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        return new_v[used], remap[f]

    hi, lo = ext, ext * 1e-4
    best = run(hi)
    for _ in range(30):
        mid = np.sqrt(hi * lo)
        v, f = run(mid)
        if len(f) <= target_faces:
            hi, best = mid, (v, f)
        else:
            lo = mid
        if hi / lo < 1.02:
            break
    return best


def decimate_geometry(
    vertices: np.ndarray, faces: np.ndarray, target_faces: int
) -> tuple[np.ndarray, np.ndarray, str]:
    """Decimate to at most `target_faces` faces: quadric edge collapse with the
    `fast-simplification` package (what trimesh's `simplify_quadric_decimation` wraps) when it
    is installed, else (or if it cannot reach the target) grid vertex clustering.
    Returns (V', F', method) with method "quadric" or "cluster"."""
    method = "quadric"
    try:
        import fast_simplification
    except ImportError:
        v, f = _cluster_decimate(vertices, faces, target_faces)
        return v, f, "cluster"
    v, f = fast_simplification.simplify(
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int64),
        target_count=int(target_faces),
    )
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f, dtype=np.int64)
    if len(f) > target_faces or len(f) == 0:
        v, f = _cluster_decimate(vertices, faces, target_faces)
        method = "cluster"
    return v, f, method


def decimate_mesh(mesh: trimesh.Trimesh, target_faces: int) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Decimated copy of `mesh` with at most `target_faces` faces and its visual carried over.

    Geometry is decimated with vertices welded by position (so UV seams do not split it), then:
    vertex colours are interpolated at each new vertex's closest source point; textures keep
    the same material/image and each new corner gets the UV of its closest source point, where
    corners whose closest points lie in different UV charts take the UV extrapolated from the
    chart under the face centroid (faces are split at UV seams, welded elsewhere).
    Returns (mesh, (F',) int64 index of the source face under each new face's centroid).
    """
    if int(target_faces) < 4:
        raise ValueError(f"decimate target_faces must be >= 4, got {target_faces}")
    src_v = np.asarray(mesh.vertices, dtype=np.float64)
    src_f = np.asarray(mesh.faces, dtype=np.int64)
    welded = trimesh.Trimesh(src_v, src_f, process=False)
    welded.merge_vertices(merge_tex=True, merge_norm=True)
    v, f, _ = decimate_geometry(
        np.asarray(welded.vertices), np.asarray(welded.faces), int(target_faces)
    )
    tri = src_v[src_f]
    tree = ProbeTree(tri)
    centroids = v[f].mean(axis=1)
    _, face_of_centroid, _ = closest_points(tri, centroids, tree=tree)
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals) and visual.uv is not None:
        uv_src = np.asarray(visual.uv, dtype=np.float64)
        face_uv = uv_src[src_f]  # (F, 3, 2)
        chart = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(src_f))
        corners = v[f].reshape(-1, 3)
        _, fc, bc = closest_points(tri, corners, tree=tree)
        uv_c = np.einsum("ni,nij->nj", bc, face_uv[fc]).reshape(-1, 3, 2)
        fc = fc.reshape(-1, 3)
        ref = face_of_centroid
        same = chart[fc] == chart[ref][:, None]
        if not np.all(same):
            b_ext = barycentric(tri[ref][:, None, :, :], v[f])  # (F', 3, 3)
            uv_ext = np.einsum("fci,fij->fcj", b_ext, face_uv[ref])
            uv_c = np.where(same[..., None], uv_c, uv_ext)
        new = trimesh.Trimesh(
            vertices=v[f].reshape(-1, 3),
            faces=np.arange(3 * len(f), dtype=np.int64).reshape(-1, 3),
            visual=trimesh.visual.TextureVisuals(uv=uv_c.reshape(-1, 2), material=visual.material),
            process=False,
        )
        new.merge_vertices()
    else:
        colors = vertex_rgba(mesh).astype(np.float64)
        _, fv, bv = closest_points(tri, v, tree=tree)
        c = np.einsum("ni,nij->nj", bv, colors[src_f[fv]])
        new = trimesh.Trimesh(
            vertices=v,
            faces=f,
            vertex_colors=np.clip(np.round(c), 0, 255).astype(np.uint8),
            process=False,
        )
    return new, face_of_centroid
