"""Domains of the synthetic benchmark: the standard domain is unchanged (file hashes recorded
before domain "or" existed) and domain "or" writes a dataset as consistent as the standard one
(BOP read-back, GT masks against renders of the GT poses, world-consistent poses), with its
own look (grey steel, more missing depth on metal) and instruments resting on each other."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from tests.data._configs import small_config
from tests.data._synth_stats import instrument_stats
from toolsight.cli import main
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import SynthConfig, generate_dataset
from toolsight.data.synth import or_domain as synth_or
from toolsight.data.synth import scene as sc
from toolsight.data.synth.config import DOMAINS, OrDomain
from toolsight.data.synth.or_domain import OrSupport, _HeightField, _OrBuilder
from toolsight.data.synth.recording import rng_stream
from toolsight.data.synth.sequence import generate_sequence
from toolsight.geometry.se3 import inverse, transform_points
from toolsight.instruments.instrument import sample_surface
from toolsight.instruments.or_set import OR_FIRST_OBJ_ID, OR_NAMES
from toolsight.render import RenderItem
from toolsight.render.base import Renderer
from toolsight.versions import gl_renderer

# --- the standard domain is unchanged ------------------------------------------------------------

STANDARD = {
    "normal": small_config(
        (160, 120),
        frames=2,
        seed=3,
        instruments=("drill", "screwdriver", "forceps"),
        instruments_per_frame=(2, 3),
        drape_texture_px=256,
    ),
    "hard": small_config(
        (160, 120),
        frames=1,
        seed=4,
        hard=True,
        instruments=("scalpel", "towel_clamp"),
        drape_texture_px=256,
        cameras=(1, 4),
    ),
}
# sha256 of the files these configs wrote before `SynthConfig.domain` existed (commit 8c8b5c6),
# rendered with this GL renderer: every file (as one digest over "path:sha256" lines) and a few
# images by name, so a failure says what changed.
HASH_RENDERER = (
    "llvmpipe (LLVM 15.0.6, 256 bits); OpenGL 4.5 (Core Profile) Mesa 22.3.6; vendor Mesa/X.org"
)
STANDARD_TREES = {
    "normal": (84, "053b35d5e8ffc80447c04e85b8503ab3412076995822a03700a0f50fda0080bf"),
    "hard": (21, "f75dc2ff9571152ca7b5e83faa7418b23f51123c0ce1ffce15b78b729af39af3"),
}
# The same configs on another machine of the CI kind (Intel Xeon @ 2.60GHz, numpy dispatching
# AVX512_ICL): the same code (that of 8c8b5c6's successors up to bb0c394 and later, checked
# 2026-12-22 by running bb0c394 and the current tree there) writes other bytes, so its digests
# are recorded too; a code change gives neither.
STANDARD_TREES_OTHER_CPU = {
    "normal": (84, "69f57cf4e357ef80d02664bf57465214da789af0d92766207afcfd6a142d792d"),
    "hard": (21, "2ddd7e0fe108f7d8c8c70fda0059752d00d18a4b0ab5531cfb33f2a9e7b2f21b"),
}
STANDARD_FILES = {
    "normal": {
        "test/000000/rgb/000001.png": (
            "db0e5d5e27b82ed88220197d38c81d8fbae83412aeff406fe1c70232bd763a0a"
        ),
        "test/000004/rgb/000000.png": (
            "7ffa6d2be3c77360e0f377e284886ea3ad01e4a4e29a4464ef165db196868510"
        ),
        "test/000001/depth/000000.png": (
            "f02bf613a12fbb791898a6c63d6e436ca6c4c58414353e8d391f6d31257ac472"
        ),
        "test/000002/mask_visib/000001_000000.png": (
            "e160d53b6976e9ca7fd03e86f6a38a727d6e10b6405897308f5d9fa8d1f6c2a7"
        ),
        "test/000003/scene_gt.json": (
            "e402b8b624fba7520b716c473c942f6fd994e6428266fd7a1801087cac719f76"
        ),
        "test/000003/scene_gt_info.json": (
            "3c994eb5305dce6e59e8cc0df1784539870a1e9d18131931d549ff78e2e36666"
        ),
    },
    "hard": {
        "test/000001/rgb/000000.png": (
            "f09d97fbe1892c77ba939bfd305d801cf875495e0bc7755e043d570864af4914"
        ),
        "test/000004/depth/000000.png": (
            "1e39e3ecc61d02367852ee10d3bb232f8d735834b2e533b1f24a7c53f8566107"
        ),
        "test/000004/scene_gt_info.json": (
            "2b3d64446313d479c689447cbd5cda373c0e8412d8baf6ce89b3ec57b5e5cfbd"
        ),
    },
}


def _file_hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _tree_digest(files: dict[str, str]) -> str:
    return hashlib.sha256(
        "".join(f"{n}:{h}\n" for n, h in sorted(files.items())).encode()
    ).hexdigest()


@pytest.fixture(scope="module")
def standard_ds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for name, kwargs in STANDARD.items():
        root = tmp_path_factory.mktemp(f"std_{name}") / "ds"
        generate_dataset(root, SynthConfig(**kwargs))  # type: ignore[arg-type]
        out[name] = root
    return out


@pytest.mark.parametrize("name", sorted(STANDARD))
def test_standard_domain_is_bit_identical(standard_ds: dict[str, Path], name: str) -> None:
    files = _file_hashes(standard_ds[name])
    if os.environ.get("TOOLSIGHT_DUMP_SYNTH_HASHES"):
        print(
            json.dumps({"renderer": gl_renderer(), "tree": _tree_digest(files), **files}, indent=1)
        )
    if gl_renderer() != HASH_RENDERER:
        pytest.skip(f"hashes were recorded with {HASH_RENDERER!r}, this is {gl_renderer()!r}")
    if (len(files), _tree_digest(files)) == STANDARD_TREES_OTHER_CPU[name]:
        return
    for path, digest in STANDARD_FILES[name].items():
        assert files.get(path) == digest, f"standard-domain output changed: {path}"
    assert (len(files), _tree_digest(files)) == STANDARD_TREES[name]
    # the default domain is the standard one
    assert SynthConfig(**STANDARD[name]).domain == "standard"  # type: ignore[arg-type]


# --- domain "or": a consistent dataset -----------------------------------------------------------

OR_SMALL = small_config(
    (320, 240),
    frames=2,
    seed=2003,
    recordings=2,
    domain="or",
    or_domain=OrDomain(instruments_per_frame=(3, 3)),
    drape_texture_px=256,
)


@pytest.fixture(scope="module")
def or_ds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth_or") / "ds"
    summary = generate_dataset(root, SynthConfig(**OR_SMALL))  # type: ignore[arg-type]
    assert summary.n_images == 20
    assert summary.instruments == tuple((OR_FIRST_OBJ_ID + k, n) for k, n in enumerate(OR_NAMES))
    return root


def test_or_dataset_reads_back(or_ds: Path) -> None:
    ds = BopMultiViewDataset(or_ds)
    info = ds.models_info()
    assert sorted(info) == list(range(OR_FIRST_OBJ_ID, OR_FIRST_OBJ_ID + len(OR_NAMES)))
    for obj_id, mi in info.items():
        assert ds.model_path(obj_id).is_file()
        assert 150.0 <= mi.diameter <= 320.0
    sym = {o for o, mi in info.items() if mi.is_symmetric}
    assert sym == {OR_FIRST_OBJ_ID + OR_NAMES.index(n) for n in ("reduction_clamp", "bone_mallet")}
    assert ds.scene_ids() == [0, 1, 2, 3, 4, 1000, 1001, 1002, 1003, 1004]
    samples = ds.multiview_samples()
    assert len(samples) == 4 and all(s.cam_ids == [0, 1, 2, 3, 4] for s in samples)
    fs = ds.load_frameset(samples[0])
    assert fs.has_depth and len(fs.views) == 5
    assert json.loads((or_ds / "domain.json").read_text())["domain"] == "or"
    n_gt = sum(len(ds.gt(s, i)) for s in ds.scene_ids() for i in ds.image_ids(s))
    assert n_gt >= 20


def _model_meshes(ds: BopMultiViewDataset) -> dict[int, trimesh.Trimesh]:
    return {
        o: trimesh.load(ds.model_path(o), force="mesh", process=False) for o in ds.models_info()
    }


def test_or_gt_masks_match_renders_of_the_gt_poses(or_ds: Path, renderer: Renderer) -> None:
    ds = BopMultiViewDataset(or_ds)
    for obj_id, mesh in _model_meshes(ds).items():
        renderer.add_mesh(f"or_gt/{obj_id}", mesh)
    world: dict[tuple[int, int, int], list[np.ndarray]] = {}
    n_checked, depth_err = 0, []
    for sid in ds.scene_ids():
        for im in ds.image_ids(sid):
            cam = ds.camera(sid, im)
            depth = ds.load_depth(sid, im)
            assert depth is not None
            gts = ds.gt(sid, im)
            assert len({g.obj_id for g in gts}) == len(gts)
            for g in gts:
                amodal = ds.load_mask(sid, im, g.gt_idx, visible=False)
                modal = ds.load_mask(sid, im, g.gt_idx, visible=True)
                assert amodal is not None and modal is not None and g.info is not None
                assert not (modal & ~amodal).any()
                assert g.info.px_count_all == int(amodal.sum())
                assert g.info.px_count_visib == int(modal.sum())
                item = [RenderItem(f"or_gt/{g.obj_id}", g.T_cam_from_obj, 1)]
                r = renderer.render(item, cam, rgb=False)
                sil = r.depth > 0
                # the amodal mask is the silhouette at 3x3 subsamples per pixel (any of them)
                big = renderer.render(
                    item, cam.crop(0, 0, 3 * cam.width, 3 * cam.height, 3.0), rgb=False
                )
                sil3 = (big.depth > 0).reshape(cam.height, 3, cam.width, 3).any(axis=(1, 3))
                if sil.sum() >= 50:
                    assert (sil & ~amodal).sum() <= 0.02 * sil.sum(), (sid, im, g.obj_id)
                    iou = (amodal & sil3).sum() / (amodal | sil3).sum()
                    assert iou >= 0.95, (sid, im, g.obj_id, iou)
                    n_checked += 1
                # where the object is visible and depth was measured, it is the object's depth
                ok = modal & sil & (depth > 0)
                if ok.sum() >= 30:
                    depth_err.append(float(np.median(np.abs(depth[ok] - r.depth[ok]))))
                T_wo = inverse(cam.T_cam_from_world) @ g.T_cam_from_obj
                world.setdefault((sid // 1000, im, g.obj_id), []).append(T_wo)
    assert n_checked >= 20
    assert depth_err and np.median(depth_err) < 4.0
    # every camera's GT maps to the same world pose
    for Ts in world.values():
        for T in Ts[1:]:
            np.testing.assert_allclose(T, Ts[0], atol=1e-6)


def test_or_look_grey_steel_and_more_missing_depth(or_ds: Path, tmp_path: Path) -> None:
    same_size = {k: v for k, v in OR_SMALL.items() if k not in ("domain", "or_domain")}
    std = SynthConfig(  # type: ignore[arg-type]
        **{**same_size, "recordings": 1, "seed": 3, "instruments_per_frame": (3, 3)}
    )
    generate_dataset(tmp_path / "std", std)
    sat_s, miss_s = instrument_stats(tmp_path / "std")
    sat_o, miss_o = instrument_stats(or_ds)
    assert sat_o < 0.15 and sat_o < sat_s, "domain 'or' instruments are grey steel"
    assert miss_o > miss_s + 0.1, "domain 'or' loses more depth on metal"


@pytest.mark.slow
def test_or_is_deterministic(tmp_path: Path) -> None:
    cfg = SynthConfig(
        **small_config((128, 96), frames=2, seed=2010),
        domain="or",
        cameras=(4,),
        drape_texture_px=128,
    )
    generate_dataset(tmp_path / "a", cfg)
    generate_dataset(tmp_path / "b", cfg)
    a, b = _file_hashes(tmp_path / "a"), _file_hashes(tmp_path / "b")
    assert len(a) > 10 and a == b


# --- domain "or": scenes -------------------------------------------------------------------------


def _builder(renderer: Renderer | None, seed: int = 1, **or_kwargs: object) -> _OrBuilder:
    cfg = SynthConfig(
        domain="or",
        seed=seed,
        drape_texture_px=128,
        or_domain=OrDomain(**or_kwargs),  # type: ignore[arg-type]
    )
    return _OrBuilder(0, cfg, renderer, rng_stream(seed, synth_or.STREAM_OR_SCENE, 0))  # type: ignore[arg-type]


def _box(x: float, y: float, z: float) -> tuple[sc.RestShape, np.ndarray]:
    mesh = trimesh.creation.box(extents=[x, y, z])
    return sc.rest_shape(mesh.subdivide().subdivide()), sample_surface(
        mesh, 6000, np.random.default_rng(0)
    )[0]


def test_objects_put_down_rest_on_each_other() -> None:
    b = _builder(None)
    b.field = _HeightField(sc.DrapeSurface(np.zeros((0, 4)), np.zeros((0, 6))))
    shape_a, dense_a = _box(100.0, 30.0, 10.0)
    T_a = b.settle(dense_a, np.eye(3), np.zeros(2), shape_a.long_axis)
    assert transform_points(T_a, dense_a)[:, 2].min() == pytest.approx(
        synth_or.CONTACT_GAP_MM, abs=0.05
    )
    b.field.add(transform_points(T_a, dense_a))
    # a long bar across the end of the first one rests on it and tilts down to the table
    shape_b, dense_b = _box(200.0, 20.0, 10.0)
    R = sc.rotation_z(np.pi / 2)
    T_b = b.settle(dense_b, R, np.array([40.0, 80.0]), shape_b.long_axis)
    P = transform_points(T_b, dense_b)
    over_a = (np.abs(P[:, 0]) < 50.0) & (np.abs(P[:, 1]) < 15.0)
    assert over_a.any()
    assert P[over_a, 2].min() == pytest.approx(10.0 + synth_or.CONTACT_GAP_MM, abs=1.5)
    end_lo, end_hi = P[P[:, 1] > 170.0, 2].min(), P[P[:, 1] < -10.0, 2].min()
    assert end_lo < 8.0 and end_hi - end_lo > 3.0  # tilted, the far end near the table


@pytest.mark.slow
def test_lying_instruments_often_touch_each_other(renderer: Renderer) -> None:
    touching, lying = 0, 0
    for seed in range(6):
        cfg = SynthConfig(
            domain="or",
            seed=seed,
            drape_texture_px=64,
            or_domain=OrDomain(instruments_per_frame=(3, 3), air_prob=0.0),
            distractors=(2, 3),
        )
        models, scene, others = synth_or.select_instruments(None)
        reg = [synth_or.upload_instrument(renderer, i, f"t{seed}") for i in scene]
        b = _OrBuilder(0, cfg, renderer, rng_stream(seed, synth_or.STREAM_OR_SCENE, 0))
        b.scenery()
        b.clutter([])
        tracks = b.instruments(reg)
        pts = [transform_points(t.body.T_world_from_obj, b.dense_of(t.asset)) for t in tracks]
        for k, t in enumerate(tracks):
            if not t.lying:
                continue
            lying += 1
            others_pts = [p for j, p in enumerate(pts) if j != k]
            gap = b.drape.height(pts[k][:, :2])
            off_support = (pts[k][:, 2] - gap).min() > 2.0
            near = any(cKDTree(p).query(pts[k][::4])[0].min() < 4.0 for p in others_pts)
            touching += bool(off_support or near)
        for key in b.keys:
            renderer.remove_mesh(key)  # type: ignore[attr-defined]
    assert lying >= 12
    assert touching / lying >= 0.4


def test_support_layers() -> None:
    base = sc.DrapeSurface(np.zeros((0, 4)), np.zeros((0, 6)))
    xy = np.array([[0.0, 0.0], [100.0, 0.0], [400.0, 0.0]])
    tray = OrSupport(
        base.waves,
        base.ridges,
        layer="tray",
        layer_center=(20.0, 0.0),
        layer_yaw_rad=0.3,
        layer_half_mm=(200.0, 150.0),
        layer_z_mm=6.0,
    )
    np.testing.assert_allclose(tray.height(xy), [6.0, 6.0, 0.0])
    towel = OrSupport(
        base.waves, base.ridges, layer="towel", layer_half_mm=(300.0, 200.0), layer_z_mm=2.5
    )
    np.testing.assert_allclose(towel.height(xy), [2.5, 2.5, 0.0])
    assert OrSupport(base.waves, base.ridges).height(xy).tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("kind", ["tray", "towel"])
def test_backgrounds_carry_the_instruments(renderer: Renderer, kind: str) -> None:
    b = _builder(renderer, seed=5, backgrounds=(kind,))
    b.scenery()
    assert b.kind == kind and b.support.layer == kind and b.drape is b.support
    models, scene, _ = synth_or.select_instruments(None)
    reg = [synth_or.upload_instrument(renderer, i, f"bg_{kind}") for i in scene]
    for t in b.instruments(reg):
        P = transform_points(t.body.T_world_from_obj, b.dense_of(t.asset))
        if t.lying:  # nothing below the support (the tray floor / the towel)
            assert (P[:, 2] - b.drape.height(P[:, :2])).min() > -1.0
    for key in b.keys:
        renderer.remove_mesh(key)  # type: ignore[attr-defined]


# --- configuration and the command line ----------------------------------------------------------


def test_domain_validation(tmp_path: Path) -> None:
    assert DOMAINS == ("standard", "or")
    with pytest.raises(ValueError, match="domain must be one of 'standard', 'or'; got 'OR'"):
        SynthConfig(domain="OR")
    with pytest.raises(ValueError, match="hard applies to domain 'standard' only"):
        SynthConfig(domain="or", hard=True)
    with pytest.raises(ValueError, match="or_domain.backgrounds"):
        OrDomain(backgrounds=("beach",))
    with pytest.raises(ValueError, match="or_domain.stack_prob"):
        OrDomain(stack_prob=1.5)
    with pytest.raises(ValueError, match="or_domain.instruments_per_frame"):
        OrDomain(instruments_per_frame=(0, 2))
    with pytest.raises(ValueError, match="unknown instrument 'drill' for domain 'or'"):
        generate_dataset(tmp_path / "x", SynthConfig(domain="or", instruments=("drill",)))
    with pytest.raises(ValueError, match="listed twice"):
        synth_or.select_instruments(("open_wrench", OR_FIRST_OBJ_ID + 3))
    with pytest.raises(ValueError, match="no tracking sequences"):
        generate_sequence(tmp_path / "y", SynthConfig(domain="or"))
    models, scene, others = synth_or.select_instruments(("bone_mallet", 21))
    assert [i.name for i in models] == ["power_driver", "bone_mallet"]
    assert [i.mesh_hash for i in scene] != [i.mesh_hash for i in models]
    assert len(others) == len(OR_NAMES) - 2


def test_cli_synth_domain_or(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "cli_or"
    args = ["synth", "--out", str(out), "--recordings", "1", "--frames", "1", "--width", "128"]
    args += ["--height", "96", "--seed", "2004", "--quiet"]
    rc = main([*args, "--domain", "or", "--instruments", "open_wrench,23"])
    assert rc == 0
    assert "wrote 5 images" in capsys.readouterr().out
    ds = BopMultiViewDataset(out)
    assert sorted(ds.models_info()) == [23, 24]
    assert (out / "domain.json").is_file()
    bad = [*args[:2], str(tmp_path / "bad"), *args[3:]]
    assert main([*bad, "--domain", "operating-room"]) == 2
    assert "domain must be one of 'standard', 'or'; got 'operating-room'" in capsys.readouterr().err
    assert main([*bad, "--domain", "or", "--hard"]) == 2
    assert "hard applies to domain 'standard' only" in capsys.readouterr().err
    assert main([*bad, "--domain", "or", "--instruments", "drill"]) == 2
    assert "unknown instrument 'drill' for domain 'or'" in capsys.readouterr().err
    assert main([*bad, "--domain", "or", "--sequence"]) == 2
    assert "no tracking sequences" in capsys.readouterr().err
