"""CNOS scoring: top-k mean, threshold, per-class NMS, descriptor checks."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import require_gl
from toolsight.data.frameset import View
from toolsight.detection.descriptors.classical import ClassicalDescriptor
from toolsight.detection.scoring import (
    ScoringConfig,
    TemplateBank,
    assign_scores,
    class_scores,
    mask_iou_matrix,
    nms,
    score_view,
)
from toolsight.detection.templates import TemplateConfig, TemplateSet, build_templates
from toolsight.detection.types import Masklet
from toolsight.geometry.camera import Camera
from toolsight.instruments import bundled_instruments
from toolsight.render import RenderItem, create_renderer


def _fake_set(obj_id: int, desc: np.ndarray, name: str = "fake", version: str = "1") -> TemplateSet:
    T = len(desc)
    S = 8
    return TemplateSet(
        obj_id=obj_id,
        mesh_hash="x",
        descriptor_name=name,
        descriptor_version=version,
        config=TemplateConfig(n_views=12, crop_size=16),
        R_cam_from_obj=np.tile(np.eye(3), (T, 1, 1)),
        rgb=np.zeros((T, S, S, 3), np.uint8),
        mask=np.ones((T, S, S), bool),
        depth=np.zeros((T, S, S), np.float32),
        K=np.tile(np.eye(3), (T, 1, 1)),
        mm_per_px=np.ones(T),
        extents_mm=np.ones((T, 2), np.float32),
        descriptors=np.asarray(desc, np.float32),
        descriptor_variants=np.asarray(desc, np.float32)[:, None, :],
        diameter_mm=100.0,
    )


def _unit_rows(cos: list[float]) -> np.ndarray:
    """Template vectors with the given cosine to e0 (in the e0-e1 plane)."""
    c = np.asarray(cos)
    return np.stack([c, np.sqrt(1 - c**2), np.zeros_like(c)], axis=1)


def test_top5_mean_per_instrument() -> None:
    a = _fake_set(1, _unit_rows([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.1]))
    b = _fake_set(2, _unit_rows([0.95, 0.2, 0.3]))  # fewer than 5: mean of all
    bank = TemplateBank.from_sets([a, b])
    S = class_scores(np.array([[1.0, 0.0, 0.0]]), bank, top_k=5)
    np.testing.assert_allclose(S[0], [0.7, (0.95 + 0.2 + 0.3) / 3], atol=1e-6)
    S1 = class_scores(np.array([[1.0, 0.0, 0.0]]), bank, top_k=1)
    np.testing.assert_allclose(S1[0], [0.9, 0.95], atol=1e-6)
    assert bank.obj_ids == (1, 2) and list(bank.offsets) == [0, 7, 10]
    with pytest.raises(ValueError, match="query"):
        class_scores(np.ones((1, 4)), bank)


def test_bank_rejects_mixed_backends_and_duplicates() -> None:
    a = _fake_set(1, _unit_rows([0.5]))
    with pytest.raises(ValueError, match="different backends"):
        TemplateBank.from_sets([a, _fake_set(2, _unit_rows([0.5]), version="2")])
    with pytest.raises(ValueError, match="duplicate"):
        TemplateBank.from_sets([a, a])
    bank = TemplateBank.from_sets({1: a})
    with pytest.raises(ValueError, match="rebuild the templates"):
        bank.check_descriptor(ClassicalDescriptor())


def _box(x: int, y: int, w: int, h: int, shape: tuple[int, int] = (60, 80)) -> Masklet:
    m = np.zeros(shape, bool)
    m[y : y + h, x : x + w] = True
    return Masklet.from_mask(0, m)


def test_threshold_and_per_class_nms() -> None:
    ms = [_box(10, 10, 20, 20), _box(12, 11, 20, 20), _box(11, 10, 20, 20), _box(50, 30, 10, 10)]
    # 0 and 1 overlap, class 1; 2 overlaps too but is class 2; 3 is below the threshold
    scores = np.array([[0.8, 0.1], [0.7, 0.2], [0.3, 0.6], [0.35, 0.2]])
    cfg = ScoringConfig(threshold=0.4, nms_iou=0.5)
    kept = assign_scores(ms, scores, [1, 2], cfg)
    assert [id(m) for m in kept] == [id(ms[0]), id(ms[2])]  # best first, per-class NMS
    assert kept[0].class_scores == {1: pytest.approx(0.8)}
    assert kept[1].class_scores == {2: pytest.approx(0.6)}
    no_nms = assign_scores(ms, scores, [1, 2], ScoringConfig(threshold=0.4, nms_iou=None))
    assert len(no_nms) == 3
    full = assign_scores(ms, scores, [1, 2], ScoringConfig(threshold=0.4, keep_all_classes=True))
    assert full[0].class_scores == {1: pytest.approx(0.8), 2: pytest.approx(0.1)}
    bbox = assign_scores(ms, scores, [1, 2], ScoringConfig(threshold=0.4, nms_mode="bbox"))
    assert len(bbox) == 2
    with pytest.raises(ValueError, match="scores must be"):
        assign_scores(ms, scores[:2], [1, 2], cfg)


def test_mask_nms_uses_mask_overlap_not_boxes() -> None:
    # two L-shaped masks with the same bbox but disjoint pixels: mask IoU 0, bbox IoU 1
    a = np.zeros((40, 40), bool)
    a[0:30, 0:5] = True
    a[25:30, 0:30] = True
    b = np.zeros((40, 40), bool)
    b[0:5, 0:30] = True
    b[0:30, 25:30] = True
    ma, mb = Masklet.from_mask(0, a), Masklet.from_mask(0, b)
    assert ma.bbox_xywh == mb.bbox_xywh
    assert nms([ma, mb], np.array([0.9, 0.8]), 0.5, "mask") == [0, 1]
    assert nms([ma, mb], np.array([0.9, 0.8]), 0.5, "bbox") == [0]


def test_mask_iou_matrix_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    masks = []
    for _ in range(6):
        m = np.zeros((50, 50), bool)
        x, y = rng.integers(0, 35, 2)
        m[y : y + rng.integers(3, 15), x : x + rng.integers(3, 15)] = True
        masks.append(m)
    iou = mask_iou_matrix(masks, masks)
    for i in range(6):
        for j in range(6):
            ref = (masks[i] & masks[j]).sum() / (masks[i] | masks[j]).sum()
            assert iou[i, j] == pytest.approx(ref)


def test_score_view_classifies_a_rendered_instrument() -> None:
    require_gl()
    r = create_renderer("egl")
    try:
        insts = bundled_instruments()[:3]
        d = ClassicalDescriptor()
        sets = [build_templates(i, r, TemplateConfig(n_views=42, crop_size=96), d) for i in insts]
        bank = TemplateBank.from_sets(sets)
        K = np.array([[900.0, 0, 159.5], [0, 900.0, 119.5], [0, 0, 1]])
        cam = Camera(K, 320, 240)
        inst = insts[2]
        r.add_mesh("q", inst.render_mesh)
        T = np.eye(4)
        T[:3, :3] = sets[2].R_cam_from_obj[5]
        T[:3, 3] = [5.0, -3.0, 1150.0]
        out = r.render([RenderItem("q", T, 1)], cam, background=(40, 90, 60))
        assert out.rgb is not None
        view = View(0, cam, out.rgb, out.depth)
        junk = np.zeros((240, 320), bool)
        junk[200:230, 10:300] = True  # a long drape edge
        ms = [Masklet.from_mask(0, out.mask), Masklet.from_mask(0, junk)]
        kept = score_view(ms, view, d, bank, ScoringConfig(threshold=0.0))
        assert kept[0] is ms[0] and kept[0].best_class is not None
        assert kept[0].best_class[0] == inst.obj_id
        with pytest.raises(ValueError, match="rebuild"):
            score_view(ms, view, ClassicalDescriptor(d.config.__class__(w_hue=0.0)), bank)
        # proposal quality ** proposal_weight scales every class score, classes unchanged
        plain = ScoringConfig(threshold=0.0, nms_iou=None, keep_all_classes=True)
        weighted = ScoringConfig(
            threshold=0.0, nms_iou=None, keep_all_classes=True, proposal_weight=0.5
        )
        a = score_view([Masklet.from_mask(0, out.mask, 1.0)], view, d, bank, plain)[0]
        b = score_view([Masklet.from_mask(0, out.mask, 0.25)], view, d, bank, weighted)[0]
        assert a.class_scores.keys() == b.class_scores.keys()
        for o, v in a.class_scores.items():
            assert b.class_scores[o] == pytest.approx(v * 0.5, rel=1e-5)
        with pytest.raises(ValueError, match="proposal_weight"):
            ScoringConfig(proposal_weight=2.0)
    finally:
        r.release()


def test_template_variants_take_the_best_variant_per_template() -> None:
    a = _fake_set(1, _unit_rows([0.1, 0.2]))
    # template 0 has a second variant that matches the query exactly
    var = np.stack([_unit_rows([0.1, 0.2]), _unit_rows([1.0, 0.0])], axis=1).astype(np.float32)
    a = TemplateSet(**{**a.__dict__, "descriptor_variants": var})
    bank = TemplateBank.from_sets([a])
    assert bank.n_variants == (2,) and bank.descriptors.shape == (4, 3)
    S = class_scores(np.array([[1.0, 0.0, 0.0]]), bank, top_k=2)
    np.testing.assert_allclose(S[0], [(1.0 + 0.2) / 2], atol=1e-6)


@pytest.mark.parametrize("mode", ["mask", "bbox"])
def test_lazy_nms_equals_greedy_nms_on_the_full_iou_matrix(mode: str) -> None:
    from toolsight.detection.scoring import _bbox_iou_matrix, mask_iou_matrix, nms

    rng = np.random.default_rng(3)
    ms = []
    for _ in range(40):
        mask = np.zeros((60, 80), bool)
        x, y = rng.integers(0, 60), rng.integers(0, 45)
        mask[y : y + rng.integers(3, 15), x : x + rng.integers(3, 20)] = True
        ms.append(Masklet.from_mask(0, mask))
    scores = rng.random(len(ms))
    if mode == "bbox":
        full = _bbox_iou_matrix(ms, ms)
    else:
        full = mask_iou_matrix([m.mask for m in ms], [m.mask for m in ms])
    ref: list[int] = []
    for i in np.argsort(-scores, kind="stable"):
        if all(full[i, j] <= 0.3 for j in ref):
            ref.append(int(i))
    got = nms(ms, scores, 0.3, mode)  # type: ignore[arg-type]
    assert got == ref and len(got) < len(ms)
