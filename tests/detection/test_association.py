"""Multi-view association (docs/architecture.md step 4): triangulation and the clustering
criteria."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from toolsight.detection.association import AssociationConfig, associate, calibration_sanity
from toolsight.detection.types import Instance3D, Masklet
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at
from toolsight.presets import ROBUST

W, H = 640, 480


def _rig(n: int = 4, distance: float = 1000.0) -> dict[int, Camera]:
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    cams = {}
    for c in range(n):
        az = 2 * np.pi * c / n + 0.3
        eye = distance * np.array([np.cos(az) * 0.7, np.sin(az) * 0.7, 0.71])
        T_world_from_cam = look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        cams[c] = Camera(K, W, H, inverse(T_world_from_cam))
    return cams


def _masklet(
    cam_id: int, cam: Camera, X: np.ndarray, scores: dict[int, float], r: int = 6
) -> Masklet:
    """A square masklet whose bbox centre is the (rounded) projection of world point X."""
    uv, z = cam.project(np.asarray(X, dtype=np.float64)[None])
    assert z[0] > 0
    u, v = np.round(uv[0]).astype(int)
    mask = np.zeros((H, W), bool)
    mask[v - r : v + r + 1, u - r : u + r + 1] = True
    m = Masklet.from_mask(cam_id, mask)
    m.class_scores = dict(scores)
    return m


def test_triangulates_known_points_and_reports_small_miss_distances() -> None:
    cams = _rig(4)
    pa, pb = np.array([-150.0, 40.0, 20.0]), np.array([180.0, -60.0, 0.0])
    ms = []
    for c, cam in cams.items():
        ms.append(_masklet(c, cam, pa, {1: 0.9}))
        ms.append(_masklet(c, cam, pb, {2: 0.8}))
    inst = associate(ms, cams, {1: 150.0, 2: 150.0})
    assert len(inst) == 2
    by_obj = {i.obj_id: i for i in inst}
    np.testing.assert_allclose(by_obj[1].center_world, pa, atol=3.0)
    np.testing.assert_allclose(by_obj[2].center_world, pb, atol=3.0)
    assert all(i.cam_ids == [0, 1, 2, 3] for i in inst)
    assert inst[0].obj_id == 1 and inst[0].score == pytest.approx(0.81)  # best pair S_p
    assert 0.0 <= calibration_sanity(inst) < 2.0
    assert np.isnan(calibration_sanity([]))


def test_never_two_masklets_of_one_view_in_a_cluster() -> None:
    cams = _rig(3)
    # two instances of one class, closer than the diameter
    p1, p2 = np.array([0.0, 0.0, 0.0]), np.array([60.0, 0.0, 0.0])
    ms = [_masklet(c, cam, p, {1: s}) for c, cam in cams.items() for p, s in ((p1, 0.9), (p2, 0.7))]
    inst = associate(ms, cams, {1: 150.0})
    for i in inst:
        assert len(i.masklets) == len({m.cam_id for m in i.masklets.values()})
        for cam_id, m in i.masklets.items():
            assert m.cam_id == cam_id
    clustered = [id(m) for i in inst for m in i.masklets.values()]
    assert len(clustered) == len(set(clustered))  # a masklet is in at most one instance
    assert len(inst) >= 2


def test_never_mixed_classes() -> None:
    cams = _rig(4)
    p1, p2 = np.array([0.0, 0.0, 0.0]), np.array([25.0, 10.0, 0.0])
    ms = []
    for c, cam in cams.items():
        ms.append(_masklet(c, cam, p1, {1: 0.9}))
        ms.append(_masklet(c, cam, p2, {2: 0.85}))
    inst = associate(ms, cams, {1: 200.0, 2: 200.0})
    assert sorted(i.obj_id for i in inst) == [1, 2]
    for i in inst:
        assert all(set(m.class_scores) == {i.obj_id} for m in i.masklets.values())
        assert len(i.masklets) == 4


def test_never_wider_than_the_diameter() -> None:
    cams = _rig(4)
    pts = [np.array([x, 0.0, 0.0]) for x in (-240.0, 0.0, 240.0)]
    ms = [
        _masklet(c, cam, p, {1: 0.9 - 0.1 * k})
        for c, cam in cams.items()
        for k, p in enumerate(pts)
    ]
    diam = 150.0
    inst = associate(ms, cams, {1: diam})
    assert len(inst) == 3
    for i in inst:
        d = np.linalg.norm(np.array(pts) - i.center_world, axis=1)
        assert d.min() < 5.0  # each cluster sits on one object
        assert len(i.masklets) == 4


def test_closest_admissible_cluster_is_joined() -> None:
    # a second pair of the same instance must join it, not start a new cluster
    cams = _rig(4)
    p = np.array([10.0, -20.0, 5.0])
    ms = [_masklet(c, cam, p, {3: 0.6 + 0.05 * c}) for c, cam in cams.items()]
    inst = associate(ms, cams, {3: 120.0})
    assert len(inst) == 1 and inst[0].cam_ids == [0, 1, 2, 3]
    assert len(inst[0].miss_distances) == 6  # all pairs accepted (both members in the cluster)


def test_class_scores_combine_by_product_and_argmax() -> None:
    cams = _rig(2)
    p = np.zeros(3)
    a = _masklet(0, cams[0], p, {1: 0.8, 2: 0.7})
    b = _masklet(1, cams[1], p, {1: 0.5, 2: 0.75})
    inst = associate([a, b], cams, {1: 150.0, 2: 150.0})
    assert len(inst) == 1
    assert inst[0].obj_id == 2 and inst[0].score == pytest.approx(0.7 * 0.75)


def test_miss_distance_and_depth_gates_reject_chance_crossings() -> None:
    cams = _rig(2)
    a = _masklet(0, cams[0], np.array([0.0, 0.0, 0.0]), {1: 0.9})
    # another point, off the plane of both camera centres and the first point: the rays miss
    off = 250.0 * np.array([-np.sin(0.3), np.cos(0.3), 0.0])
    b = _masklet(1, cams[1], off, {1: 0.9})
    assert len(associate([a, b], cams, {1: 150.0})) == 1  # the paper's algorithm pairs them
    gated = associate([a, b], cams, {1: 150.0}, AssociationConfig(max_miss_fraction=0.3))
    assert gated == []
    # depth gate: the measured depth of masklet a says the object is 300 mm nearer than the pair
    depth0 = np.zeros((H, W), np.float32)
    depth0[a.mask] = 700.0
    c = _masklet(1, cams[1], np.zeros(3), {1: 0.9})
    cfg = AssociationConfig(depth_tolerance_fraction=0.5)
    assert associate([a, c], cams, {1: 150.0}, cfg, depths={0: depth0, 1: None}) == []
    z_true = (cams[0].T_cam_from_world @ np.array([0, 0, 0, 1.0]))[2]
    depth0[a.mask] = z_true + 10.0
    assert len(associate([a, c], cams, {1: 150.0}, cfg, depths={0: depth0, 1: None})) == 1


def test_behind_camera_gate() -> None:
    cams = _rig(2)
    a = _masklet(0, cams[0], np.array([0.0, 0.0, 0.0]), {1: 0.9})
    b = _masklet(1, cams[1], np.array([0.0, 0.0, 0.0]), {1: 0.9})
    assert len(associate([a, b], cams, {1: 150.0}, AssociationConfig())) == 1
    near = AssociationConfig(min_depth_mm=1500.0)  # the point is ~1000 mm from both cameras
    assert associate([a, b], cams, {1: 150.0}, near) == []


def test_monocular_fallback_from_depth_and_from_apparent_size() -> None:
    cams = _rig(2)
    p = np.array([30.0, 20.0, 10.0])
    m = _masklet(0, cams[0], p, {1: 0.8}, r=20)
    z = float((cams[0].T_cam_from_world @ np.append(p, 1.0))[2])
    assert associate([m], cams, {1: 150.0}) == []  # paper: no pair, no instance
    cfg = AssociationConfig(monocular=True, monocular_min_score=0.5)
    depth = np.zeros((H, W), np.float32)
    depth[m.mask] = z
    inst = associate([m], cams, {1: 150.0}, cfg, depths={0: depth})
    assert len(inst) == 1 and inst[0].cam_ids == [0] and inst[0].miss_distances == []
    np.testing.assert_allclose(inst[0].center_world, p, atol=2.0)
    assert inst[0].score == pytest.approx(0.8**2 * cfg.monocular_factor)
    # without depth: the distance at which a 41 px long mask is `length` mm long
    length = 41.0 * z / 600.0
    inst = associate([m], cams, {1: 150.0}, cfg, lengths_mm={1: length})
    assert len(inst) == 1
    assert (
        abs(
            np.linalg.norm(inst[0].center_world - cams[0].center_world)
            - np.linalg.norm(p - cams[0].center_world)
        )
        < 0.1 * z
    )
    low = AssociationConfig(monocular=True, monocular_min_score=0.9)
    assert associate([m], cams, {1: 150.0}, low, depths={0: depth}) == []


def test_support_rescoring_ranks_by_views_and_keeps_classes() -> None:
    cams = _rig(4)
    p3, p2, p1 = np.array([-200.0, 0, 0]), np.array([200.0, 0, 0]), np.array([0.0, 200, 0])
    ms = [_masklet(c, cams[c], p3, {1: 0.7}) for c in (0, 1, 2)]
    ms += [_masklet(c, cams[c], p2, {2: 0.8}) for c in (0, 1)]
    ms += [_masklet(3, cams[3], p1, {3: 0.9})]
    diam = {1: 150.0, 2: 150.0, 3: 150.0}
    paper = associate(ms, cams, diam)
    assert [i.obj_id for i in paper] == [2, 1]  # ranked by best pair S_p; single view dropped
    cfg = AssociationConfig(rescore="support", monocular=True, support_views=3)
    inst = associate(ms, cams, diam, cfg)
    assert [i.obj_id for i in inst] == [1, 2, 3]  # three views beat two beat one
    assert inst[0].score == pytest.approx(0.7**2)
    for i in inst:
        assert all(
            m.best_class is not None and m.best_class[0] == i.obj_id for m in i.masklets.values()
        )


def test_robust_preset_matches_the_paper_on_clean_input() -> None:
    cams = _rig(4)
    pa = np.array([-100.0, 0.0, 0.0])
    ms = [_masklet(c, cam, pa, {1: 0.9}) for c, cam in cams.items()]
    inst = associate(ms, cams, {1: 150.0}, ROBUST)
    assert len(inst) == 1 and inst[0].cam_ids == [0, 1, 2, 3]
    np.testing.assert_allclose(inst[0].center_world, pa, atol=3.0)


def test_invalid_inputs_name_the_argument() -> None:
    cams = _rig(2)
    m = _masklet(0, cams[0], np.zeros(3), {1: 0.9})
    with pytest.raises(ValueError, match="cameras"):
        associate([m], {1: cams[1]}, {1: 150.0})
    with pytest.raises(ValueError, match="diameters"):
        associate([m, _masklet(1, cams[1], np.zeros(3), {1: 0.9})], cams, {})
    with pytest.raises(ValueError, match="rescore"):
        AssociationConfig(rescore="vote")


def test_metric_rescore_uses_the_triangulated_distance_and_keeps_classes() -> None:
    from toolsight.data.frameset import View
    from toolsight.detection.association import instance_score, metric_rescore
    from toolsight.detection.descriptors.classical import ClassicalDescriptor
    from toolsight.detection.scoring import ScoringConfig, TemplateBank, score_view
    from toolsight.detection.templates import TemplateConfig, build_templates
    from toolsight.geometry.se3 import make_T
    from toolsight.instruments import bundled_instruments
    from toolsight.render import RenderItem, create_renderer

    r = create_renderer("egl")
    try:
        insts = bundled_instruments()[2:5]
        d = ClassicalDescriptor()
        bank = TemplateBank.from_sets(
            [build_templates(i, r, TemplateConfig(n_views=42, crop_size=96), d) for i in insts]
        )
        inst = insts[1]
        r.add_mesh("q", inst.render_mesh)
        cams = _rig(2, distance=900.0)
        T_world_from_obj = make_T(np.eye(3), np.array([0.0, 0.0, 10.0]))
        views, ms = {}, []
        for c, cam in cams.items():
            out = r.render([RenderItem("q", cam.T_cam_from_world @ T_world_from_obj, 1)], cam)
            assert out.rgb is not None and out.mask.sum() > 100
            views[c] = View(c, cam, out.rgb, None)  # RGB only
            m = Masklet.from_mask(c, out.mask)
            ms += score_view([m], views[c], d, bank, ScoringConfig(threshold=0.0))
        cfg = AssociationConfig(rescore="support", support_views=2)
        found = associate(ms, cams, {i.obj_id: i.diameter for i in insts}, cfg)
        assert len(found) == 1 and len(found[0].masklets) == 2
        obj = found[0].obj_id
        before = {c: dict(m.class_scores) for c, m in found[0].masklets.items()}
        good = metric_rescore(found, views, d, bank, cfg)[0]
        assert good.obj_id == obj
        assert all(set(m.class_scores) == set(before[c]) for c, m in good.masklets.items())
        assert good.score == pytest.approx(instance_score(obj, good.masklets, cfg))
        good_score = good.score
        # the same masklets placed at twice the distance look twice as large: a worse match
        far = Instance3D(obj, 2.0 * good.center_world - cams[0].center_world, 0.0, good.masklets)
        bad = metric_rescore([far], views, d, bank, cfg)[0]
        assert bad.score < good_score
    finally:
        r.release()


def test_own_class_only_never_changes_a_masklets_class() -> None:
    """Two views see one object; view 0 scores it class 2 best, view 1 class 1 best, and the
    product favours class 1 (0.6*0.9 > 0.5*0.45). The paper's argmax of products puts view 0's
    masklet into a class-1 instance; `own_class_only` keeps each masklet in its own class."""
    cams = _rig(2)
    p = np.array([0.0, 50.0, 10.0])
    ms = [
        _masklet(0, cams[0], p, {1: 0.6, 2: 0.65}),
        _masklet(1, cams[1], p, {1: 0.9, 2: 0.45}),
    ]
    diam = {1: 150.0, 2: 150.0}
    paper = associate(ms, cams, diam)
    assert len(paper) == 1 and paper[0].obj_id == 1 and paper[0].cam_ids == [0, 1]
    cfg = AssociationConfig(own_class_only=True, monocular=True, rescore="support")
    inst = associate(ms, cams, diam, cfg)
    assert sorted((i.obj_id, tuple(i.cam_ids)) for i in inst) == [(1, (1,)), (2, (0,))]
    for i in inst:
        for m in i.masklets.values():
            assert m.best_class is not None and m.best_class[0] == i.obj_id


def test_member_detection_scores_are_own_score_times_support() -> None:
    """Under "support" each member keeps its own S_c (times support(k)) as its detection score,
    so a good mask in a cluster is not scored like its weakest co-member."""
    cams = _rig(4)
    p = np.array([30.0, -20.0, 5.0])
    sc = {0: 0.95, 1: 0.6, 2: 0.8}
    ms = [_masklet(c, cams[c], p, {1: s}) for c, s in sc.items()]
    lone = _masklet(3, cams[3], np.array([-250.0, 200.0, 0.0]), {2: 0.9})
    for m in (*ms, lone):  # descriptor scores (evidence = S_c, no quality factor)
        m.class_evidence = dict(m.class_scores)
    cfg = AssociationConfig(rescore="support", monocular=True, support_views=3)
    inst = associate([*ms, lone], cams, {1: 150.0, 2: 150.0}, cfg)
    three = next(i for i in inst if i.obj_id == 1)
    assert three.cam_ids == [0, 1, 2]
    for c, s in sc.items():
        assert three.detection_score(c) == pytest.approx(s)
    assert three.score == pytest.approx(np.mean(list(sc.values())) ** 2)
    one = next(i for i in inst if i.obj_id == 2)
    assert one.detection_score(3) == pytest.approx(0.9 * cfg.monocular_factor)
    # a two-view instance: support(2) = monocular_factor ** (1 / 2)
    two = associate(ms[:2], cams, {1: 150.0}, cfg)
    assert two[0].detection_score(0) == pytest.approx(0.95 * 0.5**0.5)
    # member_factor sets the detection scores' support, the instance score keeps monocular_factor
    mild = AssociationConfig(rescore="support", monocular=True, member_factor=0.95)
    one = next(i for i in associate([*ms, lone], cams, {1: 150.0, 2: 150.0}, mild) if i.obj_id == 2)
    assert one.detection_score(3) == pytest.approx(0.9 * 0.95)
    assert one.score == pytest.approx(0.9**2 * 0.5)
    with pytest.raises(ValueError, match="member_factor"):
        AssociationConfig(member_factor=1.5)
    # without "support" the instance score is every member's detection score
    paper = associate(ms, cams, {1: 150.0})
    assert all(paper[0].detection_score(c) == paper[0].score for c in sc)


def test_member_blend_pools_the_views_evidence_from_three_views_on() -> None:
    """member_blend w: a member of a >= 3-view instance scores own S_c * (E / e)^w * support
    (e its class evidence, E the members' mean); 2-view instances keep their own S_c unless
    member_promote lifts the weaker one; classes are unchanged."""
    cams = _rig(4)
    p = np.array([30.0, -20.0, 5.0])
    sc = {0: 0.95, 1: 0.6, 2: 0.8}
    ms = [_masklet(c, cams[c], p, {1: s}) for c, s in sc.items()]
    for m in ms:  # evidence = S_c (no proposal-quality factor)
        m.class_evidence = dict(m.class_scores)
    mean = float(np.mean(list(sc.values())))
    cfg = AssociationConfig(rescore="support", monocular=True, support_views=3, member_blend=0.5)
    inst = associate(ms, cams, {1: 150.0}, cfg)
    assert len(inst) == 1 and inst[0].obj_id == 1 and inst[0].cam_ids == [0, 1, 2]
    for c, s in sc.items():
        assert inst[0].detection_score(c) == pytest.approx(s**0.5 * mean**0.5)
    assert inst[0].score == pytest.approx(mean**2)  # the instance score is not blended
    two = associate(ms[:2], cams, {1: 150.0}, cfg)[0]
    assert two.detection_score(0) == pytest.approx(0.95 * 0.5**0.5)  # own S_c * support(2)
    # member_promote: a 2-view pair can lift its weaker mask, never lower the stronger one
    up = associate(ms[:2], cams, {1: 150.0}, replace(cfg, member_promote=0.5))[0]
    sup2, mean2 = 0.5**0.5, (0.95 + 0.6) / 2
    assert up.detection_score(0) == pytest.approx(0.95 * sup2)
    assert up.detection_score(1) == pytest.approx((0.6 * mean2) ** 0.5 * sup2)
    for i in (inst[0], two, up):
        assert all(m.best_class == (1, m.class_scores[1]) for m in i.masklets.values())
    for bad in (
        dict(member_blend=1.5),
        dict(member_blend_views=1),
        dict(member_promote=-0.1),
        dict(member_rescore_min_views=1),
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            AssociationConfig(**bad)  # type: ignore[arg-type]


def test_pooling_uses_class_evidence_and_keeps_each_masks_proposal_quality() -> None:
    """Pooling scales a member's own S_c by (mean evidence / own evidence)^w: the quality
    factor S_c carries on top of the evidence stays the member's own."""
    cams = _rig(4)
    p = np.array([30.0, -20.0, 5.0])
    ev = {0: 0.9, 1: 0.6, 2: 0.75}
    quality = {0: 0.5, 1: 1.0, 2: 0.8}  # S_c = evidence * quality factor
    ms = []
    for c, e in ev.items():
        m = _masklet(c, cams[c], p, {1: e * quality[c]})
        m.class_evidence = {1: e}
        ms.append(m)
    mean = float(np.mean(list(ev.values())))
    cfg = AssociationConfig(rescore="support", support_views=3, member_blend=0.25)
    inst = associate(ms, cams, {1: 150.0}, cfg)[0]
    for c, e in ev.items():
        assert inst.detection_score(c) == pytest.approx(e * quality[c] * (mean / e) ** 0.25)


def test_masklets_without_class_evidence_keep_their_own_scores() -> None:
    """Oracle-like masklets (class_evidence None) keep exactly their own S_c under any pooling
    and support factor (nothing to re-weigh in an exact score), and do not enter the
    co-members' mean evidence; a member with evidence in the same instance is re-scored."""
    cams = _rig(4)
    p = np.array([30.0, -20.0, 5.0])
    sc = {0: 0.95, 1: 0.6, 2: 0.8}
    ms = [_masklet(c, cams[c], p, {1: s}) for c, s in sc.items()]
    own = AssociationConfig(rescore="support", support_views=3, member_factor=0.9)
    for cfg in (own, replace(own, member_blend=0.5), replace(own, member_promote=1.0)):
        for k in (2, 3):
            inst = associate(ms[:k], cams, {1: 150.0}, cfg)[0]
            for c in inst.cam_ids:
                assert inst.detection_score(c) == sc[c]
    # one member with evidence, two without: it alone is re-scored (support of 3 views = 1,
    # pooling over its own evidence only = 1), the others keep their S_c
    ms[0].class_evidence = {1: 0.95}
    inst = associate(ms[:2], cams, {1: 150.0}, replace(own, member_promote=1.0))[0]
    assert inst.detection_score(1) == sc[1]
    assert inst.detection_score(0) < sc[0]  # support(2) with member_factor 0.9 < 1
    inst = associate(ms, cams, {1: 150.0}, replace(own, member_blend=0.5))[0]
    for c in sc:
        assert inst.detection_score(c) == pytest.approx(sc[c])


def test_two_camera_frame_sets_keep_the_single_view_scores() -> None:
    """member_rescore_min_views=3: with two cameras every member's detection score is its own
    S_c (no support factor, no pooling), so the detections rank as the single-view ones; with
    a third camera the same masklets are re-scored again."""
    rig = _rig(4)
    p, q = np.array([30.0, -20.0, 5.0]), np.array([-200.0, 150.0, 0.0])
    pair = [_masklet(0, rig[0], p, {1: 0.9}), _masklet(1, rig[1], p, {1: 0.5})]
    lone = _masklet(0, rig[0], q, {2: 0.7})
    for m in (*pair, lone):
        m.class_evidence = dict(m.class_scores)
    cfg = replace(ROBUST, member_rescore_min_views=3, member_promote=0.5)
    cams2 = {c: rig[c] for c in (0, 1)}
    inst = associate([*pair, lone], cams2, {1: 150.0, 2: 150.0}, cfg)
    scores = {(i.obj_id, c): i.detection_score(c) for i in inst for c in i.masklets}
    assert scores == pytest.approx({(1, 0): 0.9, (1, 1): 0.5, (2, 0): 0.7})
    two = next(i for i in inst if i.obj_id == 1)
    assert two.cam_ids == [0, 1]
    assert two.score == pytest.approx(0.7**2 * cfg.monocular_factor**0.5)  # keeps its support
    # a third camera in the rig: support and promote-only pooling apply again
    cams3 = {c: rig[c] for c in (0, 1, 2)}
    inst3 = associate([*pair, lone], cams3, {1: 150.0, 2: 150.0}, cfg)
    s3 = {(i.obj_id, c): i.detection_score(c) for i in inst3 for c in i.masklets}
    mf = float(cfg.member_factor or 0.0)
    assert s3[(2, 0)] == pytest.approx(0.7 * mf)
    assert s3[(1, 0)] == pytest.approx(0.9 * mf**0.5)
    assert s3[(1, 1)] == pytest.approx(0.5 * (0.7 / 0.5) ** 0.5 * mf**0.5)
