"""Loading instrument meshes: units, centring, formats, visuals, errors, decimation, PLY I/O."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from toolsight.instruments import (
    ContinuousSymmetry,
    ImplausibleSizeWarning,
    InstrumentError,
    compute_model_info,
    instrument_from_mesh,
    load_instrument,
    mesh_diameter,
    sample_texture,
    save_instrument_ply,
    vertex_rgba,
)


def _checker(size: int = 32) -> Image.Image:
    """An RGB image with four distinct coloured quadrants."""
    img = np.zeros((size, size, 3), np.uint8)
    h = size // 2
    img[:h, :h] = (230, 30, 30)
    img[:h, h:] = (30, 230, 30)
    img[h:, :h] = (30, 30, 230)
    img[h:, h:] = (230, 230, 30)
    return Image.fromarray(img)


def _textured_box(extents: tuple[float, float, float], seed: int = 0) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=extents)
    v = box.vertices[box.faces].reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    # every face gets a UV triangle inside one checker quadrant -> known colours
    rng = np.random.default_rng(seed)
    quad = rng.integers(0, 4, len(f))
    centre = np.array([[0.25, 0.75], [0.75, 0.75], [0.25, 0.25], [0.75, 0.25]])[quad]
    tri = np.array([[-0.1, -0.1], [0.1, -0.1], [0.0, 0.1]])
    uv = (centre[:, None, :] + tri[None]).reshape(-1, 2)
    return trimesh.Trimesh(
        v, f, visual=trimesh.visual.TextureVisuals(uv=uv, image=_checker()), process=False
    )


def _colored_box(extents: tuple[float, float, float], rgb: tuple[int, int, int]) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=extents)
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=np.tile((*rgb, 255), (8, 1)))
    return box


def _face_table(mesh: trimesh.Trimesh, shift: np.ndarray | None = None) -> np.ndarray:
    """Rows (centroid xyz rounded to 1e-3 mm, colour at the face's UV centroid or mean vertex
    colour), sorted: comparable across loaders that reorder faces or weld vertices."""
    c = mesh.triangles.mean(axis=1) - (0.0 if shift is None else shift)
    if isinstance(mesh.visual, trimesh.visual.TextureVisuals):
        col = sample_texture(mesh.visual.material.image, mesh.visual.uv[mesh.faces].mean(axis=1))
    else:
        col = vertex_rgba(mesh)[mesh.faces].mean(axis=1)
    rows = np.c_[np.round(c, 3), col[:, :3].astype(np.float64)]
    return rows[np.lexsort(rows.T[::-1])]


# ---------------------------------------------------------------- units, size warning, centring


def test_metres_become_millimetres(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(0.12, 0.02, 0.01))
    box.apply_translation((0.3, -0.1, 0.05))
    path = tmp_path / "box_m.stl"
    box.export(path)
    inst = load_instrument(path, units="m", obj_id=3)
    np.testing.assert_allclose(inst.mesh.extents, (120.0, 20.0, 10.0), atol=1e-3)
    np.testing.assert_allclose(inst.info.size_xyz, (120.0, 20.0, 10.0), atol=1e-3)
    with pytest.warns(ImplausibleSizeWarning):
        cm = load_instrument(tmp_path / "box_m.stl", units="cm", obj_id=3, name="x")
    np.testing.assert_allclose(cm.mesh.extents, (1.2, 0.2, 0.1), atol=1e-4)
    assert inst.obj_id == 3 and inst.name == "box_m" and cm.name == "x"


def test_units_is_required_and_validated(tmp_path: Path) -> None:
    path = tmp_path / "b.stl"
    trimesh.creation.box(extents=(100, 10, 10)).export(path)
    with pytest.raises(TypeError):
        load_instrument(path, obj_id=1)  # type: ignore[call-arg]
    with pytest.raises(InstrumentError, match="units"):
        load_instrument(path, units="inch", obj_id=1)


def test_implausible_extent_warns_with_extents_and_units(tmp_path: Path) -> None:
    path = tmp_path / "b.stl"
    trimesh.creation.box(extents=(150.0, 10.0, 5.0)).export(path)  # a 150 mm instrument in mm
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_instrument(path, units="mm", obj_id=1)  # plausible: no warning
    with pytest.warns(ImplausibleSizeWarning, match=r"units='m'.*largest 150000\.00 mm"):
        load_instrument(path, units="m", obj_id=1)  # 150 m
    trimesh.creation.box(extents=(1.5, 0.1, 0.05)).export(path)  # a 1.5 mm "instrument"
    with pytest.warns(ImplausibleSizeWarning, match=r"\[1\.5, 0\.1, 0\.05\] mm"):
        load_instrument(path, units="mm", obj_id=1)


def test_bop_centring_and_source_offset(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(80.0, 30.0, 20.0))
    box.apply_translation((40.0, 25.0, -7.0))
    path = tmp_path / "off.ply"
    box.export(path)
    inst = load_instrument(path, units="mm", obj_id=1)
    np.testing.assert_allclose(inst.mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(inst.render_mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(inst.source_offset_mm, (-40.0, -25.0, 7.0), atol=1e-9)
    np.testing.assert_allclose(inst.info.min_xyz, (-40.0, -15.0, -10.0), atol=1e-9)
    raw = load_instrument(path, units="mm", obj_id=1, center=False)
    np.testing.assert_allclose(raw.mesh.bounds.mean(axis=0), (40.0, 25.0, -7.0), atol=1e-9)


# ---------------------------------------------------------------- model info


def test_diameter_matches_brute_force() -> None:
    rng = np.random.default_rng(4)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=30.0)
    v = sphere.vertices * rng.uniform(0.6, 1.4, (len(sphere.vertices), 3))
    mesh = trimesh.Trimesh(v, sphere.faces, process=False)
    brute = np.max(np.linalg.norm(v[:, None] - v[None], axis=-1))
    info = compute_model_info(mesh)
    assert info.diameter == pytest.approx(brute, rel=1e-12)
    np.testing.assert_allclose(info.size_xyz, v.max(0) - v.min(0))
    np.testing.assert_allclose(info.min_xyz, v.min(0))
    flat = np.c_[rng.normal(size=(50, 2)) * 20.0, np.zeros(50)]  # coplanar: degenerate hull
    assert mesh_diameter(flat) == pytest.approx(
        np.max(np.linalg.norm(flat[:, None] - flat[None], axis=-1)), rel=1e-12
    )


def test_symmetry_arguments_are_validated_and_normalised() -> None:
    mesh = trimesh.creation.cylinder(radius=5.0, height=100.0, sections=32)
    info = compute_model_info(mesh, symmetries_continuous=[{"axis": [0, 0, 2.0]}])
    assert info.symmetries_continuous == (ContinuousSymmetry((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),)
    assert info.to_bop_dict()["symmetries_continuous"] == [
        {"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}
    ]
    with pytest.raises(InstrumentError, match="16 values"):
        compute_model_info(mesh, symmetries_discrete=[np.eye(3)])
    with pytest.raises(InstrumentError, match="orthonormal"):
        compute_model_info(mesh, symmetries_discrete=[np.diag([2.0, 1.0, 1.0, 1.0])])
    with pytest.raises(InstrumentError, match="non-zero"):
        compute_model_info(mesh, symmetries_continuous=[ContinuousSymmetry((0.0, 0.0, 0.0))])
    inst = instrument_from_mesh(
        mesh,
        obj_id=2,
        name="cyl",
        symmetries_discrete=[np.diag([1.0, -1.0, -1.0, 1.0])],
        symmetries_continuous=[ContinuousSymmetry((0.0, 0.0, 1.0))],
    )
    syms = inst.symmetries(max_step=0.05)
    assert syms.shape[1:] == (4, 4) and len(syms) > 2
    np.testing.assert_allclose(syms[0], np.eye(4))


# ---------------------------------------------------------------- formats and visuals


def test_textured_obj_with_mtl_and_image(tmp_path: Path) -> None:
    mesh = _textured_box((100.0, 20.0, 10.0))
    mesh.export(tmp_path / "tool.obj")
    files = sorted(p.name for p in tmp_path.iterdir())
    assert any(f.endswith(".mtl") for f in files) and any(f.endswith(".png") for f in files)
    inst = load_instrument(tmp_path / "tool.obj", units="mm", obj_id=1)
    vis = inst.mesh.visual
    assert isinstance(vis, trimesh.visual.TextureVisuals)
    assert vis.material.image.size == (32, 32) and vis.material.image.mode == "RGB"
    # per-face colours read through the loaded UVs equal those of the source
    src = sample_texture(_checker(), mesh.visual.uv[mesh.faces].mean(axis=1))
    uv = inst.mesh.visual.uv[inst.mesh.faces].mean(axis=1)
    got = sample_texture(vis.material.image, uv)
    assert sorted(map(tuple, got)) == sorted(map(tuple, src))


def test_textured_glb_and_gltf(tmp_path: Path) -> None:
    mesh = _textured_box((0.1, 0.02, 0.01))
    mesh.export(tmp_path / "tool.glb")
    files = mesh.export(file_type="gltf")
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    for fname in ("tool.glb", "model.gltf"):
        inst = load_instrument(tmp_path / fname, units="m", obj_id=1)
        vis = inst.mesh.visual
        assert isinstance(vis, trimesh.visual.TextureVisuals), fname
        np.testing.assert_allclose(inst.mesh.extents, (100.0, 20.0, 10.0), atol=1e-3)
        colors = {tuple(c) for c in vertex_rgba(inst.mesh)[:, :3]}
        assert colors <= {(230, 30, 30), (30, 230, 30), (30, 30, 230), (230, 230, 30)}, fname
        assert len(colors) >= 3


def test_vertex_coloured_ply_and_plain_stl(tmp_path: Path) -> None:
    _colored_box((90.0, 20.0, 8.0), (200, 10, 20)).export(tmp_path / "c.ply")
    inst = load_instrument(tmp_path / "c.ply", units="mm", obj_id=1)
    assert inst.mesh.visual.kind == "vertex"
    assert np.all(vertex_rgba(inst.mesh) == (200, 10, 20, 255))
    trimesh.creation.box(extents=(90.0, 20.0, 8.0)).export(tmp_path / "p.stl")
    plain = load_instrument(tmp_path / "p.stl", units="mm", obj_id=1)
    assert plain.mesh.visual.kind == "vertex"  # uniform default grey, not "no visual"
    assert len(np.unique(vertex_rgba(plain.mesh), axis=0)) == 1


def test_scene_of_textured_parts_is_packed_into_one_texture(tmp_path: Path) -> None:
    a = _textured_box((60.0, 20.0, 10.0), seed=1)
    b = _textured_box((40.0, 10.0, 10.0), seed=2)
    b.apply_translation((60.0, 0.0, 0.0))
    trimesh.Scene([a, b]).export(tmp_path / "two.glb")
    inst = load_instrument(tmp_path / "two.glb", units="mm", obj_id=1)
    vis = inst.mesh.visual
    assert isinstance(vis, trimesh.visual.TextureVisuals)
    np.testing.assert_allclose(inst.mesh.extents, (110.0, 20.0, 10.0), atol=1e-3)
    before = _face_table(trimesh.util.concatenate([a, b]))
    after = _face_table(inst.mesh, np.asarray(inst.source_offset_mm))
    np.testing.assert_allclose(after[:, :3], before[:, :3], atol=2e-3)
    assert np.abs(after[:, 3:] - before[:, 3:]).max() <= 12  # colours survive the packing


def test_scene_with_mixed_visuals_is_baked_to_vertex_colours(tmp_path: Path) -> None:
    a = _textured_box((60.0, 20.0, 10.0), seed=3)
    b = _colored_box((40.0, 10.0, 10.0), (10, 200, 90))
    b.apply_translation((60.0, 0.0, 0.0))
    trimesh.Scene([a, b]).export(tmp_path / "mixed.glb")
    inst = load_instrument(tmp_path / "mixed.glb", units="mm", obj_id=1)
    assert inst.mesh.visual.kind == "vertex"
    rgb = vertex_rgba(inst.mesh)[:, :3]
    x = inst.mesh.vertices[:, 0] - inst.source_offset_mm[0]
    assert np.all(rgb[x > 35.0] == (10, 200, 90))  # the coloured box
    tex_cols = {tuple(c) for c in rgb[x < 25.0]}
    assert tex_cols <= {(230, 30, 30), (30, 230, 30), (30, 30, 230), (230, 230, 30)}


# ---------------------------------------------------------------- errors


def test_missing_file_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "nowhere" / "drill.obj"
    with pytest.raises(InstrumentError, match="not found.*drill.obj"):
        load_instrument(path, units="mm", obj_id=1)


def test_unsupported_extension_lists_supported(tmp_path: Path) -> None:
    path = tmp_path / "drill.fbx"
    path.write_bytes(b"")
    with pytest.raises(InstrumentError, match=r"'\.fbx'.*\.obj, \.ply, \.stl, \.glb, \.gltf"):
        load_instrument(path, units="mm", obj_id=1)
    assert issubclass(InstrumentError, ValueError)


def test_empty_point_cloud_and_nan_meshes_are_rejected(tmp_path: Path) -> None:
    (tmp_path / "empty.obj").write_text("# nothing here\n")
    with pytest.raises(InstrumentError, match="empty"):
        load_instrument(tmp_path / "empty.obj", units="mm", obj_id=1)
    trimesh.PointCloud(np.random.default_rng(0).random((20, 3)) * 100).export(tmp_path / "pc.ply")
    with pytest.raises(InstrumentError, match="no faces"):
        load_instrument(tmp_path / "pc.ply", units="mm", obj_id=1)
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 100 0 0\nv 0 nan 0\nv 0 0 50\nf 1 2 3\nf 1 2 4\n")
    with pytest.raises(InstrumentError, match="non-finite"):
        load_instrument(tmp_path / "nan.obj", units="mm", obj_id=1)
    with pytest.raises(InstrumentError, match="obj_id"):
        instrument_from_mesh(trimesh.creation.box(), obj_id=0, name="b")


# ---------------------------------------------------------------- decimation


def test_decimated_render_mesh_keeps_extents_and_colours() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=40.0)  # 20480 faces
    sphere.apply_scale((2.0, 1.0, 0.5))
    red = sphere.vertices[:, 0] > 0
    sphere.visual = trimesh.visual.ColorVisuals(
        sphere, vertex_colors=np.where(red[:, None], [220, 20, 20, 255], [20, 20, 220, 255])
    )
    inst = instrument_from_mesh(sphere, obj_id=1, name="s", decimate_faces=1000)
    r = inst.render_mesh
    assert len(r.faces) <= 1000 and len(r.faces) > 500
    np.testing.assert_allclose(r.extents, inst.mesh.extents, rtol=0.03)
    rgb = vertex_rgba(r)[:, :3]
    x = r.vertices[:, 0]
    assert np.all(rgb[x > 5.0] == (220, 20, 20)) and np.all(rgb[x < -5.0] == (20, 20, 220))
    full = instrument_from_mesh(sphere, obj_id=1, name="s", decimate_faces=None)
    assert len(full.render_mesh.faces) == len(sphere.faces)
    assert full.mesh_hash != inst.mesh_hash  # render mesh is part of the cache key


def test_vertex_clustering_fallback_without_fast_simplification(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "fast_simplification", None)  # import now fails
    from toolsight.instruments._meshops import decimate_geometry

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=30.0)
    v, f, method = decimate_geometry(sphere.vertices, sphere.faces, 600)
    assert method == "cluster"
    assert 200 < len(f) <= 600
    m = trimesh.Trimesh(v, f)
    np.testing.assert_allclose(m.extents, sphere.extents, rtol=0.1)
    r = np.linalg.norm(v, axis=1)
    assert np.all(np.abs(r - 30.0) < 3.0)


# ---------------------------------------------------------------- PLY round trip


def test_ply_round_trip_keeps_vertex_colours(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=35.0)
    colors = rng.integers(0, 256, (len(sphere.vertices), 4)).astype(np.uint8)
    colors[:, 3] = 255
    sphere.visual = trimesh.visual.ColorVisuals(sphere, vertex_colors=colors)
    inst = instrument_from_mesh(sphere, obj_id=5, name="ball")
    out = save_instrument_ply(inst, tmp_path / "models" / "obj_000005.ply")
    header = out.read_bytes()[:400].decode("ascii", "replace")
    assert "property uchar red" in header and "property float nx" in header
    back = load_instrument(out, units="mm", obj_id=5)
    np.testing.assert_allclose(back.mesh.vertices, inst.mesh.vertices, atol=1e-4)
    np.testing.assert_array_equal(back.mesh.faces, inst.mesh.faces)
    np.testing.assert_array_equal(vertex_rgba(back.mesh), vertex_rgba(inst.mesh))
    assert back.info.diameter == pytest.approx(inst.info.diameter, abs=1e-4)


def test_ply_round_trip_keeps_texture_and_baked_colours(tmp_path: Path) -> None:
    inst = instrument_from_mesh(_textured_box((100.0, 20.0, 10.0)), obj_id=1, name="tb")
    out = save_instrument_ply(inst, tmp_path / "tb.ply")
    assert (tmp_path / "tb.png").is_file()
    assert b"comment TextureFile tb.png" in out.read_bytes()[:600]
    back = load_instrument(out, units="mm", obj_id=1)
    assert isinstance(back.mesh.visual, trimesh.visual.TextureVisuals)
    np.testing.assert_allclose(_face_table(back.mesh), _face_table(inst.mesh), atol=2e-3)
    # without the texture file the PLY's baked vertex colours are used
    (tmp_path / "tb.png").unlink()
    baked = load_instrument(out, units="mm", obj_id=1)
    assert baked.mesh.visual.kind == "vertex"
    t_baked, t_inst = _face_table(baked.mesh), _face_table(inst.mesh)
    np.testing.assert_allclose(t_baked, t_inst, atol=2e-3)  # per-face uniform quadrant colours
