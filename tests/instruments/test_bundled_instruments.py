"""The bundled procedural instruments: set, sizes, texture, determinism, declared symmetries."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from tests.instruments.conftest import assert_atlas_mesh, assert_not_invariant
from toolsight.instruments import (
    BUNDLED_GRIP_RGB,
    BUNDLED_NAMES,
    PART_NAMES,
    STEEL_GRIP_RGB,
    Instrument,
    bundled_instrument,
    bundled_instruments,
    sample_texture,
)
from toolsight.instruments._meshops import closest_points
from toolsight.instruments.bundled import _build

# largest extent (mm) and thickness = smallest extent (mm) per instrument
SIZES_MM: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "drill": ((240.0, 280.0), (50.0, 80.0)),
    "screwdriver": ((190.0, 210.0), (20.0, 35.0)),
    "scalpel": ((140.0, 160.0), (2.0, 6.0)),
    "forceps": ((140.0, 160.0), (8.0, 16.0)),
    "needle_holder": ((150.0, 170.0), (4.0, 8.0)),
    "retractor": ((185.0, 215.0), (15.0, 40.0)),
    "awl": ((140.0, 160.0), (5.0, 12.0)),
    "towel_clamp": ((120.0, 140.0), (3.0, 7.0)),
}


@pytest.fixture(scope="module")
def instruments() -> list[Instrument]:
    return bundled_instruments()


def _surface_colors(inst: Instrument, n: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """n surface samples of inst.mesh: (points, colours (n, 3) int) read through the UVs."""
    m = inst.mesh
    area = m.area_faces / m.area_faces.sum()
    f = rng.choice(len(m.faces), n, p=area)
    w = rng.dirichlet(np.ones(3), n)
    pts = np.einsum("ni,nij->nj", w, m.triangles[f])
    uv = np.einsum("ni,nij->nj", w, m.visual.uv[m.faces[f]])
    return pts, sample_texture(m.visual.material.image, uv)[:, :3].astype(int)


def _colors_at(inst: Instrument, pts: np.ndarray) -> np.ndarray:
    """Texture colours (n, 3) int at the closest surface points of `pts`."""
    m = inst.mesh
    _, f, w = closest_points(m.triangles, pts)
    uv = np.einsum("ni,nij->nj", w, m.visual.uv[m.faces[f]])
    return sample_texture(m.visual.material.image, uv)[:, :3].astype(int)


def test_set_names_ids_and_textures(instruments: list[Instrument]) -> None:
    assert len(BUNDLED_NAMES) >= 8
    assert [i.name for i in instruments] == list(BUNDLED_NAMES)
    assert [i.obj_id for i in instruments] == list(range(1, len(BUNDLED_NAMES) + 1))
    for inst in instruments:
        assert_atlas_mesh(inst)
        assert inst.source == f"bundled:{inst.name}"
        assert inst.face_parts is not None and set(np.unique(inst.face_parts)) >= {
            PART_NAMES.index("steel") if inst.name != "drill" else PART_NAMES.index("satin"),
            PART_NAMES.index("grip"),
        }
        # every part is a closed, outward-oriented surface: positive volume
        assert inst.mesh.volume > 0.0, inst.name
    assert len({i.mesh_hash for i in instruments}) == len(instruments)


def test_sizes_are_realistic_and_bop_centred(instruments: list[Instrument]) -> None:
    for inst in instruments:
        ext = np.sort(inst.mesh.extents)
        (lo, hi), (tlo, thi) = SIZES_MM[inst.name]
        assert lo <= ext[2] <= hi, (inst.name, ext)
        assert tlo <= ext[0] <= thi, (inst.name, ext)
        np.testing.assert_allclose(inst.mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
        np.testing.assert_allclose(inst.info.size_xyz, inst.mesh.extents)
        assert inst.info.diameter >= ext[2]
    drill = instruments[BUNDLED_NAMES.index("drill")]
    sx, sy, sz = drill.mesh.extents
    assert sx > 240 and sz > 140 and sy > 50  # bulky pistol with an 80 mm bit
    awl = instruments[BUNDLED_NAMES.index("awl")]
    assert max(awl.mesh.extents[1:]) < 12.0  # thin needle-like probe


def test_grip_faces_show_grip_colour_and_steel_style_is_grey() -> None:
    grip = PART_NAMES.index("grip")
    for name in ("screwdriver", "needle_holder"):
        for style, rgb in (("normal", BUNDLED_GRIP_RGB[name]), ("steel", STEEL_GRIP_RGB)):
            inst = bundled_instrument(name, style=style)
            m = inst.mesh
            assert inst.face_parts is not None
            f = np.flatnonzero(inst.face_parts == grip)
            uv = m.visual.uv[m.faces[f]].mean(axis=1)
            col = sample_texture(m.visual.material.image, uv)[:, :3].astype(float)
            np.testing.assert_allclose(np.median(col, axis=0), rgb, atol=25)
    normal = bundled_instrument("forceps")
    steel = bundled_instrument("forceps", style="steel")
    custom = bundled_instrument("forceps", style="steel", grip_rgb=(250, 0, 0))
    np.testing.assert_array_equal(normal.mesh.vertices, steel.mesh.vertices)
    np.testing.assert_array_equal(normal.mesh.visual.uv, steel.mesh.visual.uv)
    assert len({normal.mesh_hash, steel.mesh_hash, custom.mesh_hash}) == 3
    assert custom.source.startswith("bundled:forceps?style=steel")
    with pytest.raises(ValueError, match="name must be one of"):
        bundled_instrument("scissors")
    with pytest.raises(ValueError, match="style"):
        bundled_instrument("forceps", style="shiny")
    with pytest.raises(ValueError, match="grip_rgb"):
        bundled_instrument("forceps", grip_rgb=(300, 0, 0))


def test_build_is_deterministic_and_copies_are_independent() -> None:
    fresh = [_build.__wrapped__("towel_clamp", "normal", None, 5000) for _ in range(2)]
    assert fresh[0].mesh_hash == fresh[1].mesh_hash
    assert fresh[0].mesh_hash == bundled_instrument("towel_clamp").mesh_hash
    a = bundled_instrument("awl")
    a.mesh.vertices += 10.0  # a caller mutating its copy must not touch the cache
    b = bundled_instrument("awl")
    np.testing.assert_allclose(b.mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
    assert bundled_instrument("awl", obj_id=42).obj_id == 42


def test_hash_is_stable_across_processes() -> None:
    code = (
        "from toolsight.instruments import bundled_instrument;"
        "print(bundled_instrument('scalpel').mesh_hash)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == bundled_instrument("scalpel").mesh_hash


def test_screwdriver_is_really_rotationally_symmetric() -> None:
    inst = bundled_instrument("screwdriver")
    assert inst.info.symmetries_continuous
    sym = inst.info.symmetries_continuous[0]
    axis, offset = np.asarray(sym.axis), np.asarray(sym.offset)
    rng = np.random.default_rng(11)
    # ~20 samples / mm^2: a point on the surface has a sample within 0.5 mm (P(miss) ~ 1e-7)
    dense = inst.points(int(20 * inst.mesh.area), rng)
    tree = cKDTree(dense)
    v = inst.vertices
    angle = rng.uniform(0.2, 2 * np.pi - 0.2)
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    d, _ = tree.query((v - offset) @ R.T + offset)
    assert d.max() < 0.5
    # the texture is symmetric too: colours at rotated surface points are unchanged
    pts, col = _surface_colors(inst, 2000, rng)
    col_rot = _colors_at(inst, (pts - offset) @ R.T + offset)
    assert np.mean(np.abs(col_rot - col)) < 2.0
    # control: a rotation about a perpendicular axis does not map the model onto itself
    R = Rotation.from_rotvec(np.array([0.0, 1.0, 0.0]) * 0.3).as_matrix()
    d, _ = tree.query(v @ R.T)
    assert d.max() > 5.0
    # control: the awl's round handle is geometrically symmetric but its knurl texture is not
    awl = bundled_instrument("awl")
    pts, col = _surface_colors(awl, 2000, rng)
    handle = pts[:, 0] < awl.mesh.bounds[0, 0] + 60.0
    R = Rotation.from_rotvec(np.array([1.0, 0.0, 0.0]) * 1.0).as_matrix()
    col_rot = _colors_at(awl, pts[handle] @ R.T)
    assert np.mean(np.abs(col_rot - col[handle])) > 4.0


@pytest.mark.parametrize("name", ["forceps", "needle_holder", "towel_clamp"])
def test_declared_discrete_symmetries_are_exact(name: str) -> None:
    inst = bundled_instrument(name)
    assert len(inst.info.symmetries_discrete) == 1
    S = inst.info.symmetries_discrete[0]
    v = inst.vertices
    moved = v @ S[:3, :3].T + S[:3, 3]
    tree = cKDTree(v)
    d, _ = tree.query(moved)
    assert d.max() < 1e-6
    pts, col = _surface_colors(inst, 3000, np.random.default_rng(2))
    col_sym = _colors_at(inst, pts @ S[:3, :3].T + S[:3, 3])
    assert np.mean(np.abs(col_sym - col)) < 1.0
    syms = inst.symmetries()
    assert syms.shape == (2, 4, 4)


def test_asymmetric_instruments_declare_no_symmetry(instruments: list[Instrument]) -> None:
    for inst in instruments:
        if inst.name in ("drill", "scalpel", "retractor", "awl"):
            assert not inst.info.is_symmetric, inst.name
            # really not symmetric under the clamps' symmetry
            assert_not_invariant(inst, [np.diag([1.0, -1.0, -1.0])])


def test_decimated_bundled_render_mesh_keeps_texture_and_parts() -> None:
    inst = bundled_instrument("drill", decimate_faces=1200)
    r = inst.render_mesh
    assert len(r.faces) <= 1200
    assert isinstance(r.visual, trimesh.visual.TextureVisuals)
    assert r.visual.material is not None
    np.testing.assert_allclose(r.extents, inst.mesh.extents, rtol=0.03)
    # colours of the decimated mesh (via its UVs) match the full mesh at the same places
    uv = r.visual.uv[r.faces].mean(axis=1)
    col = sample_texture(r.visual.material.image, uv)[:, :3].astype(int)
    ref = _colors_at(inst, r.triangles.mean(axis=1))
    assert np.median(np.abs(col - ref).max(axis=1)) < 15
    assert inst.render_face_parts is not None and len(inst.render_face_parts) == len(r.faces)
    grip = inst.render_face_parts == PART_NAMES.index("grip")
    assert grip.any()
    np.testing.assert_allclose(np.median(col[grip], axis=0), BUNDLED_GRIP_RGB["drill"], atol=30)
