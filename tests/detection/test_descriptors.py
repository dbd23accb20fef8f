"""Descriptor registry, `crop_masklet` and the classical descriptor's behaviour."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.conftest import require_gl
from toolsight.detection.descriptors import (
    DescriptorUnavailableError,
    MaskedCrop,
    available_descriptors,
    create_descriptor,
    crop_masklet,
)
from toolsight.detection.descriptors.base import median_1d
from toolsight.detection.descriptors.classical import ClassicalConfig, ClassicalDescriptor
from toolsight.detection.scoring import TemplateBank, class_scores
from toolsight.detection.templates import TemplateConfig, build_templates
from toolsight.geometry.camera import Camera
from toolsight.instruments import bundled_instruments
from toolsight.render import Light, RenderItem, create_renderer


def _bar_crop(angle_deg: float = 0.0, S: int = 128, mm_per_px: float | None = None) -> MaskedCrop:
    """A textured, asymmetric 'instrument': a bar with a ring at one end."""
    mask = np.zeros((S, S), np.uint8)
    c = S // 2
    cv2.rectangle(mask, (c - 45, c - 4), (c + 30, c + 4), 1, -1)
    cv2.circle(mask, (c + 38, c), 12, 1, -1)
    cv2.circle(mask, (c + 38, c), 5, 0, -1)
    rgb = np.zeros((S, S, 3), np.uint8)
    rgb[..., 0] = 120 + (np.arange(S)[None, :] % 16) * 6
    rgb[..., 1] = 140
    rgb[..., 2] = 160
    M = cv2.getRotationMatrix2D((c - 0.5, c - 0.5), angle_deg, 1.0)
    mask = cv2.warpAffine(mask, M, (S, S), flags=cv2.INTER_NEAREST) > 0
    rgb = cv2.warpAffine(rgb, M, (S, S), flags=cv2.INTER_LINEAR)
    return MaskedCrop(rgb, mask, mm_per_px)


def test_registry_names_versions_and_errors() -> None:
    assert {"classical", "dinov2"} <= set(available_descriptors())
    d = create_descriptor("classical")
    assert d.name == "classical" and isinstance(d.version, str) and d.version
    d2 = create_descriptor("classical", w_hue=0.0)
    assert d2.version != d.version  # settings are part of the cache key
    assert create_descriptor("classical", config=ClassicalConfig()).version == d.version
    with pytest.raises(ValueError, match="unknown descriptor"):
        create_descriptor("sift")
    with pytest.raises(ValueError, match="not both"):
        create_descriptor("classical", config=ClassicalConfig(), w_hue=0.0)
    with pytest.raises(ValueError, match="classical descriptor"):
        create_descriptor("classical", no_such_field=1)
    try:
        import toolsight.detection.descriptors.dinov2  # noqa: F401
    except ImportError:
        with pytest.raises(DescriptorUnavailableError, match="descriptors.dinov2"):
            create_descriptor("dinov2", model_path="/nonexistent.onnx")


def test_describe_shapes_norms_and_empty_masks() -> None:
    d = ClassicalDescriptor()
    empty = MaskedCrop(np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64), bool))
    D = d.describe([_bar_crop(), _bar_crop(mm_per_px=1.0), empty])
    assert D.shape == (3, d.dim) and D.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(D[:2], axis=1), 1.0, atol=1e-5)
    assert not D[2].any()
    with pytest.raises(ValueError, match="MaskedCrop"):
        d.describe([np.zeros((8, 8))])  # type: ignore[list-item]


def test_in_plane_rotation_and_scale_invariance() -> None:
    d = ClassicalDescriptor()
    ref = d.describe([_bar_crop(0.0)])[0]
    for angle in (37.0, 90.0, 180.0, 251.0):
        assert float(d.describe([_bar_crop(angle)])[0] @ ref) > 0.9, angle
    # the same shape at half the resolution (no metric scale): still the same descriptor
    small = _bar_crop(0.0)
    half = MaskedCrop(
        cv2.resize(small.rgb, (64, 64), interpolation=cv2.INTER_AREA),
        cv2.resize(small.mask.astype(np.float32), (64, 64), interpolation=cv2.INTER_AREA) > 0.5,
    )
    assert float(d.describe([half])[0] @ ref) > 0.9


def test_metric_size_separates_same_shape_different_size() -> None:
    d = ClassicalDescriptor()
    a, b, c = d.describe(
        [_bar_crop(mm_per_px=1.0), _bar_crop(mm_per_px=1.05), _bar_crop(mm_per_px=2.0)]
    )
    assert a @ b > 0.98
    # twice the physical size: the size block is nearly orthogonal, so the whole descriptor
    # loses about that block's weight share of similarity
    sl = d.block_slices["size"]
    unit = [v[sl] / np.linalg.norm(v[sl]) for v in (a, b, c)]
    assert unit[0] @ unit[1] > 0.95 and unit[0] @ unit[2] < 0.2
    cfg = d.config
    share = cfg.w_size / sum(
        (cfg.w_silhouette, cfg.w_profile, cfg.w_scalars, cfg.w_hog, cfg.w_hue, cfg.w_size)
    )
    assert a @ b - a @ c > 0.6 * share


def test_crop_masklet_scale_from_depth_and_known_distance() -> None:
    K = np.array([[500.0, 0, 99.5], [0, 500.0, 79.5], [0, 0, 1]])
    cam = Camera(K, 200, 160)
    rgb = np.full((160, 160 + 40, 3), 90, np.uint8)
    mask = np.zeros((160, 200), bool)
    mask[40:80, 50:150] = True  # 100 x 40 px
    depth = np.where(mask, 800.0, 0.0).astype(np.float32)
    c = crop_masklet(rgb, mask, depth, cam, crop_size=64, margin=0.1)
    side = int(np.ceil(100 * 1.2))
    assert c.mask.shape == (64, 64) and c.rgb.dtype == np.uint8
    assert c.mm_per_px == pytest.approx(800.0 / 500.0 * side / 64)
    c2 = crop_masklet(rgb, mask, depth, cam, crop_size=64, margin=0.1, distance_mm=400.0)
    assert c2.mm_per_px == pytest.approx(c.mm_per_px / 2)
    assert crop_masklet(rgb, mask, None, cam).mm_per_px is None
    assert crop_masklet(rgb, mask, np.zeros_like(depth), cam).mm_per_px is None  # no valid depth
    # the mask's 100 mm-equivalent extent survives the crop: 100 px * 800 / 500 = 160 mm
    L = c.mask.any(axis=0).sum() * c.mm_per_px
    assert L == pytest.approx(160.0, rel=0.05)
    with pytest.raises(ValueError, match="masklet_mask"):
        crop_masklet(rgb, mask[:10], None, cam)
    with pytest.raises(ValueError, match="empty"):
        crop_masklet(rgb, np.zeros_like(mask), None, cam)


@pytest.fixture(scope="module")
def rendered_setup() -> tuple:
    require_gl()
    r = create_renderer("egl")
    insts = bundled_instruments()
    d = ClassicalDescriptor()
    cfg = TemplateConfig(n_views=42, crop_size=96)
    sets = [build_templates(i, r, cfg, d) for i in insts]
    yield r, insts, d, sets
    r.release()


def test_template_crop_scored_against_itself_is_the_top_match(rendered_setup: tuple) -> None:
    _, _, d, sets = rendered_setup
    bank = TemplateBank.from_sets(sets)
    for ts in sets[:3]:
        q = d.describe([ts.crop(i) for i in range(0, ts.n_views, 7)])
        np.testing.assert_allclose(q, ts.descriptors[::7], atol=1e-5)  # deterministic
        sims = q @ bank.descriptors.T  # every variant of every template of every instrument
        k = bank.obj_ids.index(ts.obj_id)
        V = bank.n_variants[k]
        best = np.argmax(sims, axis=1)
        # the best row is one of this template's own variants (variant 0 ties with the
        # others only when they are identical), with similarity 1
        assert np.all((best - bank.offsets[k]) // V == np.arange(0, ts.n_views, 7))
        np.testing.assert_allclose(sims.max(axis=1), 1.0, atol=1e-5)


def test_rendered_queries_classify_far_above_chance(rendered_setup: tuple) -> None:
    """Off-grid poses, another light, random background, gain and noise; measured top-1 accuracy
    over the 8 bundled instruments (chance 1/8) — with metric scale from depth and without."""
    r, insts, d, sets = rendered_setup
    bank = TemplateBank.from_sets(sets)
    rng = np.random.default_rng(7)
    K = np.array([[1100.0, 0, 127.5], [0, 1100.0, 127.5], [0, 0, 1]])
    cam = Camera(K, 256, 256)
    hits = {True: 0, False: 0}
    n = 0
    for inst in insts:
        key = f"query/{inst.obj_id}"
        r.add_mesh(key, inst.render_mesh)
        for _ in range(4):
            T = np.eye(4)
            T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
            T[:3, 3] = [rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(1100, 1400)]
            light = Light(
                direction_cam=(rng.normal(), rng.normal(), 1.0), ambient=0.35, diffuse=0.7
            )
            bg = tuple(int(x) for x in rng.integers(0, 255, 3))
            out = r.render([RenderItem(key, T, 1)], cam, light=light, background=bg)
            if out.mask.sum() < 40:
                continue
            assert out.rgb is not None
            noisy = out.rgb * rng.uniform(0.8, 1.2) + rng.normal(0, 5, out.rgb.shape)
            rgb = np.clip(noisy, 0, 255).astype(np.uint8)
            n += 1
            for use_depth in (True, False):
                c = crop_masklet(rgb, out.mask, out.depth if use_depth else None, cam)
                s = class_scores(d.describe([c]), bank)[0]
                hits[use_depth] += int(bank.obj_ids[int(np.argmax(s))] == inst.obj_id)
    assert n >= 24
    # measured here: ~0.9 with depth, ~0.85 without (42 templates per instrument)
    assert hits[True] / n >= 0.6
    assert hits[False] / n >= 0.5


def test_median_1d_equals_numpy_median() -> None:
    rng = np.random.default_rng(3)
    for dtype in (np.float32, np.float64):
        for n in [*range(1, 40), 1000, 1001]:
            x = (rng.random(n) * 2000).astype(dtype)
            if n % 3 == 0:
                x = np.round(x)  # ties
            assert median_1d(x) == float(np.median(x))
    with pytest.raises(ValueError, match="empty"):
        median_1d(np.zeros(0))
