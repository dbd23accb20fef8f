"""`PosePipeline` split into `coarse_instance` -> `refine_instance` (the hand-over between the
coarse-pose and refinement services) on a rendered 5-camera scene with one instrument."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import ring_cameras
from toolsight.data.frameset import FrameSet, View
from toolsight.detection.types import Instance3D, Masklet
from toolsight.geometry.rotations import symmetric_pose_error
from toolsight.geometry.se3 import make_T, random_rotation, rotation_exp
from toolsight.instruments.bundled import bundled_instrument
from toolsight.instruments.instrument import Instrument
from toolsight.pose.pipeline import CandidateSelection, PipelineConfig, PosePipeline
from toolsight.pose.types import CoarseEstimate, PoseStatus
from toolsight.render import RenderItem
from toolsight.render.base import Renderer


@pytest.fixture(scope="module")
def forceps() -> Instrument:
    return bundled_instrument("forceps")


def _scene(
    renderer: Renderer, ins: Instrument, seed: int
) -> tuple[np.ndarray, FrameSet, Instance3D]:
    rng = np.random.default_rng(seed)
    T = make_T(random_rotation(rng), rng.uniform(-30.0, 30.0, size=3))
    key = "gt_forceps"
    if not renderer.has_mesh(key):
        renderer.add_mesh(key, ins.render_mesh)
    views, masklets = [], {}
    for cam_id, cam in enumerate(ring_cameras()):
        out = renderer.render([RenderItem(key, cam.T_cam_from_world @ T)], cam, rgb=False)
        depth = np.where(out.mask, out.depth, 0.0).astype(np.float32)
        rgb = np.zeros((cam.height, cam.width, 3), np.uint8)
        views.append(View(cam_id, cam, rgb, depth))
        masklets[cam_id] = Masklet.from_mask(cam_id, out.mask.copy())
    center = T[:3, 3] + np.array([8.0, -6.0, 5.0])
    return T, FrameSet(views), Instance3D(ins.obj_id, center, 1.0, masklets)


def test_coarse_then_refine_equals_estimate_instance(
    renderer: Renderer, forceps: Instrument
) -> None:
    pipe = PosePipeline([forceps], renderer, PipelineConfig())
    T_gt, fs, inst = _scene(renderer, forceps, 3)
    coarse = pipe.coarse_instance(fs, inst)
    assert isinstance(coarse, CoarseEstimate) and coarse.ok
    assert coarse.n_views == 5 and coarse.cam_ids.tolist() == [0, 1, 2, 3, 4]
    C = coarse.candidates_T_world_from_obj
    assert C.ndim == 3 and C.shape[1:] == (4, 4) and len(C) == len(coarse.candidate_scores) >= 1
    np.testing.assert_array_equal(C[0], coarse.T_world_from_obj)
    assert coarse.score == coarse.candidate_scores[0] and coarse.runner_up_margin >= 0
    with pytest.raises(AttributeError):
        coarse.score = 0.0  # type: ignore[misc]

    # the hand-over survives JSON (what the services send) bit for bit
    wire = CoarseEstimate.from_dict(json.loads(json.dumps(coarse.to_dict())))
    np.testing.assert_array_equal(wire.candidates_T_world_from_obj, C)
    two_step = pipe.refine_instance(fs, inst, wire)
    one_step = pipe.estimate_instance(fs, inst)
    np.testing.assert_array_equal(two_step.T_world_from_obj, one_step.T_world_from_obj)
    assert two_step.status == one_step.status == PoseStatus.OK
    assert two_step.coarse_score == one_step.coarse_score
    assert two_step.final_score == one_step.final_score
    assert two_step.score_margin == one_step.score_margin
    assert set(two_step.timings_s) == {"coarse", "refine", "total"}
    dR, dt = symmetric_pose_error(two_step.T_world_from_obj, T_gt, forceps.symmetries())
    assert dt < 2.0 and dR < 2.0


def test_refine_instance_checks_its_input(renderer: Renderer, forceps: Instrument) -> None:
    pipe = PosePipeline([forceps], renderer, PipelineConfig(refine=False))
    _, fs, inst = _scene(renderer, forceps, 4)
    coarse = pipe.coarse_instance(fs, inst)
    res = pipe.refine_instance(fs, inst, coarse)  # refine=False: the coarse pose itself
    np.testing.assert_array_equal(res.T_world_from_obj, coarse.T_world_from_obj)
    other = Instance3D(forceps.obj_id + 1, inst.center_world, 1.0, inst.masklets)
    with pytest.raises(ValueError, match="obj_id"):
        pipe.refine_instance(fs, other, coarse)
    # no usable view: a coarse estimate without a pose, and a rejected result with the reason
    empty = Instance3D(forceps.obj_id, inst.center_world, 1.0, {})
    none = pipe.coarse_instance(fs, empty)
    assert not none.ok and none.n_views == 0 and "usable mask" in none.message
    rej = pipe.refine_instance(fs, empty, none)
    assert rej.status == PoseStatus.REJECTED and "usable mask" in rej.message
    bad = coarse.to_dict()
    del bad["candidate_scores"]
    with pytest.raises(ValueError, match="candidate_scores"):
        CoarseEstimate.from_dict(bad)
    with pytest.raises(ValueError, match="T_world_from_obj"):
        CoarseEstimate(
            forceps.obj_id, np.eye(3), 1.0, 0.5, np.eye(4)[None], np.ones(1), np.zeros(1), 1
        )


def _flip_about_short_axis(ins: Instrument, T: np.ndarray) -> np.ndarray:
    """T turned end for end: 180 deg about the model's middle-extent axis through its
    bounding-box centre (object frame), the flip that elongated tools get confused by."""
    lo = np.asarray(ins.info.min_xyz)
    size = np.asarray(ins.info.size_xyz)
    c = lo + 0.5 * size
    axis = np.argsort(size)[1]  # the middle extent: long axis swaps ends
    F = np.eye(4)
    F[:3, :3] = rotation_exp(np.eye(3)[axis] * np.pi)
    F[:3, 3] = c - F[:3, :3] @ c
    return T @ F


def test_refined_candidates_catch_a_flipped_best_coarse_pose(
    renderer: Renderer, forceps: Instrument
) -> None:
    T_gt, fs, inst = _scene(renderer, forceps, 5)
    flip = _flip_about_short_axis(forceps, T_gt)
    near = T_gt.copy()
    near[:3, 3] += np.array([2.0, -1.0, 1.5])
    # the coarse step ranked the flip first by a hair: refining both picks the right one
    coarse = CoarseEstimate(
        forceps.obj_id,
        flip,
        0.90,
        0.01,
        np.stack([flip, near]),
        np.array([0.90, 0.89]),
        np.arange(5),
        5,
    )
    pipe = PosePipeline([forceps], renderer, PipelineConfig())
    res = pipe.refine_instance(fs, inst, coarse)
    assert res.candidate == 1 and res.n_refined == 2 and res.status == PoseStatus.OK
    dR, dt = symmetric_pose_error(res.T_world_from_obj, T_gt, forceps.symmetries())
    assert dt < 2.0 and dR < 2.0
    np.testing.assert_array_equal(res.T_world_from_obj_coarse, near)
    # only the best candidate (or a runner-up beyond the score gap): the flip stays
    for sel in (CandidateSelection(max_candidates=1), CandidateSelection(score_gap=0.005)):
        one = PosePipeline([forceps], renderer, PipelineConfig(candidates=sel))
        res1 = one.refine_instance(fs, inst, coarse)
        assert res1.candidate == 0 and res1.n_refined == 1
        assert symmetric_pose_error(res1.T_world_from_obj, T_gt, forceps.symmetries())[0] > 90
    with pytest.raises(ValueError, match="max_candidates"):
        CandidateSelection(max_candidates=0)
    with pytest.raises(ValueError, match="few_views_depth_weight"):
        PipelineConfig(few_views_depth_weight=-1.0)


def test_depth_term_only_for_few_views_with_depth(renderer: Renderer, forceps: Instrument) -> None:
    T_gt, fs, inst = _scene(renderer, forceps, 5)
    start = T_gt.copy()
    start[:3, 3] += np.array([6.0, -4.0, 5.0])
    with_term = PosePipeline([forceps], renderer, PipelineConfig(few_views_depth_weight=1.0))
    without = PosePipeline([forceps], renderer, PipelineConfig(few_views_depth_weight=0.0))

    def both(instance: Instance3D, frameset: FrameSet) -> tuple[np.ndarray, np.ndarray]:
        cams = np.array(sorted(instance.masklets))
        c = CoarseEstimate(
            forceps.obj_id, start, 0.9, 0.5, start[None], np.array([0.9]), cams, len(cams)
        )
        a = with_term.refine_instance(frameset, instance, c)
        b = without.refine_instance(frameset, instance, c)
        assert a.status == b.status == PoseStatus.OK
        for r in (a, b):
            dR, dt = symmetric_pose_error(r.T_world_from_obj, T_gt, forceps.symmetries())
            assert dR < 2.0 and dt < 2.0
        return a.T_world_from_obj, b.T_world_from_obj

    # 5 views: silhouettes only, the setting changes nothing
    a, b = both(inst, fs)
    np.testing.assert_array_equal(a, b)
    # 2 views with depth: the depth term is on
    two = Instance3D(forceps.obj_id, inst.center_world, 1.0, {c: inst.masklets[c] for c in (1, 3)})
    a, b = both(two, fs)
    assert not np.array_equal(a, b)
    # 2 views without depth: nothing to use
    a, b = both(two, fs.without_depth())
    np.testing.assert_array_equal(a, b)


def test_end_for_end_flip_of_the_best_candidate_is_tried_with_two_views(
    renderer: Renderer, forceps: Instrument
) -> None:
    T_gt, fs, inst = _scene(renderer, forceps, 5)
    flip = _flip_about_short_axis(forceps, T_gt)
    two = Instance3D(forceps.obj_id, inst.center_world, 1.0, {c: inst.masklets[c] for c in (1, 3)})
    # every coarse candidate is the flip (what a half-occluded thin tool gives with 2 views)
    coarse = CoarseEstimate(
        forceps.obj_id, flip, 0.9, 0.5, flip[None], np.array([0.9]), np.array([1, 3]), 2
    )
    res = PosePipeline([forceps], renderer, PipelineConfig()).refine_instance(fs, two, coarse)
    assert res.n_refined == 3 and res.status == PoseStatus.OK
    dR, dt = symmetric_pose_error(res.T_world_from_obj, T_gt, forceps.symmetries())
    assert dR < 2.0 and dt < 2.0
    off = PipelineConfig(candidates=CandidateSelection(flip_max_views=0))
    res0 = PosePipeline([forceps], renderer, off).refine_instance(fs, two, coarse)
    assert res0.n_refined == 1
    assert symmetric_pose_error(res0.T_world_from_obj, T_gt, forceps.symmetries())[0] > 90
    # with 5 views the coarse score tells the ends apart: no flips are tried
    five = CoarseEstimate(
        forceps.obj_id, flip, 0.9, 0.5, flip[None], np.array([0.9]), np.arange(5), 5
    )
    res5 = PosePipeline([forceps], renderer, PipelineConfig()).refine_instance(fs, inst, five)
    assert res5.n_refined == 1
    with pytest.raises(ValueError, match="flip_max_views"):
        CandidateSelection(flip_max_views=-1)
