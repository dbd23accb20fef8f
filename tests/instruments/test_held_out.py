"""The held-out bundled instruments (obj_ids 9..12) and the tuning/held-out split API."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from tests.instruments.conftest import AXIS_TURNS, assert_atlas_mesh, assert_not_invariant
from toolsight.instruments import (
    ALL_NAMES,
    BUNDLED_GRIP_RGB,
    BUNDLED_NAMES,
    HELD_OUT_NAMES,
    PART_NAMES,
    SPLITS,
    STEEL_GRIP_RGB,
    Instrument,
    bundled_instrument,
    bundled_instruments,
    sample_texture,
    split_names,
)
from toolsight.instruments.bundled import _BUILDERS, _build

# mesh_hash (style="normal", decimate_faces=5000) of the tuning set, recorded before the held-out
# set was added: the tuning instruments must never change (templates and tuned methods rely on
# them). Vertices are rounded to 1e-6 mm in the hash, so last-bit float noise does not matter.
TUNING_HASHES: dict[str, str] = {
    "drill": "81b0342e1b2deaf959d97e64bdf6a76780a42ca5c165ae835025feb10658d7bb",
    "screwdriver": "d8a323ee08fde82b5e0e69b748806d47c9e9b29d1218575d1e4a8bddd4a273c3",
    "scalpel": "e2d136896d824ed9b169faddb506d403839d48820809d638e0c8ac07021b0ed7",
    "forceps": "b86046e8db497eceef6e555b52b81bbd76a29b88891565e01caeb38fbb7aad1e",
    "needle_holder": "967e7f6c3669cc8600696a2ab234fddba1b0543975a457b8435a0096ae01cf2c",
    "retractor": "4e554d332782bcf07109970824cd98ddb999e6538bd575a67192cb2a7ab034bb",
    "awl": "7fce4a324fed360ac5142a6d374816f7fde3c6e19ba3cf233bccccef3febb391",
    "towel_clamp": "5cf8804a90efc59bc8e99e809c2f081f37487d5b1410fe4911ff9ed2a0d01c37",
}
TUNING_STEEL_HASHES: dict[str, str] = {
    "forceps": "f1b1aeee518dffd4bb068eb141cd0ee5c29a93af1a84f072e57c12812339b257",
    "towel_clamp": "eabf7d0238861415f998fbb2ab0623a8367a94da4982ac1cafba0a68da93bfbe",
}
# The held-out designs are frozen too, once results on them have been reported.
HELD_OUT_HASHES: dict[str, str] = {
    "curette": "78ccf9ca79a09cac9e35efa808b8a19932e770398e3d476c6b265ca4a413bbce",
    "osteotome": "cb8bd8543718899955c291b0c2fbc13cf16d4643192dea9895e539e04ef9fff7",
    "bone_rongeur": "d5ff0dc2af0a042679bb1af2e2f4cbeee0658b7dd0dd761f01a7060e2082f800",
    "suction_tube": "f9c8b018eb362caebe4941e28847b544f5eebf679873944e7d6363a1ae402c32",
}

# largest extent (mm), middle extent and thickness = smallest extent (mm)
SIZES_MM: dict[str, tuple[tuple[float, float], ...]] = {
    "curette": ((160.0, 180.0), (10.0, 20.0), (8.0, 12.0)),
    "osteotome": ((190.0, 215.0), (14.0, 22.0), (12.0, 18.0)),
    "bone_rongeur": ((170.0, 190.0), (45.0, 70.0), (8.0, 16.0)),
    "suction_tube": ((170.0, 190.0), (18.0, 35.0), (10.0, 18.0)),
}


@pytest.fixture(scope="module")
def held_out() -> list[Instrument]:
    return bundled_instruments(split="held_out")


def _grip_median(inst: Instrument) -> np.ndarray:
    """(3,) median texture colour of the faces labelled grip."""
    m = inst.mesh
    assert inst.face_parts is not None
    f = np.flatnonzero(inst.face_parts == PART_NAMES.index("grip"))
    uv = m.visual.uv[m.faces[f]].mean(axis=1)
    return np.median(sample_texture(m.visual.material.image, uv)[:, :3].astype(float), axis=0)


def test_split_api() -> None:
    assert HELD_OUT_NAMES == ("curette", "osteotome", "bone_rongeur", "suction_tube")
    assert ALL_NAMES == BUNDLED_NAMES + HELD_OUT_NAMES
    assert len(BUNDLED_NAMES) == 8 and not set(BUNDLED_NAMES) & set(HELD_OUT_NAMES)
    assert set(_BUILDERS) == set(ALL_NAMES) and set(BUNDLED_GRIP_RGB) == set(ALL_NAMES)
    assert SPLITS == ("tuning", "held_out", "all")
    assert split_names("tuning") == BUNDLED_NAMES
    assert split_names("held_out") == HELD_OUT_NAMES
    assert split_names("all") == ALL_NAMES
    with pytest.raises(ValueError, match="split must be one of tuning, held_out, all"):
        bundled_instruments(split="test")
    with pytest.raises(ValueError, match="split must be one of"):
        split_names("heldout")
    with pytest.raises(ValueError, match="name must be one of .*suction_tube"):
        bundled_instrument("kerrison")
    with pytest.raises(ValueError, match="unknown instrument names"):
        bundled_instruments(grip_rgb={"curete": (1, 2, 3)})


def test_default_split_is_the_unchanged_tuning_set() -> None:
    tuning = bundled_instruments()
    assert [i.name for i in tuning] == list(BUNDLED_NAMES)
    assert [i.obj_id for i in tuning] == list(range(1, 9))
    assert {i.name: i.mesh_hash for i in tuning} == TUNING_HASHES
    for name, h in TUNING_STEEL_HASHES.items():
        assert bundled_instrument(name, style="steel").mesh_hash == h
    # a colour given for a held-out instrument does not leak into the tuning set
    again = bundled_instruments(grip_rgb={"curette": (1, 2, 3)})
    assert [i.mesh_hash for i in again] == [i.mesh_hash for i in tuning]


def test_held_out_ids_hashes_and_texture(held_out: list[Instrument]) -> None:
    assert [i.name for i in held_out] == list(HELD_OUT_NAMES)
    assert [i.obj_id for i in held_out] == [9, 10, 11, 12]
    assert [bundled_instrument(n).obj_id for n in HELD_OUT_NAMES] == [9, 10, 11, 12]
    assert {i.name: i.mesh_hash for i in held_out} == HELD_OUT_HASHES
    every = bundled_instruments(split="all")
    assert [i.obj_id for i in every] == list(range(1, 13))
    assert len({i.mesh_hash for i in every}) == 12
    steel, satin, grip = (PART_NAMES.index(n) for n in ("steel", "satin", "grip"))
    for inst in held_out:
        assert_atlas_mesh(inst)
        # under the 5000-face budget: render_mesh is an exact copy (no decimation dependence)
        assert len(inst.render_mesh.faces) == len(inst.mesh.faces)
        assert inst.source == f"bundled:{inst.name}"
        assert inst.face_parts is not None
        assert set(np.unique(inst.face_parts)) >= {steel, satin, grip}, inst.name
        assert inst.mesh.volume > 0.0, inst.name  # closed, outward-oriented parts


def test_sizes_are_realistic_and_bop_centred(held_out: list[Instrument]) -> None:
    for inst in held_out:
        ext = np.sort(inst.mesh.extents)
        assert 120.0 <= ext[2] <= 250.0, (inst.name, ext)
        (lo, hi), (mlo, mhi), (tlo, thi) = SIZES_MM[inst.name]
        assert lo <= ext[2] <= hi and mlo <= ext[1] <= mhi and tlo <= ext[0] <= thi, (
            inst.name,
            ext,
        )
        np.testing.assert_allclose(inst.mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
        np.testing.assert_allclose(inst.info.size_xyz, inst.mesh.extents)
        assert inst.info.diameter >= ext[2]
        assert np.argmax(inst.mesh.extents) == 0, inst.name  # x along the instrument
    curette = held_out[HELD_OUT_NAMES.index("curette")]
    shank = curette.vertices[curette.vertices[:, 0] > curette.mesh.bounds[1, 0] - 60.0]
    assert np.ptp(shank[:, 1]) < 4.5  # thin shank and a ~4 mm spoon


def test_build_is_deterministic_and_stable_across_processes() -> None:
    fresh = [_build.__wrapped__("bone_rongeur", "steel", None, 5000) for _ in range(2)]
    assert fresh[0].mesh_hash == fresh[1].mesh_hash
    assert fresh[0].mesh_hash == bundled_instrument("bone_rongeur", style="steel").mesh_hash
    code = (
        "from toolsight.instruments import bundled_instrument;"
        "print(bundled_instrument('suction_tube').mesh_hash)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == HELD_OUT_HASHES["suction_tube"]


@pytest.mark.parametrize("name", HELD_OUT_NAMES)
def test_steel_style_is_grey_and_grips_recolour(name: str) -> None:
    normal = bundled_instrument(name)
    steel = bundled_instrument(name, style="steel")
    custom = bundled_instrument(name, style="steel", grip_rgb=(250, 0, 0))
    np.testing.assert_allclose(_grip_median(normal), BUNDLED_GRIP_RGB[name], atol=25)
    np.testing.assert_allclose(_grip_median(steel), STEEL_GRIP_RGB, atol=25)
    np.testing.assert_allclose(_grip_median(custom), (250, 0, 0), atol=25)
    np.testing.assert_array_equal(normal.mesh.vertices, steel.mesh.vertices)
    np.testing.assert_array_equal(normal.mesh.visual.uv, steel.mesh.visual.uv)
    np.testing.assert_array_equal(normal.face_parts, steel.face_parts)
    # only the grip tile changes: non-grip faces read identical colours in both styles
    assert normal.face_parts is not None
    f = np.flatnonzero(normal.face_parts != PART_NAMES.index("grip"))
    uv = normal.mesh.visual.uv[normal.mesh.faces[f]].mean(axis=1)
    np.testing.assert_array_equal(
        sample_texture(normal.mesh.visual.material.image, uv),
        sample_texture(steel.mesh.visual.material.image, uv),
    )
    assert len({normal.mesh_hash, steel.mesh_hash, custom.mesh_hash}) == 3
    assert steel.source == f"bundled:{name}?style=steel&grip=120,122,126"


@pytest.mark.parametrize("name", HELD_OUT_NAMES)
def test_no_symmetry_is_declared_and_none_exists(name: str) -> None:
    inst = bundled_instrument(name)
    assert not inst.info.is_symmetric
    assert inst.symmetries().shape == (1, 4, 4)
    one_rad_about_x = Rotation.from_rotvec([1.0, 0.0, 0.0]).as_matrix()
    assert_not_invariant(inst, (*AXIS_TURNS, one_rad_about_x))


def test_decimated_held_out_render_mesh_keeps_texture_and_parts() -> None:
    inst = bundled_instrument("bone_rongeur", decimate_faces=1500)
    r = inst.render_mesh
    assert len(r.faces) <= 1500
    assert isinstance(r.visual, trimesh.visual.TextureVisuals)
    np.testing.assert_allclose(r.extents, inst.mesh.extents, rtol=0.05)
    assert inst.render_face_parts is not None and len(inst.render_face_parts) == len(r.faces)
    grip = inst.render_face_parts == PART_NAMES.index("grip")
    uv = r.visual.uv[r.faces[grip]].mean(axis=1)
    col = sample_texture(r.visual.material.image, uv)[:, :3].astype(float)
    np.testing.assert_allclose(np.median(col, axis=0), BUNDLED_GRIP_RGB["bone_rongeur"], atol=30)
