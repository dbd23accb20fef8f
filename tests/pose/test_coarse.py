"""Multi-view coarse pose (classical backend) on rendered synthetic scenes, view fusion, registry.

Scenes: five 640x480 cameras on a ring around the origin at ~1 m looking at it, one bundled
instrument at a random rotation near the origin; masks (and depth, optionally noisy) rendered by
the renderer; the triangulated centre is perturbed by 15 mm. The awl is left out of the accuracy
tests: apart from a 4.5 mm hook at its 0.5 mm-thin tip it is a body of revolution, so its spin
about its axis is not observable at this resolution (its ADD-S error is still small).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from tests.conftest import ring_cameras
from toolsight.geometry.camera import Camera
from toolsight.geometry.rotations import symmetric_pose_error
from toolsight.geometry.se3 import (
    make_T,
    random_rotation,
    rotation_angle_deg,
    rotation_exp,
)
from toolsight.instruments.bundled import bundled_instrument
from toolsight.instruments.instrument import Instrument
from toolsight.pose.backends import (
    RefineOutput,
    SessionInputs,
    available_coarse_backends,
    create_coarse_backend,
)
from toolsight.pose.backends.classical import ClassicalBackend, ClassicalBackendConfig
from toolsight.pose.coarse import (
    CoarsePoseConfig,
    CoarsePoseEstimator,
    estimate_coarse_pose,
    fuse_view_estimates,
    fuse_view_estimates_information,
)
from toolsight.pose.types import PoseView
from toolsight.render import RenderItem
from toolsight.render.base import Renderer

NAMES = ("scalpel", "forceps", "needle_holder", "towel_clamp", "retractor")


@pytest.fixture(scope="module")
def instruments(renderer: Renderer) -> dict[str, Instrument]:
    out = {}
    for name in (*NAMES, "screwdriver"):
        ins = bundled_instrument(name)
        renderer.add_mesh(name, ins.render_mesh)
        out[name] = ins
    return out


@pytest.fixture(scope="module")
def backend() -> ClassicalBackend:
    return ClassicalBackend()  # shared: per-instrument distance fields are built once


@dataclass
class Scene:
    name: str
    T_world_from_obj: np.ndarray
    views: list[PoseView]
    center: np.ndarray


def make_scene(
    renderer: Renderer,
    name: str,
    rng: np.random.Generator,
    *,
    depth_noise_mm: float | None = 1.0,
    center_error_mm: float = 15.0,
    cameras: list[Camera] | None = None,
) -> Scene:
    """depth_noise_mm: None = RGB only, 0 = exact rendered depth, > 0 = Gaussian noise."""
    T = make_T(random_rotation(rng), rng.uniform(-40.0, 40.0, size=3))
    views = []
    for cam_id, cam in enumerate(cameras or ring_cameras()):
        out = renderer.render([RenderItem(name, cam.T_cam_from_world @ T)], cam, rgb=False)
        assert out.mask.sum() > 30
        depth = None
        if depth_noise_mm is not None:
            noise = depth_noise_mm * rng.standard_normal(out.depth.shape).astype(np.float32)
            depth = np.where(out.mask, out.depth + noise, 0.0).astype(np.float32)
        views.append(PoseView(cam_id, cam, out.mask.copy(), None, depth))
    d = rng.normal(size=3)
    center = T[:3, 3] + center_error_mm * d / np.linalg.norm(d)
    return Scene(name, T, views, center)


def _errors(
    renderer: Renderer,
    backend: ClassicalBackend,
    instruments: dict[str, Instrument],
    scenes: list[Scene],
    config: CoarsePoseConfig,
    cams: list[int] | None = None,
    use_depth: bool = True,
) -> np.ndarray:
    est = CoarsePoseEstimator(renderer, config, backend, use_depth=use_depth)
    errs = []
    for s in scenes:
        views = [v for v in s.views if cams is None or v.cam_id in cams]
        res = est.estimate(s.name, instruments[s.name], views, s.center)
        assert res.T_world_from_obj.shape == (4, 4)
        assert np.isfinite(res.score) and res.runner_up_margin >= 0.0
        assert sorted(res.per_view_scores) == sorted(v.cam_id for v in views)
        errs.append(
            symmetric_pose_error(
                res.T_world_from_obj, s.T_world_from_obj, instruments[s.name].symmetries()
            )
        )
    return np.array(errs)


def _ok(errs: np.ndarray) -> np.ndarray:
    return (errs[:, 0] <= 10.0) & (errs[:, 1] <= 10.0)


@pytest.fixture(scope="module")
def scenes_rgbd(renderer: Renderer, instruments: dict[str, Instrument]) -> list[Scene]:
    rng = np.random.default_rng(11)
    return [make_scene(renderer, NAMES[i % len(NAMES)], rng) for i in range(10)]


@pytest.mark.parametrize(
    ("cams", "use_depth", "min_ok", "max_median"),
    [
        pytest.param(None, True, 0.9, (3.0, 3.0), id="five_views_rgbd"),
        # silhouettes alone leave the spin of thin instruments about their axis weakly observed
        pytest.param(None, False, 0.8, (6.0, 5.0), id="five_views_rgb_only"),
        pytest.param([1, 3], True, 0.8, None, id="two_views_rgbd"),
    ],
)
def test_lands_in_the_basin(
    renderer: Renderer,
    backend: ClassicalBackend,
    instruments: dict[str, Instrument],
    scenes_rgbd: list[Scene],
    cams: list[int] | None,
    use_depth: bool,
    min_ok: float,
    max_median: tuple[float, float] | None,
) -> None:
    """At least `min_ok` of the scenes within 10 deg / 10 mm of the truth, and the median
    errors (deg, mm) at most `max_median`."""
    config = CoarsePoseConfig()
    errs = _errors(renderer, backend, instruments, scenes_rgbd, config, cams, use_depth)
    assert _ok(errs).mean() >= min_ok, errs
    if max_median is not None:
        assert np.median(errs[:, 0]) <= max_median[0] and np.median(errs[:, 1]) <= max_median[1]


def test_exact_depth_and_large_centre_error(
    renderer: Renderer, backend: ClassicalBackend, instruments: dict[str, Instrument]
) -> None:
    rng = np.random.default_rng(5)
    scenes = [
        make_scene(renderer, name, rng, depth_noise_mm=0.0, center_error_mm=25.0)
        for name in ("scalpel", "needle_holder", "towel_clamp")
    ]
    errs = _errors(renderer, backend, instruments, scenes, CoarsePoseConfig())
    assert _ok(errs).all(), errs


def test_masks_cut_by_the_image_border(
    renderer: Renderer, backend: ClassicalBackend, instruments: dict[str, Instrument]
) -> None:
    """Two of five views see only part of the instrument (cut by the image border); pixels
    outside the image must not count against a hypothesis."""
    rng = np.random.default_rng(8)
    scenes = []
    for name in ("scalpel", "needle_holder", "retractor"):
        s = make_scene(renderer, name, rng)
        for i in (0, 2):
            v = s.views[i]
            xs = np.nonzero(v.mask)[1]
            K = v.camera.K.copy()
            K[0, 2] -= (xs.min() + xs.max()) / 2.0  # the object's middle on the left border
            cam = Camera(K, 640, 480, v.camera.T_cam_from_world)
            out = renderer.render(
                [RenderItem(name, cam.T_cam_from_world @ s.T_world_from_obj)], cam, rgb=False
            )
            assert out.mask[:, 0].any()
            s.views[i] = PoseView(v.cam_id, cam, out.mask.copy(), None, out.depth.copy())
        scenes.append(s)
    errs = _errors(renderer, backend, instruments, scenes, CoarsePoseConfig())
    assert _ok(errs).all(), errs


def test_rotationally_symmetric_instrument(
    renderer: Renderer, backend: ClassicalBackend, instruments: dict[str, Instrument]
) -> None:
    ins = instruments["screwdriver"]
    assert ins.info.symmetries_continuous
    rng = np.random.default_rng(2)
    est = CoarsePoseEstimator(renderer, CoarsePoseConfig(), backend, use_depth=False)
    for _ in range(3):
        s = make_scene(renderer, "screwdriver", rng, depth_noise_mm=None)
        res = est.estimate("screwdriver", ins, s.views, s.center)
        assert res.n_hypotheses < 100  # the spin about the axis is deduplicated away
        r_err, t_err = symmetric_pose_error(
            res.T_world_from_obj, s.T_world_from_obj, ins.symmetries()
        )
        assert r_err <= 5.0 and t_err <= 10.0
        # the axis itself is right even though the spin is arbitrary
        axis_est = res.T_world_from_obj[:3, 0]
        axis_gt = s.T_world_from_obj[:3, 0]
        assert abs(axis_est @ axis_gt) >= np.cos(np.radians(5.0))
        # candidates that differ only by the spin are not counted as runner-ups
        assert res.runner_up_margin >= 0.0


def test_estimate_coarse_pose_function_and_result(
    renderer: Renderer, instruments: dict[str, Instrument], scenes_rgbd: list[Scene]
) -> None:
    s = scenes_rgbd[0]
    cfg = CoarsePoseConfig(n_views=12, n_inplane=6, top_k=6, refine_k=3, score_k=3)
    CoarsePoseEstimator(renderer, cfg).prepare(instruments[s.name])  # warm-up runs
    res = estimate_coarse_pose(renderer, s.name, instruments[s.name], s.views, s.center, cfg)
    assert res.n_hypotheses == 72
    assert set(res.timings_s) >= {"prepare", "prescore", "refine", "score", "total"}
    assert res.candidates_T_world_from_obj.shape[1:] == (4, 4)
    assert np.all(np.diff(res.candidate_scores) <= 0)
    assert res.score == pytest.approx(res.candidate_scores[0])
    for v in s.views:
        assert np.allclose(
            res.T_cam_from_obj[v.cam_id], v.camera.T_cam_from_world @ res.T_world_from_obj
        )


def test_view_and_input_validation(
    renderer: Renderer, instruments: dict[str, Instrument], scenes_rgbd: list[Scene]
) -> None:
    s = scenes_rgbd[0]
    ins = instruments[s.name]
    est = CoarsePoseEstimator(renderer)
    with pytest.raises(ValueError, match="at least one PoseView"):
        est.estimate(s.name, ins, [], s.center)
    empty = [PoseView(v.cam_id, v.camera, np.zeros_like(v.mask)) for v in s.views]
    with pytest.raises(ValueError, match="no view has a mask"):
        est.estimate(s.name, ins, empty, s.center)
    bad = [PoseView(0, s.views[0].camera, s.views[0].mask[:10])]
    with pytest.raises(ValueError, match="mask shape"):
        est.estimate(s.name, ins, bad, s.center)
    with pytest.raises(ValueError, match="center_world"):
        est.estimate(s.name, ins, s.views, np.array([0.0, np.inf, 0.0]))
    with pytest.raises(ValueError, match="fusion"):
        CoarsePoseConfig(fusion="median")
    with pytest.raises(ValueError, match="n_prescore_points"):
        ClassicalBackendConfig(n_points=50, n_prescore_points=60)


# -- fusion of per-view estimates ----------------------------------------------------------------


def test_svd_averaging_beats_single_views() -> None:
    rng = np.random.default_rng(0)
    n, V, sigma = 200, 5, np.radians(6.0)
    R_gt = random_rotation(rng, n)
    T = np.tile(np.eye(4), (n, V, 1, 1))
    T[..., :3, :3] = rotation_exp(rng.normal(size=(n, V, 3)) * sigma) @ R_gt[:, None]
    t_gt = rng.normal(size=(n, 3)) * 100.0
    T[..., :3, 3] = t_gt[:, None] + rng.normal(size=(n, V, 3)) * 5.0
    fused = fuse_view_estimates(T)
    err_fused = rotation_angle_deg(fused[:, :3, :3], R_gt)
    err_views = rotation_angle_deg(T[..., :3, :3], R_gt[:, None])  # (n, V)
    assert err_fused.mean() < 0.6 * err_views.mean(axis=0).min()  # better than any view
    assert np.mean(err_fused < np.median(err_views, axis=1)) > 0.9
    terr_f = np.linalg.norm(fused[:, :3, 3] - t_gt, axis=1)
    terr_v = np.linalg.norm(T[..., :3, 3] - t_gt[:, None], axis=2)
    assert terr_f.mean() < 0.6 * terr_v.mean(axis=0).min()
    # identical per-view estimates are returned exactly; weights select views
    same = np.repeat(T[:, :1], V, axis=1)
    assert np.allclose(fuse_view_estimates(same), T[:, 0], atol=1e-12)
    w = np.zeros((n, V))
    w[:, 2] = 1.0
    assert np.allclose(fuse_view_estimates(T, w), T[:, 2], atol=1e-12)
    with pytest.raises(ValueError, match="weights"):
        fuse_view_estimates(T, -w)


def test_information_fusion_lets_each_view_decide_what_it_sees() -> None:
    """Views that are noisy along their own viewing ray (like a silhouette's depth) fuse better
    with their information matrices than by a plain mean."""
    rng = np.random.default_rng(1)
    V, n = 4, 100
    R_wc = np.stack([rotation_exp(rng.normal(size=3)) for _ in range(V)])  # world_from_cam
    T0 = np.tile(np.eye(4), (n, 1, 1))
    T_true = T0.copy()
    T_true[:, :3, 3] = rng.normal(size=(n, 3)) * 5.0
    per_view = np.repeat(T_true[:, None], V, axis=1)
    H = np.zeros((n, V, 6, 6))
    for v in range(V):
        ray = R_wc[v][:, 2]
        per_view[:, v, :3, 3] += rng.normal(size=(n, 1)) * 20.0 * ray  # error along the ray
        per_view[:, v, :3, 3] += rng.normal(size=(n, 3)) * 0.2
        H[:, v] = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1e-3])  # camera z badly observed
    info = fuse_view_estimates_information(T0, per_view, H, R_wc)
    plain = fuse_view_estimates(per_view)
    e_info = np.linalg.norm(info[:, :3, 3] - T_true[:, :3, 3], axis=1)
    e_plain = np.linalg.norm(plain[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert e_info.mean() < 0.2 * e_plain.mean()
    # with isotropic information it is the plain mean (to first order)
    iso = fuse_view_estimates_information(T0, per_view, np.tile(np.eye(6), (n, V, 1, 1)), R_wc)
    assert np.allclose(iso[:, :3, 3], plain[:, :3, 3], atol=1e-4)


# -- backend registry ----------------------------------------------------------------------------


def test_backend_registry_names_known_backends() -> None:
    assert available_coarse_backends() == ["classical", "foundationpose"]
    assert isinstance(create_coarse_backend("classical"), ClassicalBackend)
    cfg = ClassicalBackendConfig(gn_steps=2)
    assert create_coarse_backend("classical", config=cfg).config is cfg
    with pytest.raises(ValueError, match=r"unknown coarse pose backend 'nope'.*classical.*found"):
        create_coarse_backend("nope")
    with pytest.raises(ValueError, match=r"unknown coarse pose backend 'nope'; available"):
        CoarsePoseEstimator(None, CoarsePoseConfig(backend="nope"))  # type: ignore[arg-type]


class _IdentityBackend:
    """A minimal foreign backend: no pre-score, identity refinement, constant score."""

    name = "identity"

    def __init__(self) -> None:
        self.refined: list[int] = []
        self.scored: list[tuple[int, ...]] = []

    def open_session(self, inputs: SessionInputs):  # type: ignore[no-untyped-def]
        backend = self
        views = inputs.views

        class Session:
            n_views = len(views)

            def prescore(self, T: np.ndarray) -> None:
                return None

            def refine(self, view_index: int, T: np.ndarray) -> RefineOutput:
                backend.refined.append(len(T))
                return RefineOutput(np.array(T))

            def score(self, T: np.ndarray) -> np.ndarray:
                backend.scored.append(T.shape)
                return np.ones(T.shape[:2])

        return Session()


def test_foreign_backend_plugs_in(
    renderer: Renderer, instruments: dict[str, Instrument], scenes_rgbd: list[Scene]
) -> None:
    """Without a pre-score every hypothesis is refined in every view and scored in one call
    over all (hypothesis, view) pairs, as the FoundationPose refiner / scorer expect."""
    s = scenes_rgbd[0]
    fake = _IdentityBackend()
    cfg = CoarsePoseConfig(n_views=12, n_inplane=2, iterations=2, score_k=0)
    res = CoarsePoseEstimator(
        renderer, cfg, fake
    ).estimate(  # type: ignore[arg-type]
        s.name, instruments[s.name], s.views[:3], s.center
    )
    assert fake.refined == [24] * 6  # 2 iterations x 3 views, all 24 hypotheses
    assert len(fake.scored) == 1 and fake.scored[0][1:] == (3, 4, 4)
    assert res.n_hypotheses == 24


def test_backend_kwargs_reach_the_backend_factory(tmp_path) -> None:
    from toolsight.pose.coarse import CoarsePoseConfig, CoarsePoseEstimator

    empty = tmp_path / "no_models_here"
    empty.mkdir()
    cfg = CoarsePoseConfig(
        backend="foundationpose", backend_kwargs={"foundationpose": {"models_dir": str(empty)}}
    )
    with pytest.raises(Exception, match="no_models_here"):
        _ = CoarsePoseEstimator(None, cfg).backend  # type: ignore[arg-type]


def test_the_coarse_backend_is_created_on_first_use(renderer: Renderer, tmp_path) -> None:
    """A process that only refines (the refinement service) never loads the coarse backend:
    with FoundationPose configured and no model files, construction succeeds and the clear
    missing-file error comes on first use."""
    from toolsight.models.onnx_session import ModelFileError
    from toolsight.pose.pipeline import PipelineConfig, PosePipeline

    cfg = CoarsePoseConfig(
        backend="foundationpose", backend_kwargs={"foundationpose": {"models_dir": str(tmp_path)}}
    )
    est = CoarsePoseEstimator(renderer, cfg)
    PosePipeline([bundled_instrument("scalpel")], renderer, PipelineConfig(coarse=cfg))
    with pytest.raises(ModelFileError, match="refine"):
        _ = est.backend
