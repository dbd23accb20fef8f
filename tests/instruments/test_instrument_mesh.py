"""`Instrument` helpers and the mesh utilities behind loading and decimation."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from toolsight.instruments import (
    compute_mesh_hash,
    decimate_mesh,
    instrument_from_mesh,
    sample_texture,
)
from toolsight.instruments._meshops import _closest_on_triangles, closest_points


def _bumpy_mesh(seed: int = 0) -> trimesh.Trimesh:
    rng = np.random.default_rng(seed)
    s = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
    v = s.vertices * rng.uniform(0.7, 1.3, (len(s.vertices), 1))
    return trimesh.Trimesh(v * (1.5, 1.0, 0.6), s.faces, process=False)


def test_points_lie_on_the_surface_and_follow_the_rng() -> None:
    inst = instrument_from_mesh(_bumpy_mesh(), obj_id=1, name="bumpy")
    pts = inst.points(500, np.random.default_rng(3))
    assert pts.shape == (500, 3) and pts.dtype == np.float64
    _, face, bary = closest_points(inst.mesh.triangles, pts)
    q = np.einsum("ni,nij->nj", bary, inst.mesh.triangles[face])
    assert np.abs(q - pts).max() < 1e-9
    np.testing.assert_array_equal(pts, inst.points(500, np.random.default_rng(3)))
    p2, n2 = inst.points_with_normals(200, np.random.default_rng(4))
    np.testing.assert_allclose(np.linalg.norm(n2, axis=1), 1.0)
    with pytest.raises(ValueError, match="rng"):
        inst.points(5, 0)  # type: ignore[arg-type]
    # area-uniform: the fraction of samples per half matches the area fraction
    big = inst.points(40_000, np.random.default_rng(5))
    m = inst.mesh
    upper = m.triangles.mean(axis=1)[:, 0] > 0
    frac_area = m.area_faces[upper].sum() / m.area
    assert abs(np.mean(big[:, 0] > 0) - frac_area) < 0.03
    assert inst.vertices.shape == (len(m.vertices), 3)
    assert inst.diameter == inst.info.diameter


def test_closest_points_match_brute_force() -> None:
    mesh = _bumpy_mesh(1)
    tri = mesh.triangles
    rng = np.random.default_rng(6)
    q = rng.uniform(-70.0, 70.0, (300, 3))
    c, f, _ = closest_points(tri, q)
    bq, _ = _closest_on_triangles(
        np.broadcast_to(tri[None], (len(q),) + tri.shape),
        np.broadcast_to(q[:, None, :], (len(q), len(tri), 3)),
    )
    brute = np.linalg.norm(bq - q[:, None, :], axis=2).min(axis=1)
    np.testing.assert_allclose(np.linalg.norm(c - q, axis=1), brute, atol=1e-9)
    # the exact point-triangle step against dense samples of a single triangle
    t = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [2.0, 7.0, 0.0]])
    w = rng.dirichlet(np.ones(3), 200_000)
    samples = w @ t
    for p in rng.uniform(-8.0, 16.0, (20, 3)):
        qq, b = _closest_on_triangles(t[None], p[None])
        d = np.linalg.norm(qq[0] - p)
        assert d <= np.linalg.norm(samples - p, axis=1).min() + 1e-12
        assert d > np.linalg.norm(samples - p, axis=1).min() - 0.05
        np.testing.assert_allclose(b[0] @ t, qq[0], atol=1e-12)


def test_sample_texture_bilinear_and_orientation() -> None:
    img = np.zeros((2, 2, 3), np.uint8)
    img[0, 0] = (255, 0, 0)  # top-left (v = 1)
    img[1, 1] = (0, 0, 255)  # bottom-right (v = 0)
    pil = Image.fromarray(img)
    out = sample_texture(pil, np.array([[0.25, 0.75], [0.75, 0.25], [0.5, 0.5]]))
    np.testing.assert_array_equal(out[0], (255, 0, 0, 255))
    np.testing.assert_array_equal(out[1], (0, 0, 255, 255))
    np.testing.assert_array_equal(out[2], (64, 0, 64, 255))


def test_hash_changes_with_geometry_and_visual_only() -> None:
    a = _bumpy_mesh(2)
    a.visual = trimesh.visual.ColorVisuals(
        a, vertex_colors=np.tile((1, 2, 3, 255), (len(a.vertices), 1))
    )
    b = a.copy()
    assert compute_mesh_hash(a) == compute_mesh_hash(b)
    b.visual.vertex_colors = np.tile((1, 2, 4, 255), (len(a.vertices), 1))
    assert compute_mesh_hash(a) != compute_mesh_hash(b)
    c = a.copy()
    c.vertices[0] += 1e-3
    assert compute_mesh_hash(a) != compute_mesh_hash(c)
    d = a.copy()
    d.vertices[0] += 1e-9  # below the hash's 1e-6 mm rounding
    assert compute_mesh_hash(a) == compute_mesh_hash(d)
    i1 = instrument_from_mesh(a, obj_id=1, name="x")
    i2 = instrument_from_mesh(a, obj_id=7, name="y")
    assert i1.mesh_hash == i2.mesh_hash  # ids and names are not part of the appearance


def test_decimate_mesh_validates_and_maps_faces() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=30.0)
    with pytest.raises(ValueError, match="target_faces"):
        decimate_mesh(sphere, 2)
    out, src = decimate_mesh(sphere, 300)
    assert len(out.faces) <= 300 and src.shape == (len(out.faces),)
    # each new face's source face lies under it
    d = np.linalg.norm(out.triangles.mean(axis=1) - sphere.triangles[src].mean(axis=1), axis=1)
    assert d.max() < 10.0


def test_instrument_validates_part_labels() -> None:
    mesh = _bumpy_mesh(3)
    with pytest.raises(ValueError, match="face_parts"):
        instrument_from_mesh(mesh, obj_id=1, name="x", face_parts=np.zeros(3, np.uint8))
    inst = instrument_from_mesh(
        mesh, obj_id=1, name="x", face_parts=np.arange(len(mesh.faces)) % 2, decimate_faces=100
    )
    assert inst.face_parts is not None and inst.render_face_parts is not None
    assert len(inst.render_face_parts) == len(inst.render_mesh.faces) <= 100
