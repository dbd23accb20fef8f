"""`toolsight.estimator.Estimator`: one answer per registered instrument per frame set, the
verified status of each pose, and detections rendered from the verified poses."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import PlaneScene
from toolsight.data.frameset import FrameSet
from toolsight.detection.types import Instance3D, Masklet
from toolsight.estimator import Estimator, EstimatorConfig, FrameSetEstimate
from toolsight.geometry.se3 import make_T, rotation_exp
from toolsight.instruments.bundled import bundled_instrument
from toolsight.instruments.instrument import Instrument
from toolsight.pose.acceptance import AnswerStatus, InstrumentAnswer
from toolsight.pose.pipeline import instances_from_labelled_masks
from toolsight.pose.types import PoseStatus
from toolsight.render.base import Renderer


@pytest.fixture(scope="module")
def instruments() -> list[Instrument]:
    return [bundled_instrument(n) for n in ("drill", "scalpel", "forceps")]


T_SCALPEL = make_T(rotation_exp(np.array([0.0, 0.0, 0.4])), np.array([10.0, -5.0, 0.0]))


def _labelled(fs: FrameSet, masks: dict[int, np.ndarray], *labels: Instrument) -> list[Instance3D]:
    """The instances of the scene's masks, labelled as each of `labels`."""
    return instances_from_labelled_masks(
        fs, {ins.obj_id: masks for ins in labels}, {ins.obj_id: ins.diameter for ins in labels}
    )


def _on_the_scalpels_masks(
    renderer: Renderer, instruments: list[Instrument], plane_scene: PlaneScene, *labels: Instrument
) -> tuple[FrameSetEstimate, dict[int, InstrumentAnswer], dict[int, np.ndarray]]:
    """The estimate of the scalpel at `T_SCALPEL` (scene seed 1) given its masks labelled as
    each of `labels`, its answers by obj_id, and the scene's GT masks."""
    _, scalpel, _ = instruments
    fs, masks = plane_scene(renderer, scalpel, T_SCALPEL, 1)
    est = Estimator(instruments, renderer, detect=False)
    out = est.estimate(fs, _labelled(fs, masks, *labels))
    return out, {a.obj_id: a for a in out.answers}, masks


def test_the_instrument_in_view_is_ok_the_others_absent(
    renderer: Renderer, instruments: list[Instrument], plane_scene: PlaneScene
) -> None:
    drill, scalpel, forceps = instruments
    out, by_obj, masks = _on_the_scalpels_masks(renderer, instruments, plane_scene, scalpel)
    assert [a.obj_id for a in out.answers] == sorted(i.obj_id for i in instruments)
    ok = by_obj[scalpel.obj_id]
    assert ok.status == AnswerStatus.OK and ok.pose == 0 and ok.confidence >= 0.9
    p = out.poses[0]
    assert p.status == PoseStatus.OK and p.confidence == ok.confidence
    assert np.linalg.norm(p.T_world_from_obj[:3, 3] - T_SCALPEL[:3, 3]) < 2.0
    assert by_obj[forceps.obj_id].status == AnswerStatus.ABSENT
    assert by_obj[drill.obj_id].status == AnswerStatus.ABSENT
    # detections: the rendered visible part of the verified pose in every view, close to GT
    dets = [d for d in out.detections if d.obj_id == scalpel.obj_id]
    assert sorted(d.cam_id for d in dets) == [0, 1, 2, 3, 4]
    for d in dets:
        gt = masks[d.cam_id]
        iou = np.count_nonzero(d.mask & gt) / np.count_nonzero(d.mask | gt)
        assert iou > 0.8, (d.cam_id, iou)
    assert set(out.timings_s) >= {"detection", "pose", "verification", "total"}


def test_a_wrong_instrument_on_the_masks_is_rejected(
    renderer: Renderer, instruments: list[Instrument], plane_scene: PlaneScene
) -> None:
    drill, scalpel, _ = instruments
    # the scalpel's masks labelled as the drill: no drill pose explains the images
    out, by_obj, _ = _on_the_scalpels_masks(renderer, instruments, plane_scene, drill)
    assert by_obj[drill.obj_id].status == AnswerStatus.REJECTED
    assert by_obj[drill.obj_id].reason.startswith("verification")
    assert by_obj[scalpel.obj_id].status == AnswerStatus.ABSENT
    assert not out.ok_poses()


def test_two_classes_on_one_object_give_one_answer(
    renderer: Renderer, instruments: list[Instrument], plane_scene: PlaneScene
) -> None:
    _, scalpel, forceps = instruments
    out, by_obj, _ = _on_the_scalpels_masks(renderer, instruments, plane_scene, scalpel, forceps)
    assert by_obj[scalpel.obj_id].status == AnswerStatus.OK
    rejected = by_obj[forceps.obj_id]
    assert rejected.status == AnswerStatus.REJECTED
    assert rejected.confidence < by_obj[scalpel.obj_id].confidence
    assert len(out.ok_poses()) == 1


def test_an_empty_frame_set_gives_every_instrument_absent(
    renderer: Renderer, instruments: list[Instrument], plane_scene: PlaneScene
) -> None:
    fs, _ = plane_scene(renderer, None, np.eye(4), 1)
    est = Estimator(instruments, renderer, detect=False)
    out = est.estimate(fs, [])
    assert [a.status for a in out.answers] == [AnswerStatus.ABSENT] * 3
    assert out.poses == [] and out.detections == []


def test_without_verification_the_pipeline_status_is_kept(
    renderer: Renderer, instruments: list[Instrument], plane_scene: PlaneScene
) -> None:
    _, scalpel, _ = instruments
    fs, masks = plane_scene(renderer, scalpel, T_SCALPEL, 1)
    est = Estimator(instruments, renderer, EstimatorConfig(verify=False), detect=False)
    m = {c: Masklet.from_mask(c, v) for c, v in masks.items()}
    inst = Instance3D(scalpel.obj_id, T_SCALPEL[:3, 3].copy(), 0.7, m)
    out = est.estimate(fs, [inst])
    assert np.isnan(out.poses[0].confidence) and out.evidence == []
    # proposals' masks as detections, scored by the detection score
    assert all(d.score == pytest.approx(0.7) for d in out.detections)
    assert {d.cam_id for d in out.detections} == set(masks)


def test_estimate_needs_instances_without_a_detector(
    renderer: Renderer, instruments: list[Instrument], plane_scene: PlaneScene
) -> None:
    fs, _ = plane_scene(renderer, None, np.eye(4), 1)
    est = Estimator(instruments, renderer, detect=False)
    with pytest.raises(ValueError, match="instances"):
        est.estimate(fs)


def test_the_coarse_gate_only_skips_hopeless_instances(
    renderer: Renderer, instruments: list[Instrument], plane_scene: PlaneScene
) -> None:
    drill, scalpel, _ = instruments
    fs, masks = plane_scene(renderer, scalpel, T_SCALPEL, 1)
    given = _labelled(fs, masks, scalpel, drill)
    gated = Estimator(instruments, renderer, detect=False).estimate(fs, given)
    full = Estimator(
        instruments, renderer, EstimatorConfig(coarse_gate=0.0), detect=False
    ).estimate(fs, given)
    g = {p.obj_id: p for p in gated.poses}
    f = {p.obj_id: p for p in full.poses}
    # the drill on the scalpel's masks is stopped before refinement, with its coarse pose kept
    assert g[drill.obj_id].n_refined == 0 and "not refined" in g[drill.obj_id].message
    assert g[drill.obj_id].T_world_from_obj_coarse is not None
    assert f[drill.obj_id].n_refined >= 1 and f[drill.obj_id].status == PoseStatus.REJECTED
    # the scalpel is refined either way, to the same pose and status
    assert g[scalpel.obj_id].status == f[scalpel.obj_id].status == PoseStatus.OK
    np.testing.assert_allclose(
        g[scalpel.obj_id].T_world_from_obj, f[scalpel.obj_id].T_world_from_obj, atol=1e-6
    )
    with pytest.raises(ValueError, match="coarse_gate"):
        EstimatorConfig(coarse_gate=1.0)


def test_detections_rank_verified_masks_first_and_drop_explained_duplicates() -> None:
    from toolsight.estimator import VerifiedPoses, detection_masks
    from toolsight.pose.types import PoseResult
    from toolsight.pose.verify import PoseEvidence

    a = np.zeros((40, 60), bool)
    a[10:20, 10:40] = True
    b = np.zeros((40, 60), bool)
    b[25:35, 5:25] = True
    verified_inst = Instance3D(1, np.zeros(3), 0.4, {0: Masklet.from_mask(0, a)})
    duplicate = Instance3D(1, np.zeros(3), 0.9, {0: Masklet.from_mask(0, a)})  # same place
    elsewhere = Instance3D(2, np.zeros(3), 0.9, {0: Masklet.from_mask(0, b)})
    ok = PoseResult(1, np.eye(4), {}, 0.5, 0.9, 0.1, {}, 1, PoseStatus.OK, confidence=0.8)
    nan = float("nan")
    ev = PoseEvidence(1, nan, nan, nan, nan, nan, nan)
    rendered = a.copy()
    rendered[10:20, 38:40] = False  # the verified pose's own (slightly different) mask
    ver = VerifiedPoses([ok], [ev], [{0: rendered}])
    dets = detection_masks([verified_inst, duplicate, elsewhere], [verified_inst], ver)
    assert [(d.instance, d.obj_id) for d in dets] == [(0, 1), (2, 2)]
    assert dets[0].score == pytest.approx(0.5 + 0.5 * 0.4 * 0.8)
    assert np.array_equal(dets[0].mask, rendered)
    assert dets[1].score == pytest.approx(0.5 * 0.9)
    assert all(0 <= d.score <= 1 for d in dets)
