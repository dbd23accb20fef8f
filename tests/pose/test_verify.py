"""Image verification of final poses (`toolsight.pose.verify`) and the `ok` decision built on it
(`toolsight.pose.acceptance`), on a rendered 5-camera scene: an instrument lying on a textured
plane, seen with colour and depth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.conftest import PlaneScene
from toolsight.data.frameset import FrameSet, View
from toolsight.geometry.se3 import make_T, rotation_exp
from toolsight.instruments.bundled import bundled_instrument
from toolsight.instruments.instrument import Instrument
from toolsight.pose.acceptance import (
    AnswerStatus,
    VerifiedAcceptance,
    accept_poses,
    answers,
)
from toolsight.pose.types import PoseResult, PoseStatus
from toolsight.pose.verify import PosedInstance, PoseEvidence, VerificationConfig, verify_poses
from toolsight.render.base import Renderer


@pytest.fixture(scope="module")
def scalpel() -> Instrument:
    return bundled_instrument("scalpel")


T_SCALPEL = make_T(rotation_exp(np.array([0.0, 0.0, 0.4])), np.array([10.0, -5.0, 0.0]))


@pytest.fixture(scope="module")
def scene(
    renderer: Renderer, scalpel: Instrument, plane_scene: PlaneScene
) -> tuple[np.ndarray, FrameSet, dict]:
    """The scalpel flat on a noisy grey plane: (T_world_from_obj, frame set, GT masks)."""
    key = scalpel.render_key
    if not renderer.has_mesh(key):
        renderer.add_mesh(key, scalpel.render_mesh)
    fs, masks = plane_scene(renderer, scalpel, T_SCALPEL, 0)
    return T_SCALPEL, fs, masks


def _evidence(
    renderer: Renderer, ins: Instrument, fs: FrameSet, T: np.ndarray, masks: dict
) -> PoseEvidence:
    return verify_poses(renderer, fs, [PosedInstance(ins.render_key, T, masks)]).evidence[0]


def test_true_pose_agrees_with_every_view(
    renderer: Renderer, scalpel: Instrument, scene: tuple
) -> None:
    T, fs, masks = scene
    ev = _evidence(renderer, scalpel, fs, T, masks)
    assert ev.n_seeing == 5 and sorted(ev.views) == [0, 1, 2, 3, 4]
    assert ev.mask_iou > 0.9  # at half resolution
    assert ev.depth_agree > 0.95 and ev.depth_valid > 0.95 and ev.see_through < 0.01
    assert ev.edge_peak > 0.5  # the silhouette lies on same-orientation image edges


def test_wrong_poses_lose_the_evidence(
    renderer: Renderer, scalpel: Instrument, scene: tuple
) -> None:
    T, fs, masks = scene
    true = _evidence(renderer, scalpel, fs, T, masks)
    shifted = T.copy()
    shifted[:3, 3] += np.array([0.0, 0.0, 40.0])  # floating above the plane
    up = _evidence(renderer, scalpel, fs, shifted, masks)
    assert up.see_through > 0.5 and up.depth_agree < 0.2
    assert up.mask_iou < true.mask_iou - 0.3
    turned = T @ make_T(rotation_exp(np.array([0.0, 0.0, np.pi / 2])), np.zeros(3))
    tv = _evidence(renderer, scalpel, fs, turned, masks)
    assert tv.mask_iou < 0.5 and tv.edge_peak < true.edge_peak - 0.2


def test_without_depth_or_masks_the_figures_are_nan(
    renderer: Renderer, scalpel: Instrument, scene: tuple
) -> None:
    T, fs, _ = scene
    rgb_only = FrameSet([View(v.cam_id, v.camera, v.rgb, None) for v in fs.views])
    ev = _evidence(renderer, scalpel, rgb_only, T, {})
    assert ev.n_seeing == 5
    assert np.isnan(ev.depth_agree) and np.isnan(ev.see_through) and np.isnan(ev.mask_iou)
    assert ev.edge_peak > 0.5


def test_a_pose_out_of_every_view_is_seen_by_none(
    renderer: Renderer, scalpel: Instrument, scene: tuple
) -> None:
    T, fs, masks = scene
    far = T.copy()
    far[:3, 3] += np.array([5000.0, 0.0, 0.0])
    ev = _evidence(renderer, scalpel, fs, far, masks)
    assert ev.n_seeing == 0 and np.isnan(ev.edge_peak)


def test_overlap_of_two_poses_at_one_place(
    renderer: Renderer, scalpel: Instrument, scene: tuple
) -> None:
    T, fs, masks = scene
    key = scalpel.render_key
    apart = T.copy()
    apart[:3, 3] += np.array([0.0, 120.0, 0.0])
    ver = verify_poses(
        renderer,
        fs,
        [PosedInstance(key, T, masks), PosedInstance(key, T), PosedInstance(key, apart)],
    )
    assert ver.overlap.shape == (3, 3)
    assert ver.overlap[0, 1] > 0.99 and ver.overlap[1, 0] == ver.overlap[0, 1]
    assert ver.overlap[0, 2] < 0.05 and ver.overlap[0, 0] == 0.0
    # each copy hides the other: the visible parts are split, the depth test still agrees
    assert ver.evidence[0].depth_agree > 0.95


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="scale"):
        VerificationConfig(scale=0.0)
    with pytest.raises(ValueError, match="depth_weights"):
        VerifiedAcceptance(depth_weights=(1.0,))
    with pytest.raises(ValueError, match="min_confidence"):
        VerifiedAcceptance(min_confidence=1.5)


def _pose(obj_id: int, status: PoseStatus = PoseStatus.OK, score: float = 0.9) -> PoseResult:
    return PoseResult(obj_id, np.eye(4), {}, 0.5, score, 0.1, {}, 5, status)


def _ev(n_seeing: int, mask_iou: float, edge: float, see_through: float = 0.0) -> PoseEvidence:
    # appearance as high as the edge support, depth agreement 0.9 wherever depth is seen
    return PoseEvidence(n_seeing, edge, edge, 0.9, 1.0, see_through, mask_iou, edge)


ACC = VerifiedAcceptance(
    depth_weights=(-6.0, 1.0, -4.0, 4.0, 2.0, 3.0, 2.0, 1.0),
    rgb_weights=(-6.0, 4.0, 2.0, 3.0, 2.0, 1.0),
    depth_plain_weights=(-6.0, 1.0, -4.0, 4.0, 2.0, 3.0, 1.0),
    rgb_plain_weights=(-6.0, 4.0, 2.0, 3.0, 1.0),
)


def test_accept_poses_decides_by_confidence_and_keeps_one_pose_per_place() -> None:
    poses = [_pose(1), _pose(2), _pose(3), _pose(4, PoseStatus.REJECTED), _pose(5)]
    evidence = [
        _ev(5, 0.8, 0.7),  # clearly right
        _ev(5, 0.75, 0.6),  # right-looking, but at the place of pose 0
        _ev(5, 0.1, 0.05, see_through=0.6),  # contradicted by depth
        _ev(5, 0.9, 0.9),  # the pipeline already rejected it (no coarse pose)
        _ev(0, 0.0, 0.0),  # seen by no camera
    ]
    overlap = np.zeros((5, 5))
    overlap[0, 1] = overlap[1, 0] = 0.9
    out = accept_poses(poses, evidence, overlap, 5, ACC)
    assert [p.status for p in out] == [
        PoseStatus.OK,
        PoseStatus.REJECTED,
        PoseStatus.REJECTED,
        PoseStatus.REJECTED,
        PoseStatus.REJECTED,
    ]
    # the depth model: w0 + depth_agree, see_through, mask_iou, final_score, edge_peak,
    # appearance, seen fraction
    z = -6.0 + 1.0 * 0.9 - 4.0 * 0.0 + 4.0 * 0.8 + 2.0 * 0.9 + 3.0 * 0.7 + 2.0 * 0.7 + 1.0
    assert out[0].confidence == pytest.approx(1.0 / (1.0 + np.exp(-z)))
    assert out[0].message == ""
    assert "same place as the more confident obj_id 1" in out[1].message
    assert out[2].confidence < ACC.min_confidence and "verification: confidence" in out[2].message
    assert out[3].confidence == 0.0
    assert "seen in 0 views" in out[4].message
    assert out[0].verification["model"] == 1.0  # the depth model (depth_valid 1.0)


def test_answers_one_per_registered_instrument() -> None:
    poses = accept_poses(
        [_pose(2), _pose(3)],
        [_ev(5, 0.8, 0.7), _ev(5, 0.05, 0.0, see_through=0.8)],
        np.zeros((2, 2)),
        5,
        ACC,
    )
    got = answers([1, 2, 3], poses)
    assert [a.obj_id for a in got] == [1, 2, 3]
    assert [a.status for a in got] == [AnswerStatus.ABSENT, AnswerStatus.OK, AnswerStatus.REJECTED]
    assert got[0].pose is None and got[1].pose == 0 and got[2].pose == 1
    assert got[2].reason.startswith("verification:")


def test_one_ok_pose_per_instrument() -> None:
    poses = [_pose(7), _pose(7), _pose(8)]
    evidence = [_ev(5, 0.7, 0.6), _ev(5, 0.8, 0.7), _ev(5, 0.8, 0.7)]
    out = accept_poses(poses, evidence, np.zeros((3, 3)), 5, ACC)
    assert [p.status for p in out] == [PoseStatus.REJECTED, PoseStatus.OK, PoseStatus.OK]
    assert "already reported at another place" in out[0].message
    two = replace(ACC, one_per_instrument=False)
    out = accept_poses(poses, evidence, np.zeros((3, 3)), 5, two)
    assert [p.status for p in out] == [PoseStatus.OK] * 3


def test_untextured_models_have_no_appearance_figure_and_use_the_plain_model(
    renderer: Renderer, scalpel: Instrument, scene: tuple
) -> None:
    T, fs, masks = scene
    key = scalpel.render_key
    ev = verify_poses(renderer, fs, [PosedInstance(key, T, masks, textured=False)]).evidence[0]
    assert np.isnan(ev.appearance) and ev.mask_iou > 0.9
    pose = _pose(3)
    (plain,) = accept_poses([pose], [ev], np.zeros((1, 1)), 5, ACC)
    # the depth model without appearance: w0, depth_agree, see_through, mask_iou, final_score,
    # edge_peak, seen fraction
    x = [ev.depth_agree, ev.see_through, ev.mask_iou, 0.9, ev.edge_peak, 1.0]
    z = ACC.depth_plain_weights[0] + float(np.dot(ACC.depth_plain_weights[1:], x))
    assert plain.confidence == pytest.approx(1.0 / (1.0 + np.exp(-z)))


def test_albedo_contrast_tells_plain_cad_from_textured_models(scalpel: Instrument) -> None:
    import trimesh

    from toolsight.instruments.appearance import albedo_luminance_std, is_textured

    assert is_textured(scalpel.render_mesh)
    plain = trimesh.creation.box((10.0, 20.0, 30.0))
    assert albedo_luminance_std(plain) == 0.0 and not is_textured(plain)
    grey = plain.copy()
    grey.visual.vertex_colors = np.tile([128, 128, 128, 255], (len(grey.vertices), 1))
    assert not is_textured(grey)
    two = plain.copy()
    cols = np.tile([30, 30, 30, 255], (len(two.vertices), 1))
    cols[::2] = [230, 230, 230, 255]
    two.visual.vertex_colors = cols
    assert is_textured(two)
