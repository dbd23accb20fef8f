"""Multi-view contour refinement (toolsight.pose.contour) on synthetic renders.

Scene: 5 cameras (640x480, f = 600 px) on a ~1 m sphere around the origin looking at it; the
observed masklets are the renderer's instance pass (GT modal masks, occluders included).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import cv2
import numpy as np
import pytest
import trimesh

from toolsight.eval.pose_errors import add, adds
from toolsight.geometry.camera import Camera
from toolsight.geometry.rotations import symmetric_pose_error
from toolsight.geometry.se3 import (
    inverse,
    look_at,
    make_T,
    perturbed,
    random_rotation,
    rotation_exp,
    transform_points,
)
from toolsight.instruments import Instrument, ModelInfo, bundled_instrument
from toolsight.pose.contour import ContourRefineConfig, ContourRefineResult, refine_contour
from toolsight.pose.contour_points import mask_contour_samples
from toolsight.pose.types import PoseView
from toolsight.render import Renderer, RenderItem

W, H, F = 640, 480, 600.0
INSTRUMENTS = ("scalpel", "forceps", "needle_holder", "drill", "screwdriver")


def rig(n: int = 5, dist: np.ndarray | None = None) -> list[Camera]:
    cams = []
    for i in range(n):
        az = 2.0 * np.pi * i / n + 0.3
        el = np.radians(35.0 + 20.0 * (i % 2))
        eye = 1000.0 * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        T_world_from_cam = look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        K = np.array([[F, 0.0, W / 2 + 2.5], [0.0, F, H / 2 - 2.5], [0.0, 0.0, 1.0]])
        d = np.zeros(0) if dist is None else dist
        cams.append(Camera(K, W, H, inverse(T_world_from_cam), d))
    return cams


CAMS = rig()


def info_of(mesh: trimesh.Trimesh) -> ModelInfo:
    lo, hi = mesh.bounds
    return ModelInfo(float(np.linalg.norm(hi - lo)), tuple(lo), tuple(hi - lo))


@functools.lru_cache(maxsize=4)
def _undistort_map(K_bytes: bytes, dist_bytes: bytes) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps: the ideal pixel of every distorted pixel of a W x H camera."""
    K = np.frombuffer(K_bytes).reshape(3, 3)
    cam = Camera(K, W, H, dist=np.frombuffer(dist_bytes))
    yy, xx = np.mgrid[0:H, 0:W]
    src = cam.undistort_points(np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float64))
    return (
        src[:, 0].reshape(H, W).astype(np.float32),
        src[:, 1].reshape(H, W).astype(np.float32),
    )


def observe(
    renderer: Renderer,
    key: str,
    T_world_from_obj: np.ndarray,
    cams: Sequence[Camera] = CAMS,
    occluders: Sequence[tuple[str, np.ndarray, int]] = (),
    with_depth: bool = False,
    view_ids: Sequence[int] | None = None,
) -> list[PoseView]:
    """PoseViews with the instance pass of `key` as masklet (occluders: (key, T, view)), for
    the cameras `view_ids` (default: all)."""
    views = []
    for i, cam in enumerate(cams):
        if view_ids is not None and i not in view_ids:
            continue
        items = [RenderItem(key, cam.T_cam_from_world @ T_world_from_obj, 1)]
        for j, (okey, T_occ, view) in enumerate(occluders):
            if view == i:
                items.append(RenderItem(okey, cam.T_cam_from_world @ T_occ, 2 + j))
        if cam.has_distortion:  # render ideal, warp to the distorted image (as the generator)
            ideal = renderer.render(items, cam.undistorted(), rgb=False)
            src = _undistort_map(cam.K.tobytes(), cam.dist.tobytes())
            inst = cv2.remap(ideal.instance.astype(np.float32), src[0], src[1], cv2.INTER_NEAREST)
            mask, depth = inst == 1, None
        else:
            out = renderer.render(items, cam, rgb=False)
            mask = out.instance == 1
            depth = np.where(mask, out.depth, 0.0).astype(np.float32) if with_depth else None
        views.append(PoseView(i, cam, mask, None, depth))
    return views


@pytest.fixture(scope="module")
def instruments(renderer: Renderer) -> dict[str, Instrument]:
    out = {}
    for name in INSTRUMENTS:
        inst = bundled_instrument(name)
        renderer.add_mesh(name, inst.render_mesh)
        out[name] = inst
    return out


def model_points(inst: Instrument) -> np.ndarray:
    return np.vstack([inst.vertices, inst.points(5000, np.random.default_rng(1))])


def random_case(
    renderer: Renderer,
    inst: Instrument,
    seed: int,
    deg: float = 5.0,
    mm: float = 10.0,
    view_ids: Sequence[int] | None = None,
) -> tuple[np.ndarray, np.ndarray, list[PoseView]]:
    rng = np.random.default_rng(seed)
    T_gt = make_T(random_rotation(rng), rng.uniform(-30.0, 30.0, 3))
    views = observe(renderer, inst.name, T_gt, view_ids=view_ids)
    return T_gt, perturbed(T_gt, rng, deg, mm), views


def refine(
    renderer: Renderer,
    inst: Instrument,
    views: Sequence[PoseView],
    T0: np.ndarray,
    **cfg: object,
) -> ContourRefineResult:
    return refine_contour(
        renderer,
        inst.name,
        inst.info,
        views,
        T0,
        ContourRefineConfig(**cfg),  # type: ignore[arg-type]
    )


def test_converges_from_5deg_10mm_with_5_views(
    renderer: Renderer, instruments: dict[str, Instrument]
) -> None:
    errors, before = [], []
    for k, name in enumerate(INSTRUMENTS[:4]):
        inst = instruments[name]
        T_gt, T0, views = random_case(renderer, inst, 100 + k)
        res = refine(renderer, inst, views, T0)
        pts = model_points(inst)
        before.append(adds(T0, T_gt, pts))
        errors.append(adds(res.T_world_from_obj, T_gt, pts))
        assert res.converged and res.stop_reason in ("tolerance", "stalled")
        assert 0 < res.iterations <= 200
        assert set(res.residual_px) == {0, 1, 2, 3, 4}
        assert res.median_residual_px < 0.1
        assert res.mean_mask_iou > 0.95 and res.matched_fraction > 0.9
        assert res.mean_mask_coverage > 0.99
        assert all(n > 20 for n in res.n_points.values())
    assert min(before) > 2.0  # the starts are really off
    assert np.median(errors) <= 0.5
    assert max(errors) <= 1.0


def test_converges_with_2_views(renderer: Renderer, instruments: dict[str, Instrument]) -> None:
    errors = []
    for k, name in enumerate(INSTRUMENTS[:3]):
        inst = instruments[name]
        T_gt, T0, views = random_case(renderer, inst, 200 + k, view_ids=(1, 3))
        res = refine(renderer, inst, views, T0)
        pts = model_points(inst)
        errors.append(adds(res.T_world_from_obj, T_gt, pts))
        assert errors[-1] < adds(T0, T_gt, pts) / 5.0
        assert set(res.residual_px) == {1, 3}
    assert np.median(errors) <= 1.0  # measured 0.34 mm (scalpel, forceps, needle holder)


def test_rotationally_symmetric_instrument_has_no_spurious_error(
    renderer: Renderer, instruments: dict[str, Instrument]
) -> None:
    inst = instruments["screwdriver"]
    assert inst.info.symmetries_continuous  # the bundled screwdriver is declared symmetric
    syms = inst.symmetries()
    for seed in (300, 301):
        T_gt, T0, views = random_case(renderer, inst, seed)
        res = refine(renderer, inst, views, T0)
        err_deg, err_mm = symmetric_pose_error(res.T_world_from_obj, T_gt, syms)
        assert err_deg < 1.0 and err_mm < 0.5
        # ADD against the closest symmetric copy of the ground truth (no point-sampling floor)
        pts = model_points(inst)
        assert min(add(res.T_world_from_obj, T_gt @ S, pts) for S in syms) < 0.5
        # the spin about the axis is free: it must not keep the solver busy or look wrong
        assert res.converged and res.iterations < 100
        assert res.median_residual_px < 0.1 and res.mean_mask_iou > 0.95


@pytest.mark.slow
def test_hopeless_start_is_reported(renderer: Renderer, instruments: dict[str, Instrument]) -> None:
    inst = instruments["needle_holder"]
    T_gt, T0_good, views = random_case(renderer, inst, 400)
    good = refine(renderer, inst, views, T0_good)
    # end-for-end flip about the thin axis: overlapping but wrong silhouettes everywhere
    thin = np.zeros(3)
    thin[int(np.argmin(inst.info.size_xyz))] = 1.0
    T0_bad = T_gt.copy()
    T0_bad[:3, :3] = T_gt[:3, :3] @ rotation_exp(np.pi * thin)
    bad = refine(renderer, inst, views, T0_bad)
    far = refine(renderer, inst, views, perturbed(T_gt, np.random.default_rng(1), 60.0, 40.0))
    pts = model_points(inst)
    assert adds(good.T_world_from_obj, T_gt, pts) < 0.5
    assert adds(bad.T_world_from_obj, T_gt, pts) > 5.0
    assert good.mean_mask_iou > 0.95 and good.matched_fraction > 0.9
    assert bad.mean_mask_iou < 0.6 and bad.matched_fraction < 0.7
    assert bad.median_residual_px > 10.0 * good.median_residual_px
    # a 60 deg / 40 mm start is either recovered or flagged the same way
    far_ok = adds(far.T_world_from_obj, T_gt, pts) < 1.0
    assert far_ok == (far.mean_mask_iou > 0.85)


def _occluded_box_scene(
    renderer: Renderer, seed: int
) -> tuple[np.ndarray, np.ndarray, list[PoseView], np.ndarray]:
    """A 150 x 30 x 10 mm bar seen by views 0 and 2; in view 0 a plate between camera and bar
    hides 60 % of the bar's width along its whole length (the visible strip's occluded side is
    close to the bar's opposite outline). Returns T_gt, T0, views, occluder mask of view 0."""
    rng = np.random.default_rng(seed)
    cam = CAMS[0]
    R = (
        cam.T_world_from_cam[:3, :3]
        @ rotation_exp(np.array([0.0, 0.0, rng.uniform(0.0, np.pi)]))
        @ rotation_exp(rng.normal(0.0, 0.3, 3))
    )
    T_gt = make_T(R, rng.uniform(-20.0, 20.0, 3))
    # plate edge over the bar's y = -3 mm line; the plate sits at 80 % of the camera distance
    p = transform_points(T_gt, np.array([[0.0, -3.0 + 30.0 / 0.8, 0.0]]))[0]
    T_occ = make_T(R, cam.center_world + 0.8 * (p - cam.center_world))
    views = observe(renderer, "bar", T_gt, occluders=[("plate", T_occ, 0)])
    occ = renderer.render(
        [RenderItem("plate", cam.T_cam_from_world @ T_occ, 1)], cam, rgb=False
    ).mask
    return T_gt, perturbed(T_gt, rng, 5.0, 10.0), [views[0], views[2]], occ


def test_occlusion_filter_drops_occluder_edge_points_and_helps(renderer: Renderer) -> None:
    bar = trimesh.creation.box((150.0, 30.0, 10.0))
    renderer.add_mesh("bar", bar)
    renderer.add_mesh("plate", trimesh.creation.box((300.0, 60.0, 4.0)))
    info = info_of(bar)
    pts = np.vstack([bar.vertices, bar.sample(5000, seed=1)])
    err_on, err_off = [], []
    for seed in (0, 2, 3):
        T_gt, T0, views, occ = _occluded_box_scene(renderer, seed)
        on = refine_contour(renderer, "bar", info, views, T0)
        off = refine_contour(
            renderer, "bar", info, views, T0, ContourRefineConfig(occlusion_filter=False)
        )
        err_on.append(adds(on.T_world_from_obj, T_gt, pts))
        err_off.append(adds(off.T_world_from_obj, T_gt, pts))
        # observed contour points created by the occluder: next to the plate's mask
        edge = cv2.morphologyEx(occ.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
        dist_to_edge = cv2.distanceTransform(1 - edge, cv2.DIST_L2, 3)
        s = mask_contour_samples(views[0].mask, 1.0)
        n_edge = int(np.sum(dist_to_edge[s.pix[:, 1], s.pix[:, 0]] <= 1.5))
        dropped = on.views[0].dropped_uv
        pix = np.rint(dropped).astype(int)
        on_edge = dist_to_edge[pix[:, 1], pix[:, 0]] <= 2.0
        assert n_edge > 40
        assert dropped.shape[0] >= 0.7 * n_edge  # most occluder-edge points are dropped ...
        assert np.mean(on_edge) >= 0.95  # ... and what is dropped lies on the occluder edge
        assert on.views[2].n_dropped <= 3  # the unoccluded view keeps its outline
        assert off.views[0].n_dropped == 0
        # the modal mask lowers the IoU of a good pose, not the coverage
        assert on.views[0].mask_iou < 0.6 and on.views[0].mask_coverage > 0.98
    assert np.median(err_on) < 0.15
    assert np.median(err_on) < 0.8 * np.median(err_off)


def test_distorted_cameras(renderer: Renderer, instruments: dict[str, Instrument]) -> None:
    cams = rig(dist=np.array([-0.12, 0.05, 0.001, -0.001, 0.0]))
    inst = instruments["forceps"]
    rng = np.random.default_rng(500)
    T_gt = make_T(random_rotation(rng), rng.uniform(-30.0, 30.0, 3))
    views = observe(renderer, inst.name, T_gt, cams)
    res = refine(renderer, inst, views, perturbed(T_gt, rng, 5.0, 10.0))
    assert adds(res.T_world_from_obj, T_gt, model_points(inst)) < 0.5
    assert res.mean_mask_iou > 0.9


def test_depth_term_is_optional_and_consistent(
    renderer: Renderer, instruments: dict[str, Instrument]
) -> None:
    inst = instruments["drill"]
    rng = np.random.default_rng(600)
    T_gt = make_T(random_rotation(rng), rng.uniform(-30.0, 30.0, 3))
    views = observe(renderer, inst.name, T_gt, with_depth=True)
    T0 = perturbed(T_gt, rng, 5.0, 10.0)
    pts = model_points(inst)
    rgb_only = refine(renderer, inst, [PoseView(v.cam_id, v.camera, v.mask) for v in views], T0)
    with_depth = refine(renderer, inst, views, T0, depth_weight=0.3)
    assert adds(rgb_only.T_world_from_obj, T_gt, pts) < 0.5
    assert adds(with_depth.T_world_from_obj, T_gt, pts) < 0.5
    # depth present but weight 0: ignored, identical to RGB only
    ignored = refine(renderer, inst, views, T0)
    np.testing.assert_allclose(ignored.T_world_from_obj, rgb_only.T_world_from_obj, atol=1e-9)


def test_view_without_the_object_and_iteration_budget(
    renderer: Renderer, instruments: dict[str, Instrument]
) -> None:
    inst = instruments["scalpel"]
    T_gt, T0, views = random_case(renderer, inst, 700)
    empty = PoseView(9, CAMS[0], np.zeros((H, W), bool))
    res = refine(renderer, inst, [*views[:3], empty], T0)
    assert res.n_points[9] == 0 and np.isnan(res.residual_px[9])
    assert adds(res.T_world_from_obj, T_gt, model_points(inst)) < 1.0
    none = refine(renderer, inst, views, T0, iterations=0)
    np.testing.assert_array_equal(none.T_world_from_obj, T0)
    assert none.iterations == 0 and none.stop_reason == "iterations" and not none.converged
    few = refine(renderer, inst, views, T0, iterations=3)
    assert few.iterations <= 3
    behind = T0.copy()
    behind[:3, 3] = [0.0, 0.0, 5000.0]  # high above the rig: behind every camera
    assert all(cam.project(behind[None, :3, 3])[1][0] < 0 for cam in CAMS)
    lost = refine(renderer, inst, views, behind)
    assert lost.stop_reason == "no_points" and not lost.converged
    assert all(n == 0 for n in lost.n_points.values()) and lost.matched_fraction == 0.0
    np.testing.assert_array_equal(lost.T_world_from_obj, behind)


def test_input_validation(renderer: Renderer, instruments: dict[str, Instrument]) -> None:
    inst = instruments["scalpel"]
    T_gt, T0, views = random_case(renderer, inst, 800)
    with pytest.raises(ValueError, match="mesh_key"):
        refine_contour(renderer, "no such mesh", inst.info, views, T0)
    with pytest.raises(ValueError, match="T_world_from_obj_init"):
        refine_contour(renderer, inst.name, inst.info, views, np.eye(3))
    with pytest.raises(ValueError, match="views"):
        refine_contour(renderer, inst.name, inst.info, [], T0)
    bad = PoseView(0, CAMS[0], np.zeros((10, 10), bool))
    with pytest.raises(ValueError, match=r"views\[cam_id=0\]\.mask"):
        refine_contour(renderer, inst.name, inst.info, [bad], T0)
    with pytest.raises(ValueError, match="cam_id 1 twice"):
        refine_contour(renderer, inst.name, inst.info, [views[1], views[1]], T0)
    for kwargs, word in (
        ({"rematch_every": 0}, "rematch_every"),
        ({"iterations": -1}, "iterations"),
        ({"occlusion_min_cos": 1.5}, "occlusion_min_cos"),
        ({"l1_smoothing_px": 0.0}, "l1_smoothing_px"),
        ({"depth_weight": -1.0}, "depth_weight"),
    ):
        with pytest.raises(ValueError, match=word):
            ContourRefineConfig(**kwargs)
