"""The domain-"or" designs (obj_ids 21..26): valid closed meshes, sizes, diameters, declared
symmetries (exact) and undeclared ones (absent), the model and scene looks, frozen hashes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from tests.instruments.conftest import AXIS_TURNS, assert_not_invariant
from toolsight.instruments import ALL_NAMES, PART_NAMES, Instrument
from toolsight.instruments.or_set import (
    OR_FIRST_OBJ_ID,
    OR_NAMES,
    OR_TILE_RGB,
    or_instrument,
    or_instruments,
    or_obj_id,
)

# mesh_hash of the model look (decimate_faces=5000): the designs are frozen once figures on
# domain "or" have been reported (benchmarks compare across runs).
OR_HASHES: dict[str, str] = {
    "power_driver": "e50b8d2ca1625b8bc62ff8fa468611810d2b282b3af1a1181961b52e9cb60181",
    "mayo_scissors": "3fcefbe441e0f6da9dd2dc69321f5efcb91d3c4dfaea6b78038050b1345cb729",
    "reduction_clamp": "97ed73996337d573da3fbeee3a7910807eccdbd5e7a25c7e3b0ad0992b16757f",
    "open_wrench": "b7ec5ebb7ff26b73c9c269df2001f4277b99f29196387067eea7e39bde809ff8",
    "hohmann_retractor": "6168ab461e622ed12275992e05e7f3b80642eb7b7c953cf3ca8e9172db30d05a",
    "bone_mallet": "5d0c663cb6870eff0e5df9cdd75859100b1f88309efff008b787f396952ecafb",
}

# the power driver's decimated mesh on another machine of the CI kind (Intel Xeon @ 2.60GHz, numpy
# dispatching AVX512_ICL): the same code builds other bytes there (checked 2026-12-22 with bb0c394
# and the current tree); the other designs are identical
OR_HASHES_OTHER_CPU: dict[str, str] = {
    "power_driver": "e2e927e06c793a44e7c9245463a56057e6c2c797c4195ec8b18535ebea054617",
}

# sorted extents (mm): thickness, middle, length
SIZES_MM: dict[str, tuple[tuple[float, float], ...]] = {
    "power_driver": ((65.0, 90.0), (200.0, 250.0), (230.0, 270.0)),
    "mayo_scissors": ((6.0, 11.0), (70.0, 100.0), (150.0, 175.0)),
    "reduction_clamp": ((9.0, 14.0), (75.0, 100.0), (190.0, 215.0)),
    "open_wrench": ((5.0, 6.5), (35.0, 45.0), (160.0, 185.0)),
    "hohmann_retractor": ((30.0, 55.0), (35.0, 55.0), (225.0, 250.0)),
    "bone_mallet": ((35.0, 45.0), (110.0, 130.0), (240.0, 260.0)),
}
SYMMETRIC = {"reduction_clamp", "bone_mallet"}
_R_X_PI = np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def designs() -> list[Instrument]:
    return or_instruments()


def test_names_ids_and_hashes(designs: list[Instrument]) -> None:
    assert len(OR_NAMES) >= 5 and not set(OR_NAMES) & set(ALL_NAMES)
    assert [i.name for i in designs] == list(OR_NAMES)
    ids = [i.obj_id for i in designs]
    assert ids == list(range(OR_FIRST_OBJ_ID, OR_FIRST_OBJ_ID + len(OR_NAMES)))
    assert min(ids) > len(ALL_NAMES)  # apart from the bundled obj_ids
    assert [or_obj_id(n) for n in OR_NAMES] == ids
    for i in designs:
        assert i.mesh_hash in {OR_HASHES[i.name], OR_HASHES_OTHER_CPU.get(i.name)}, i.name
    assert all(i.source == f"or:{i.name}" for i in designs)
    with pytest.raises(ValueError, match="name must be one of power_driver"):
        or_instrument("drill")
    with pytest.raises(ValueError, match="look must be one of model, scene"):
        or_instrument("open_wrench", look="shiny")


def test_parts_are_closed_outward_meshes(designs: list[Instrument]) -> None:
    for inst in designs:
        welded = trimesh.Trimesh(inst.mesh.vertices, inst.mesh.faces, process=True)
        parts = welded.split(only_watertight=False)
        assert len(parts) >= 3, inst.name
        for p in parts:
            assert p.is_watertight and p.is_winding_consistent, inst.name
            assert p.volume > 0.0, inst.name  # outward normals
        assert len(inst.render_mesh.faces) <= 5000
        assert inst.face_parts is not None and inst.render_face_parts is not None
        assert PART_NAMES.index("steel") in set(np.unique(inst.face_parts)), inst.name


def test_sizes_diameters_and_bop_centring(designs: list[Instrument]) -> None:
    for inst in designs:
        ext = np.sort(inst.mesh.extents)
        for (lo, hi), e in zip(SIZES_MM[inst.name], ext, strict=True):
            assert lo <= e <= hi, (inst.name, ext)
        np.testing.assert_allclose(inst.mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
        np.testing.assert_allclose(inst.info.size_xyz, inst.mesh.extents)
        v = inst.vertices
        hull = np.asarray(trimesh.convex.convex_hull(v).vertices)
        d = np.linalg.norm(hull[:, None] - hull[None], axis=2).max()
        assert inst.info.diameter == pytest.approx(d, rel=1e-6), inst.name
        assert ext[2] <= inst.diameter <= np.linalg.norm(ext) + 1e-6
        assert 150.0 <= inst.diameter <= 320.0, inst.name


@pytest.mark.parametrize("name", OR_NAMES)
def test_declared_symmetries_are_exact_and_others_absent(name: str) -> None:
    inst = or_instrument(name)
    v = inst.vertices
    tree = cKDTree(v)
    uv = np.asarray(inst.mesh.visual.uv)
    if name in SYMMETRIC:
        assert len(inst.info.symmetries_discrete) == 1
        S = np.asarray(inst.info.symmetries_discrete[0])
        np.testing.assert_allclose(S, _R_X_PI)
        d, j = tree.query(v @ S[:3, :3].T + S[:3, 3], k=8)
        assert d[:, 0].max() < 1e-6  # geometry maps onto itself ...
        # ... and texture too: some vertex at each mapped position has the same UV
        same_uv = np.all(np.abs(uv[j] - uv[:, None, :]) < 1e-9, axis=2) & (d < 1e-6)
        assert same_uv.any(axis=1).all()
        assert inst.symmetries().shape == (2, 4, 4)
    else:
        assert not inst.info.is_symmetric
        assert inst.symmetries().shape == (1, 4, 4)
    declared = _R_X_PI[:3, :3] if name in SYMMETRIC else None
    assert_not_invariant(
        inst, [R for R in AXIS_TURNS if declared is None or not np.allclose(R, declared, atol=1e-9)]
    )


def test_scene_look_adds_reflections_to_the_steel_only() -> None:
    steel, satin = PART_NAMES.index("steel"), PART_NAMES.index("satin")
    for name in ("power_driver", "bone_mallet"):
        model = or_instrument(name)
        scene = or_instrument(name, look="scene")
        np.testing.assert_array_equal(model.mesh.vertices, scene.mesh.vertices)
        np.testing.assert_array_equal(model.render_mesh.faces, scene.render_mesh.faces)
        np.testing.assert_array_equal(model.mesh.visual.uv, scene.mesh.visual.uv)
        assert model.mesh_hash != scene.mesh_hash and scene.source.endswith("?look=scene")
        a = np.asarray(model.mesh.visual.material.image, np.float32)
        b = np.asarray(scene.mesh.visual.material.image, np.float32)
        T = a.shape[0] // 2
        for k in range(4):
            r, c = k // 2, k % 2
            ta, tb = (
                a[r * T : (r + 1) * T, c * T : (c + 1) * T],
                b[r * T : (r + 1) * T, c * T : (c + 1) * T],
            )
            if k in (steel, satin):
                assert np.abs(tb - ta).mean() > 5.0  # bands of the baked reflection
                np.testing.assert_allclose(ta.mean(axis=(0, 1)), OR_TILE_RGB[k], rtol=0.05)
            else:
                np.testing.assert_array_equal(ta, tb)
        # little albedo contrast: the steel tiles are grey
        sat = (a.max(axis=2) - a.min(axis=2)) / np.maximum(a.max(axis=2), 1.0)
        assert np.percentile(sat, 95) < 0.12
