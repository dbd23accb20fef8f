"""Sparse-viewpoint tracking (`TrackingConfig(method="sparse")`): the model's correspondences
against a rendered reference, a known small motion recovered, occlusion (kept or lost, never a
wrong pose `ok`), the model cache and bad input."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import PlaneScene
from toolsight.data.frameset import FrameSet, View
from toolsight.geometry.se3 import make_T, rotation_exp
from toolsight.instruments.bundled import bundled_instrument
from toolsight.instruments.instrument import Instrument
from toolsight.pose.types import PoseStatus
from toolsight.render.base import Renderer, RenderItem
from toolsight.tracking import Tracker, TrackingConfig, TrackingError, TrackPath
from toolsight.tracking.sparse_model import SparseModelConfig, SparseModelStore
from toolsight.tracking.sparse_tracking import (
    SparseTrackConfig,
    TrackInputs,
    _se3_steps,
    frameset_stack,
    learn_histograms,
    track_sparse,
    track_sparse_many,
)

T0 = make_T(rotation_exp(np.array([0.0, 0.0, 0.4])), np.array([10.0, -5.0, 20.0]))
#: the known motion between the two frame sets: 1.5 mm and 0.8 degrees (object frame)
MOTION = make_T(rotation_exp(np.radians(0.8) * np.array([0.3, -0.5, 0.81])), [1.2, -0.6, 0.6])


@pytest.fixture(scope="module")
def forceps() -> Instrument:
    return bundled_instrument("forceps")


@pytest.fixture(scope="module")
def store() -> SparseModelStore:
    return SparseModelStore(config=SparseModelConfig())


def _errors(ins: Instrument, T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    c = np.asarray(ins.info.min_xyz) + 0.5 * np.asarray(ins.info.size_xyz)
    d_mm = float(np.linalg.norm((T[:3, :3] @ c + T[:3, 3]) - (T_ref[:3, :3] @ c + T_ref[:3, 3])))
    R = T[:3, :3].T @ T_ref[:3, :3]
    d_deg = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    return d_mm, d_deg


def test_model_correspondences_match_a_rendered_reference(
    renderer: Renderer, forceps: Instrument, store: SparseModelStore, plane_scene: PlaneScene
) -> None:
    """Projected into each camera at a pose, the nearest viewpoint's contour points lie on the
    rendered silhouette's outline, their normals point out of it, and its surface points sit
    on the rendered depth."""
    fs, _ = plane_scene(renderer, forceps, T0, 3)
    tracker = Tracker([forceps], renderer, models=store)
    model = tracker.model_of(forceps.obj_id)
    key = f"obj{forceps.obj_id}:{forceps.mesh_hash[:16]}"
    checked = 0
    for v in fs.views:
        cam = v.camera
        T_co = cam.T_cam_from_world @ T0
        out = renderer.render([RenderItem(key, T_co)], cam, rgb=False)
        mask = np.asarray(out.mask, bool)
        k = model.view_index(T_co)
        P = model.contour_xyz[k][model.contour_valid[k]].astype(np.float64)
        N = model.contour_normal[k][model.contour_valid[k]].astype(np.float64)
        X = P @ T_co[:3, :3].T + T_co[:3, 3]
        uv = (X[:, :2] / X[:, 2:]) * [cam.K[0, 0], cam.K[1, 1]] + cam.K[:2, 2]
        # distance to the rendered outline (pixels on either side of the boundary)
        edge = mask ^ cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)
        xi = np.clip(np.rint(uv[:, 0]).astype(int), 0, cam.width - 1)
        yi = np.clip(np.rint(uv[:, 1]).astype(int), 0, cam.height - 1)
        assert np.median(dist[yi, xi]) <= 1.0, f"camera {v.cam_id}"
        assert np.mean(dist[yi, xi] <= 2.5) >= 0.9, f"camera {v.cam_id}"
        n2 = (N @ T_co[:3, :3].T)[:, :2]
        n2 /= np.linalg.norm(n2, axis=1, keepdims=True) + 1e-12
        # where the model says the outline has >= 4 px of background outside and >= 3 px of
        # object inside (gaps and thin parts have less), the render agrees
        f_z = cam.K[0, 0] / X[:, 2]
        sel = (model.bg_mm[k][model.contour_valid[k]] * f_z >= 4) & (
            model.fg_mm[k][model.contour_valid[k]] * f_z >= 3
        )
        assert sel.sum() >= 20
        lim = [cam.width - 1, cam.height - 1]
        o = np.clip(np.rint(uv + 3 * n2).astype(int), 0, lim)[sel]
        i = np.clip(np.rint(uv - 2 * n2).astype(int), 0, lim)[sel]
        assert np.mean(~mask[o[:, 1], o[:, 0]]) >= 0.9  # outwards: background
        assert np.mean(mask[i[:, 1], i[:, 0]]) >= 0.9  # inwards: the instrument
        Q = model.surface_xyz[k][model.surface_valid[k]].astype(np.float64)
        Y = Q @ T_co[:3, :3].T + T_co[:3, 3]
        qv = (Y[:, :2] / Y[:, 2:]) * [cam.K[0, 0], cam.K[1, 1]] + cam.K[:2, 2]
        qx = np.clip(np.rint(qv[:, 0]).astype(int), 0, cam.width - 1)
        qy = np.clip(np.rint(qv[:, 1]).astype(int), 0, cam.height - 1)
        d = np.asarray(out.depth)[qy, qx]
        seen = d > 0
        assert np.mean(seen) >= 0.9
        assert np.median(np.abs(d[seen] - Y[seen, 2])) < 1.0
        checked += 1
    assert checked == 5


def _tracker(renderer: Renderer, ins: Instrument, store: SparseModelStore) -> Tracker:
    return Tracker([ins], renderer, TrackingConfig(method="sparse"), models=store)


def test_known_small_motion_is_recovered(
    renderer: Renderer, plane_scene: PlaneScene, store: SparseModelStore
) -> None:
    """1.5 mm / 0.8 degrees between two frame sets of the drill, recovered to 0.2 mm / 0.1
    degrees with the default 642 viewpoints and settings for clean depth: 1 mm depth noise and
    a 4 mm outlier distance in the last round (0.15 mm / 0.09 degrees when written; the
    defaults, 2 mm and 6 mm, give 0.27 mm / 0.19 degrees here)."""
    drill = bundled_instrument("drill")
    base = TrackingConfig()
    last = replace(base.sparse.rounds[-1], depth_tol_mm=4.0)
    sparse = replace(base.sparse, depth_sigma_mm=1.0, rounds=(*base.sparse.rounds[:-1], last))
    cfg = replace(base, sparse=sparse)
    fs0, masks0 = plane_scene(renderer, drill, T0, 1)
    T1 = T0 @ MOTION
    fs1, _ = plane_scene(renderer, drill, T1, 2)
    tracker = Tracker([drill], renderer, cfg, models=store)
    tracker.start(fs0, drill.obj_id, T0, masks=masks0)
    assert _errors(drill, T0, T1)[0] > 1.0  # the motion is real
    (u,) = tracker.update(fs1)
    assert u.path == TrackPath.TRACKED, u.message
    assert u.status == PoseStatus.OK
    d_mm, d_deg = _errors(drill, u.T_world_from_obj, T1)
    assert d_mm <= 0.2 and d_deg <= 0.1, (d_mm, d_deg)
    assert 0.0 < u.confidence <= 1.0


def _occlude(fs: FrameSet, cams: set[int], box: tuple[int, int, int, int]) -> FrameSet:
    """A flat grey card 300 mm in front of the camera over `box` (x0, y0, x1, y1) in `cams`."""
    views = []
    for v in fs.views:
        rgb, depth = v.rgb.copy(), None if v.depth is None else v.depth.copy()
        if v.cam_id in cams:
            x0, y0, x1, y1 = box
            rgb[y0:y1, x0:x1] = (180, 170, 160)
            if depth is not None:
                depth[y0:y1, x0:x1] = 300.0
        views.append(View(v.cam_id, v.camera, rgb, depth))
    return FrameSet(views)


@pytest.mark.parametrize("occluded", [{0, 2}, {0, 1, 2, 3, 4}])
def test_occluded_instrument_keeps_its_track_or_is_lost(
    renderer: Renderer,
    forceps: Instrument,
    store: SparseModelStore,
    plane_scene: PlaneScene,
    occluded: set[int],
) -> None:
    """A card in front of the instrument (and its depth) in some or all views: the track is
    kept with an accurate pose or reported lost, never a wrong pose `ok`."""
    fs0, masks0 = plane_scene(renderer, forceps, T0, 1)
    T1 = T0 @ MOTION
    fs1, masks1 = plane_scene(renderer, forceps, T1, 2)
    # the card hides the middle 70 % of the instrument's image extent
    boxes = []
    for c in occluded:
        ys, xs = np.nonzero(masks1[c])
        w = xs.max() - xs.min()
        boxes.append(
            (c, (xs.min() + int(0.15 * w), ys.min() - 5, xs.max() - int(0.15 * w), ys.max() + 5))
        )
    fs_occ = fs1
    for c, box in boxes:
        fs_occ = _occlude(fs_occ, {c}, box)
    tracker = _tracker(renderer, forceps, store)
    tracker.start(fs0, forceps.obj_id, T0, masks=masks0)
    (u,) = tracker.update(fs_occ)
    if u.path == TrackPath.TRACKED:
        d_mm, d_deg = _errors(forceps, u.T_world_from_obj, T1)
        assert d_mm < 1.0 and d_deg < 1.0, (d_mm, d_deg, u)
    else:
        assert u.path == TrackPath.LOST and u.status == PoseStatus.REJECTED
        assert not np.isfinite(u.T_world_from_obj).any() and u.message


def test_an_instrument_taken_away_is_lost_not_ok(
    renderer: Renderer, forceps: Instrument, store: SparseModelStore, plane_scene: PlaneScene
) -> None:
    fs0, masks0 = plane_scene(renderer, forceps, T0, 1)
    empty, _ = plane_scene(renderer, None, T0, 2)
    tracker = _tracker(renderer, forceps, store)
    tracker.start(fs0, forceps.obj_id, T0, masks=masks0)
    (u,) = tracker.update(empty)
    assert u.path == TrackPath.LOST, u
    assert u.status == PoseStatus.REJECTED and u.confidence == 0.0


def test_models_are_cached_on_disk(renderer: Renderer, forceps: Instrument, tmp_path: Path) -> None:
    cfg = SparseModelConfig(n_views=162)
    a = SparseModelStore(tmp_path, cfg)
    tracker = Tracker([forceps], renderer, TrackingConfig(sparse_model=cfg), models=a)
    m1 = tracker.model_of(forceps.obj_id)
    assert a.stats == {"built": 1, "loaded": 0}
    assert len(list(tmp_path.glob("sparse-*.npz"))) == 1
    b = SparseModelStore(tmp_path, cfg)
    m2 = Tracker([forceps], renderer, TrackingConfig(sparse_model=cfg), models=b).model_of(
        forceps.obj_id
    )
    assert b.stats == {"built": 0, "loaded": 1}
    np.testing.assert_array_equal(m1.contour_xyz, m2.contour_xyz)
    np.testing.assert_array_equal(m1.surface_normal, m2.surface_normal)
    with pytest.raises(TrackingError, match="models"):
        Tracker([forceps], renderer, TrackingConfig(), models=b)  # other model settings


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"method": "fast"}, "method"), ({"n_views": 100}, "n_views")],
)
def test_bad_settings_name_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        if field == "method":
            TrackingConfig(**kwargs)  # type: ignore[arg-type]
        else:
            SparseModelConfig(**kwargs)  # type: ignore[arg-type]


def test_many_tracks_in_one_pass_equal_separate_steps(
    renderer: Renderer, forceps: Instrument, store: SparseModelStore, plane_scene: PlaneScene
) -> None:
    """`track_sparse_many` (all tracks' lines in one vectorised pass, as `Tracker.update`
    runs them) gives each track the pose and figures of its own `track_sparse` call: tracks
    with different starts, colour models and occluder maps (one without)."""
    fs0, masks0 = plane_scene(renderer, forceps, T0, 1)
    fs1, _ = plane_scene(renderer, forceps, T0 @ MOTION, 2)
    model = Tracker([forceps], renderer, models=store).model_of(forceps.obj_id)
    cfg, bins = SparseTrackConfig(), TrackingConfig().color_bins

    s0, s1 = frameset_stack(fs0), frameset_stack(fs1)
    C = len(s0.cam_ids)
    flat = TrackInputs(np.full((C, bins**3), 0.5), np.ones(C, bool))
    ms = [masks0.get(c) for c in s0.cam_ids]
    hf, hb, ok = learn_histograms(model, s0, flat, T0, bins, cfg, ms)
    assert ok.all()
    p = (hf + 1e-5) / (hf + hb + 2e-5)
    # a card nearer than the instrument over the left half of camera 1 (occluder map cells)
    oz = np.full((C, -(-480 // 4), -(-640 // 4)), np.inf, np.float32)
    oz[1, :, :80] = 100.0
    tins = [
        TrackInputs(p, np.ones(C, bool)),
        TrackInputs(p, np.ones(C, bool), oz),
        TrackInputs(np.clip(p, 0.2, 0.8), np.array([True, True, False, True, True])),
    ]
    starts = [T0, T0 @ make_T(rotation_exp(np.array([0.0, 0.01, 0.0])), [1.0, 0.0, 0.0]), T0]
    many = track_sparse_many([model] * 3, s1, tins, starts, cfg, bins)
    for tin, T, got in zip(tins, starts, many, strict=True):
        ref = track_sparse(model, s1, tin, T, cfg, bins)
        np.testing.assert_allclose(got.T_world_from_obj, ref.T_world_from_obj, atol=1e-9)
        assert (got.n_lines, got.n_depth, got.n_views) == (ref.n_lines, ref.n_depth, ref.n_views)
        assert got.region_score == pytest.approx(ref.region_score)
        assert got.per_view_score == pytest.approx(ref.per_view_score)
        assert got.samples is not None and ref.samples is not None
        np.testing.assert_array_equal(got.samples.bins, ref.samples.bins)
        np.testing.assert_array_equal(got.samples.ci, ref.samples.ci)
    # the three tracks differ: the test compares different systems, not one three times
    assert many[1].n_lines < many[0].n_lines and many[2].n_views == 4
    with pytest.raises(ValueError, match="same"):
        track_sparse_many([model], s1, tins, starts, cfg, bins)


def test_solver_steps_equal_the_reference_exponential() -> None:
    """The solver's batched step transforms (Rodrigues, all tracks at once) against
    `make_T(rotation_exp(omega), v)`, from no rotation to half a turn."""
    rng = np.random.default_rng(7)
    delta = np.concatenate([rng.normal(size=(6, 3)), rng.normal(size=(6, 3)) * 5.0], axis=1)
    delta[:, :3] *= np.array([0.0, 1e-13, 1e-6, 0.01, 0.5, np.pi])[:, None] / np.maximum(
        np.linalg.norm(delta[:, :3], axis=1, keepdims=True), 1e-300
    )
    got = _se3_steps(delta)
    for d, T in zip(delta, got, strict=True):
        np.testing.assert_allclose(T, make_T(rotation_exp(d[:3]), d[3:]), atol=1e-12)
