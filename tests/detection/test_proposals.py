"""Proposal registry and the classical proposer's behaviour on rendered scenes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from toolsight.data.frameset import View
from toolsight.detection.proposals import (
    Proposer,
    ProposerUnavailableError,
    available_proposers,
    create_proposer,
)
from toolsight.detection.proposals.classical import (
    ClassicalProposer,
    ClassicalProposerConfig,
    fit_plane_ransac,
)
from toolsight.detection.types import Masklet
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at, make_T, rotation_exp
from toolsight.instruments import bundled_instrument
from toolsight.render import Light, RenderItem, create_renderer

W, H = 640, 480
K = np.array([[620.0, 0.0, 319.5], [0.0, 620.0, 239.5], [0.0, 0.0, 1.0]])


def _drape(rng: np.random.Generator, size_mm: float = 1600.0, n: int = 41) -> trimesh.Trimesh:
    """A flat square 'drape' at z = 0 (world), teal with low-frequency colour variation."""
    g = np.linspace(-size_mm / 2, size_mm / 2, n)
    xx, yy = np.meshgrid(g, g)
    verts = np.stack([xx.ravel(), yy.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate(
        [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
    )
    base = np.array([30.0, 120.0, 135.0])
    cols = base + rng.normal(0.0, 6.0, (n * n, 1)) + rng.normal(0.0, 3.0, (n * n, 3))
    rgba = np.concatenate([np.clip(cols, 0, 255), np.full((n * n, 1), 255.0)], axis=1)
    return trimesh.Trimesh(verts, faces, vertex_colors=rgba.astype(np.uint8), process=False)


def render_scene() -> tuple[View, np.ndarray]:
    """A screwdriver (coloured grip, 1-2 mm steel shaft) lying on a textured drape next to
    forceps and a gauze pad, seen from ~1 m at 45 degrees; sensor noise and blur. Returns the
    RGB-D view and the screwdriver's GT modal mask."""
    rng = np.random.default_rng(3)
    r = create_renderer("egl")
    try:
        inst = bundled_instrument("screwdriver")
        r.add_mesh("drape", _drape(rng))
        r.add_mesh("tool", inst.render_mesh)
        T_world_from_cam = look_at(
            np.array([0.0, -700.0, 750.0]), np.zeros(3), np.array([0, 0, 1.0])
        )
        T_cam_from_world = inverse(T_world_from_cam)
        lift = -inst.info.min_xyz[2]  # rest the instrument on the drape
        T_world_from_obj = make_T(rotation_exp(np.array([0.0, 0.0, 0.5])), np.array([20, 10, lift]))
        cam = Camera(K, W, H, T_cam_from_world)
        # clutter away from the screwdriver: forceps and a white gauze pad
        other = bundled_instrument("forceps")
        r.add_mesh("other", other.render_mesh)
        gauze = trimesh.creation.box((60.0, 45.0, 6.0))
        gauze.visual.vertex_colors = np.array([235, 235, 228, 255], np.uint8)
        r.add_mesh("gauze", gauze)
        T_other = make_T(rotation_exp(np.array([0, 0, -1.2])), np.array([-180, 120, 5.0]))
        T_gauze = make_T(rotation_exp(np.array([0, 0, 0.3])), np.array([200, -90, 3.0]))
        items = [
            RenderItem("drape", T_cam_from_world, 1),
            RenderItem("tool", T_cam_from_world @ T_world_from_obj, 2),
            RenderItem("other", T_cam_from_world @ T_other, 3),
            RenderItem("gauze", T_cam_from_world @ T_gauze, 4),
        ]
        out = r.render(items, cam, light=Light(direction_cam=(0.2, 0.6, 1.0)))
    finally:
        r.release()
    assert out.rgb is not None
    gt = out.instance == 2
    img = cv2.GaussianBlur(out.rgb.astype(np.float32), (3, 3), 0.6)
    img = np.clip(img + rng.normal(0.0, 3.0, img.shape), 0, 255).astype(np.uint8)
    depth = out.depth * (1.0 + rng.normal(0.0, 0.002, out.depth.shape)).astype(np.float32)
    return View(0, cam, img, depth.astype(np.float32)), gt


@pytest.fixture(scope="module")
def scene() -> tuple[View, np.ndarray]:
    return render_scene()


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.count_nonzero(a & b) / max(np.count_nonzero(a | b), 1))


def _check_masklets(ms: list[Masklet], view: View, cap: int) -> None:
    assert 0 < len(ms) <= cap
    for m in ms:
        assert m.cam_id == view.cam_id
        assert m.mask.shape == (H, W) and m.mask.dtype == bool and m.mask.any()
        assert m.bbox_xywh == Masklet.from_mask(0, m.mask).bbox_xywh
        assert 0.0 <= m.score <= 1.0 and m.class_scores == {}
    scores = [m.score for m in ms]
    assert scores == sorted(scores, reverse=True)


def test_registry_names_and_errors() -> None:
    assert {"classical", "sam2"} <= set(available_proposers())
    p = create_proposer("classical")
    assert isinstance(p, ClassicalProposer) and isinstance(p, Proposer) and p.name == "classical"
    assert create_proposer("classical", max_masklets=7).config.max_masklets == 7  # type: ignore[attr-defined]
    cfg = ClassicalProposerConfig(levels=(3.0,))
    assert create_proposer("classical", config=cfg).config is cfg  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match=r"unknown proposer 'slic'.*classical.*sam2"):
        create_proposer("slic")
    with pytest.raises(ValueError, match="not both"):
        create_proposer("classical", config=cfg, max_masklets=3)
    with pytest.raises(ValueError, match="classical proposer"):
        create_proposer("classical", no_such_field=1)
    with pytest.raises(ValueError, match="config must be a ClassicalProposerConfig"):
        create_proposer("classical", config=object())


def test_sam2_backend_fails_with_an_actionable_error() -> None:
    try:
        import toolsight.detection.proposals.sam2  # noqa: F401
    except ImportError:
        with pytest.raises(ProposerUnavailableError, match="Sam2Proposer"):
            create_proposer("sam2")
        return
    # the module exists: without model files it must say which files it needs
    with pytest.raises(Exception, match=r"(?i)sam2|encoder|onnx"):
        create_proposer("sam2", models_dir="/nonexistent/models")


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("levels", ()),
        ("levels", (0.0, 2.0)),
        ("hysteresis", 0.5),
        ("link_radii_px", (-1,)),
        ("min_area_px", 0),
        ("max_area_frac", 0.0),
        ("max_masklets", 0),
        ("dedup_iou", 1.5),
        ("bg_kernels_px", (1,)),
        ("base_edge_thresh", 0.0),
    ],
)
def test_config_validation_names_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        ClassicalProposerConfig(**{field: value})  # type: ignore[arg-type]


@pytest.mark.parametrize("use_depth", [True, False])
def test_thin_instrument_is_one_whole_masklet(
    scene: tuple[View, np.ndarray], use_depth: bool
) -> None:
    view, gt = scene
    assert 300 < gt.sum() < 6000  # a small, thin object: grip plus a 1-3 px steel shaft
    if not use_depth:
        view = View(view.cam_id, view.camera, view.rgb, None)
    p = ClassicalProposer()
    ms = p.propose(view)
    _check_masklets(ms, view, p.config.max_masklets)
    ious = [_iou(m.mask, gt) for m in ms]
    k = int(np.argmax(ious))
    best = ms[k]
    assert max(ious) >= 0.8, f"best IoU {max(ious):.2f}"
    # whole: the best masklet spans the instrument's full length (grip and shaft together)
    ys, xs = np.nonzero(gt)
    gt_len = np.hypot(np.ptp(xs), np.ptp(ys))
    bys, bxs = np.nonzero(best.mask)
    assert np.hypot(np.ptp(bxs), np.ptp(bys)) >= 0.9 * gt_len
    # and it is among the best-ranked proposals
    assert k < 10


def test_deterministic(scene: tuple[View, np.ndarray]) -> None:
    view, _ = scene
    a = ClassicalProposer().propose(view)
    b = create_proposer("classical").propose(view)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.mask, y.mask) and x.score == y.score and x.bbox_xywh == y.bbox_xywh


def test_uniform_and_empty_images_give_few_masklets() -> None:
    rng = np.random.default_rng(0)
    cam = Camera(K, W, H)
    uniform = np.full((H, W, 3), (40, 120, 140), np.uint8)
    noisy = np.clip(uniform + rng.normal(0, 4.0, uniform.shape), 0, 255).astype(np.uint8)
    p = ClassicalProposer()
    for rgb in (uniform, noisy, np.zeros((H, W, 3), np.uint8)):
        for depth in (None, np.zeros((H, W), np.float32), np.full((H, W), 900.0, np.float32)):
            ms = p.propose(View(1, cam, rgb, depth))
            assert len(ms) <= 3
            assert all(m.cam_id == 1 for m in ms)
    tiny = Camera(np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]]), 32, 24)
    assert isinstance(p.propose(View(0, tiny, np.zeros((24, 32, 3), np.uint8))), list)


def test_cap_and_single_level_config(scene: tuple[View, np.ndarray]) -> None:
    view, gt = scene
    ms = ClassicalProposer(ClassicalProposerConfig(max_masklets=3)).propose(view)
    assert 1 <= len(ms) <= 3
    flat = ClassicalProposer(
        ClassicalProposerConfig(levels=(3.0,), link_radii_px=(0,), hierarchy=False)
    ).propose(view)
    assert flat and max(_iou(m.mask, gt) for m in flat) > 0.5


def test_ransac_plane_equals_the_np_cross_reference() -> None:
    """`fit_plane_ransac` computes all hypotheses' normals at once; the same plane as the
    per-hypothesis np.cross loop it replaced."""
    rng = np.random.default_rng(5)
    xy = rng.uniform(-300, 300, size=(3000, 2))
    z = 900 + 0.2 * xy[:, 0] - 0.1 * xy[:, 1] + rng.normal(0, 1.5, 3000)
    pts = np.column_stack([xy, z])
    pts[:500, 2] -= rng.uniform(20, 80, 500)  # objects above the plane

    def reference(pts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        tol = 8.0 * (pts[:, 2] / 1000.0) ** 2 + 1.0
        best_inl, best = -1, None
        for a, b, c in rng.integers(0, len(pts), size=(64, 3)):
            nrm = np.cross(pts[b] - pts[a], pts[c] - pts[a])
            s = float(np.linalg.norm(nrm))
            if s < 1e-6:
                continue
            nrm = nrm / s
            inl = int(np.count_nonzero(np.abs(pts @ nrm - nrm @ pts[a]) < tol))
            if inl > best_inl:
                best_inl, best = inl, np.append(nrm, -nrm @ pts[a])
        assert best is not None
        q = pts[np.abs(pts @ best[:3] + best[3]) < tol]
        c = q.mean(axis=0)
        nrm = np.linalg.svd(q - c, full_matrices=False)[2][2]
        best = np.append(nrm, -nrm @ c)
        return -best if best[3] < 0 else best

    got = fit_plane_ransac(pts, np.random.default_rng(0))
    assert got is not None
    np.testing.assert_array_equal(got, reference(pts, np.random.default_rng(0)))
