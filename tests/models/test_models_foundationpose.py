"""FoundationPose adapter: crop rule, layouts, update rule, refiner / scorer on stand-ins."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh

from tests.conftest import require_gl
from tests.models.conftest import standin_dirs
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import rotation_angle_deg, rotation_exp
from toolsight.instruments import Instrument, instrument_from_mesh
from toolsight.models.foundationpose import (
    ROT_NORMALIZER,
    FoundationPoseNetwork,
    FoundationPoseRefiner,
    FoundationPoseScorer,
    apply_refiner_update,
    bilateral_filter_depth,
    crop_window_tf,
    erode_depth,
    make_pair_batch,
    normalise_xyz,
    prepare_observation,
    rodrigues,
)
from toolsight.models.onnx_session import ModelContractError, ModelFileError
from toolsight.models.standins import write_foundationpose_standins
from toolsight.pose.backends import SessionInputs, create_coarse_backend
from toolsight.pose.coarse import CoarsePoseConfig, CoarsePoseEstimator
from toolsight.pose.types import PoseView
from toolsight.render import RenderItem, create_renderer
from toolsight.render.base import Renderer

K = np.array([[600.0, 0, 160], [0, 600.0, 120], [0, 0, 1]])


def _T(rotvec: tuple[float, float, float], t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_exp(np.asarray(rotvec))
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def scene() -> Iterator[dict[str, Any]]:
    box = trimesh.creation.box((60.0, 24.0, 12.0))
    box.visual.vertex_colors = np.tile([200, 120, 60, 255], (len(box.vertices), 1))
    inst = instrument_from_mesh(box, obj_id=1, name="box")
    require_gl()
    r = create_renderer("egl")
    r.add_mesh("box", inst.render_mesh)
    cams = [Camera(K, 320, 240), Camera(K, 320, 240, _T((0.0, 0.3, 0.0), (-100.0, 0, 20)))]
    T_world = _T((0.4, 0.3, 0.2), (5.0, -3.0, 350.0))
    views = []
    for i, cam in enumerate(cams):
        out = r.render([RenderItem("box", cam.T_cam_from_world @ T_world, 1)], cam, rgb=True)
        assert out.rgb is not None and out.mask.sum() > 500
        views.append(PoseView(i, cam, out.mask, out.rgb, out.depth))
    yield {"renderer": r, "inst": inst, "views": views, "T_world": T_world}
    r.release()


@pytest.fixture(scope="module")
def fp_dirs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("fp")
    return standin_dirs(root, write_foundationpose_standins, ("isaac", "tao"))


# -- crop rule, update rule, XYZ -----------------------------------------------------------------


def test_crop_window_hand_computed() -> None:
    K5 = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    # t = (0, 0, 500), d = 100, ratio 1.2: r = 60 mm -> 60 px around (320, 240)
    tf = crop_window_tf(K5, np.array([[0.0, 0, 500]]), 100.0, 1.2)[0]
    s = 160 / 120
    np.testing.assert_allclose(tf, [[s, 0, -260 * s], [0, s, -180 * s], [0, 0, 1]])
    # t = (10.3, 0, 400): c = (332.875, 240), radius 75 px; sides rounded separately:
    # left 257.875 -> 258, right 407.875 -> 408, top 165, bottom 315
    tf = crop_window_tf(K5, np.array([[10.3, 0, 400]]), 100.0, 1.2)[0]
    np.testing.assert_allclose(
        tf, [[160 / 150, 0, -258 * 160 / 150], [0, 160 / 150, -165 * 160 / 150], [0, 0, 1]]
    )
    # scorer ratio 1.1 -> radius 55 mm -> 55 px at z = 500
    tf = crop_window_tf(K5, np.array([[0.0, 0, 500]]), 100.0, 1.1)[0]
    assert tf[0, 0] == pytest.approx(160 / 110)


def test_update_rule() -> None:
    T = np.stack([_T((0.1, -0.2, 0.3), (10.0, 20.0, 300.0))] * 3)
    same = apply_refiner_update(T, np.zeros((3, 3)), np.zeros((3, 3)), 80.0)
    np.testing.assert_allclose(same, T)
    rot = np.array([[0.3, 0.0, 0.0], [0.0, 0.0, -1.0], [50.0, 0.0, 0.0]])
    trans = np.array([[0.1, 0.0, -0.2], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    out = apply_refiner_update(T, trans, rot, 80.0)
    np.testing.assert_allclose(out[0, :3, 3], [14.0, 20.0, 292.0])  # t + trans * d/2 (mm)
    for i in range(3):
        dR = rotation_exp(np.tanh(rot[i]) * ROT_NORMALIZER).T
        np.testing.assert_allclose(out[i, :3, :3], dR @ T[i, :3, :3], atol=1e-12)
    # tanh saturates: never more than 20 degrees per step
    assert rotation_angle_deg(out[2, :3, :3], T[2, :3, :3]) == pytest.approx(20.0, abs=1e-3)
    np.testing.assert_allclose(rodrigues(rot), rotation_exp(rot), atol=1e-12)


def test_normalise_xyz_thresholds() -> None:
    xyz = np.zeros((1, 1, 4, 3), np.float32)
    xyz[0, 0, 0] = [10.0, 0.0, 300.0]  # fine
    xyz[0, 0, 1] = [10.0, 0.0, 0.5]  # z < 1 mm: whole pixel zeroed
    xyz[0, 0, 2] = [100.0, 0.0, 300.0]  # x normalised = 2.25 >= 2: only x zeroed
    xyz[0, 0, 3] = [10.0, 0.0, 50.0]  # below the scorer's 100 mm
    t = np.array([[0.0, 0.0, 310.0]])
    n = normalise_xyz(xyz.copy(), t, 40.0, 1.0)
    np.testing.assert_allclose(n[0, 0, 0], [0.25, 0.0, -0.25])
    np.testing.assert_allclose(n[0, 0, 1], 0.0)
    np.testing.assert_allclose(n[0, 0, 2], [0.0, 0.0, -0.25])
    assert n[0, 0, 3, 0] == pytest.approx(0.25) and n[0, 0, 3, 2] == 0.0  # (50-310)/40 < -2
    assert not normalise_xyz(xyz.copy(), t, 40.0, 100.0)[0, 0, 3].any()
    planar = normalise_xyz(xyz.transpose(0, 3, 1, 2).copy(), t, 40.0, 1.0, channels_first=True)
    np.testing.assert_array_equal(planar.transpose(0, 2, 3, 1), n)


def test_depth_filters() -> None:
    d = np.full((20, 20), 300.0, np.float32)
    d[:, 10:] = 0.0  # missing right half
    d[5, 5] = 0.0  # one-pixel hole
    d[15, 15] = 300.0  # isolated pixel in the missing half
    e = erode_depth(d)
    assert e[15, 15] == 0.0  # > 80 % of its window is missing
    assert e[10, 3] == 300.0 and e[5, 5] == 0.0
    b = bilateral_filter_depth(e)
    assert b[5, 5] == pytest.approx(300.0)  # hole filled from its neighbours
    np.testing.assert_allclose(b[2:18, 2:8], 300.0, rtol=1e-6)
    assert (b[:, 13:] == 0).all()


# -- files and layouts ---------------------------------------------------------------------------


def test_layout_detection_for_both_families(fp_dirs: dict[str, Path], tmp_path: Path) -> None:
    isaac = FoundationPoseNetwork("refiner", fp_dirs["isaac"])
    assert (isaac.family, isaac.layout) == ("isaac", "NHWC")
    assert (isaac.rendered_input, isaac.observed_input) == ("input1", "input2")
    assert isaac.output_names == ("output1", "output2") and isaac.fixed_batch is None
    tao = FoundationPoseNetwork("scorer", fp_dirs["tao"])
    assert (tao.family, tao.layout, tao.output_names) == ("tao", "NCHW", ("score_logit",))
    write_foundationpose_standins(tmp_path, "tao", layout="NHWC")
    assert FoundationPoseNetwork("refiner", tmp_path).layout == "NHWC"


def test_both_layouts_give_the_same_numbers(
    scene: dict[str, Any], fp_dirs: dict[str, Path]
) -> None:
    v = scene["views"][0]
    obs = prepare_observation(v.camera, v.rgb, v.depth)
    T = (v.camera.T_cam_from_world @ scene["T_world"])[None]
    A, B = make_pair_batch(scene["renderer"], "box", scene["inst"].diameter, obs, T, 1.2, 1.0)
    out = [FoundationPoseRefiner(fp_dirs[f]).predict(A, B) for f in ("isaac", "tao")]
    np.testing.assert_allclose(out[0][0], out[1][0], atol=1e-6)


def test_bad_layout_and_missing_files(tmp_path: Path) -> None:
    import onnx
    from onnx import TensorProto, helper

    g = helper.make_graph(
        [helper.make_node("ReduceMean", ["input1"], ["output1"], axes=[1, 2, 3], keepdims=0)],
        "bad",
        [
            helper.make_tensor_value_info("input1", TensorProto.FLOAT, ["N", 160, 160, 3]),
            helper.make_tensor_value_info("input2", TensorProto.FLOAT, ["N", 160, 160, 3]),
        ],
        [helper.make_tensor_value_info("output1", TensorProto.FLOAT, ["N"])],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(tmp_path / "score_model.onnx"))
    with pytest.raises(ModelContractError) as ei:
        FoundationPoseScorer(tmp_path)
    msg = str(ei.value)
    assert "score_model.onnx" in msg and "input1: float32 [N, 160, 160, 3]" in msg
    assert "input1: float32 [N, 160, 160, 6]" in msg and "axis 3 is 3, expected 6" in msg
    with pytest.raises(ModelFileError) as ei2:
        FoundationPoseRefiner(tmp_path)
    assert "refine_model.onnx" in str(ei2.value) and "refiner_net.onnx" in str(ei2.value)
    assert "inputA: float32 [N, 6, 160, 160]" in str(ei2.value)


def test_both_families_in_one_directory_need_a_choice(tmp_path: Path) -> None:
    write_foundationpose_standins(tmp_path, "isaac")
    write_foundationpose_standins(tmp_path, "tao")
    with pytest.raises(ModelFileError, match="family="):
        FoundationPoseRefiner(tmp_path)
    assert FoundationPoseRefiner(tmp_path, family="tao").network.family == "tao"


# -- refiner and scorer through the renderer -----------------------------------------------------


def _T_cam0(scene: dict[str, Any]) -> np.ndarray:
    """The box's true pose in the scene's first view, T_cam_from_obj."""
    return np.asarray(scene["views"][0].camera.T_cam_from_world @ scene["T_world"])


def _refine_in_view_0(
    scene: dict[str, Any],
    ref: FoundationPoseRefiner,
    T0: np.ndarray,
    iterations: int,
    **kw: Any,
) -> np.ndarray:
    """`ref.refine` of the box's (N, 4, 4) poses `T0` in the scene's first view."""
    v = scene["views"][0]
    return ref.refine(
        scene["renderer"],
        "box",
        scene["inst"].diameter,
        v.camera,
        v.rgb,
        v.depth,
        T0,
        iterations=iterations,
        **kw,
    )


@pytest.mark.parametrize("family", ["isaac", "tao"])
def test_refiner_moves_the_translation_to_the_observation(
    scene: dict[str, Any], fp_dirs: dict[str, Path], family: str
) -> None:
    T_gt = _T_cam0(scene)
    T0 = T_gt.copy()
    T0[:3, 3] += [6.0, -4.0, 10.0]
    T = _refine_in_view_0(scene, FoundationPoseRefiner(fp_dirs[family]), np.stack([T0, T_gt]), 5)
    assert T.shape == (2, 4, 4)
    assert np.linalg.norm(T[0, :3, 3] - T_gt[:3, 3]) < 1.5  # from 12.8 mm
    assert np.linalg.norm(T[1, :3, 3] - T_gt[:3, 3]) < 1.5
    np.testing.assert_allclose(T[:, :3, :3], [T_gt[:3, :3]] * 2, atol=1e-12)  # Δrot = 0


def test_known_rotation_output_rotates_by_the_update_rule(
    scene: dict[str, Any], tmp_path: Path
) -> None:
    write_foundationpose_standins(tmp_path, "isaac", trans_gain=0.0, rot_output=(0.0, 0.5, 0.0))
    T0 = _T_cam0(scene)
    ref = FoundationPoseRefiner(tmp_path)
    center = np.array([3.0, 0.0, 0.0])  # the update acts on the bbox-centred frame
    T = _refine_in_view_0(scene, ref, T0[None], 2, model_center=center)[0]
    dR = rotation_exp(np.array([0.0, np.tanh(0.5) * ROT_NORMALIZER, 0.0])).T
    np.testing.assert_allclose(T[:3, :3], dR @ dR @ T0[:3, :3], atol=1e-9)
    # the mesh centre stays put: t + R c is unchanged
    np.testing.assert_allclose(
        T[:3, 3] + T[:3, :3] @ center, T0[:3, 3] + T0[:3, :3] @ center, atol=1e-9
    )


def _count_runs(scorer: FoundationPoseScorer) -> list[int]:
    calls: list[int] = []
    session = scorer.network.onnx.session
    real = session.run

    class Spy:
        def __getattr__(self, name: str) -> Any:
            return getattr(session, name)

        def run(self, names: Any, feeds: dict[str, np.ndarray]) -> Any:
            calls.append(len(next(iter(feeds.values()))))
            return real(names, feeds)

    scorer.network.onnx.session = Spy()
    return calls


@pytest.mark.parametrize("family", ["isaac", "tao"])
def test_scorer_runs_one_pass_over_all_pairs(
    scene: dict[str, Any], fp_dirs: dict[str, Path], family: str
) -> None:
    scorer = FoundationPoseScorer(fp_dirs[family])
    calls = _count_runs(scorer)
    views = scene["views"]
    obs = [prepare_observation(v.camera, v.rgb, v.depth) for v in views]
    T_gt = scene["T_world"]
    hyps = [
        T_gt,
        T_gt @ _T((0.0, 0.0, 0.0), (8.0, 0.0, 0.0)),
        T_gt @ _T((0.5, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ]
    T = np.stack([[v.camera.T_cam_from_world @ H for v in views] for H in hyps])  # (3, 2, 4, 4)
    s = scorer.score_pairs(scene["renderer"], "box", scene["inst"].diameter, obs, T)
    assert calls == [6]  # N * V pairs, one forward pass
    assert s.shape == (3, 2)
    assert int(np.argmax(s.mean(axis=1))) == 0  # the true pose scores best
    # the stand-in, like the real scorer, depends on the whole sequence: chunks would differ
    alone = scorer.score_pairs(scene["renderer"], "box", scene["inst"].diameter, obs[:1], T[:1, :1])
    assert alone[0, 0] != pytest.approx(s[0, 0])


def test_pose_backend_through_the_registry(scene: dict[str, Any], fp_dirs: dict[str, Path]) -> None:
    inst: Instrument = scene["inst"]
    views = scene["views"]
    backend = create_coarse_backend("foundationpose", models_dir=fp_dirs["isaac"])
    assert backend.name == "foundationpose"
    session = backend.open_session(SessionInputs(scene["renderer"], "box", inst, views, True))
    assert session.n_views == 2 and session.prescore(np.zeros((1, 2, 4, 4))) is None
    T_gt = views[1].camera.T_cam_from_world @ scene["T_world"]
    T0 = T_gt.copy()
    T0[:3, 3] += [4.0, 4.0, -6.0]
    out = session.refine(1, T0[None])
    assert (
        np.linalg.norm(out.T_cam_from_obj[0, :3, 3] - T_gt[:3, 3])
        < np.linalg.norm(T0[:3, 3] - T_gt[:3, 3]) / 2
    )
    assert session.score(
        np.stack([[v.camera.T_cam_from_world @ scene["T_world"] for v in views]])
    ).shape == (1, 2)
    no_depth = [PoseView(v.cam_id, v.camera, v.mask, v.rgb, None) for v in views]
    with pytest.raises(ValueError, match="needs RGB and depth"):
        backend.open_session(SessionInputs(scene["renderer"], "box", inst, no_depth, True))
    with pytest.raises(ValueError, match="needs depth"):
        backend.open_session(SessionInputs(scene["renderer"], "box", inst, views, False))


def test_coarse_driver_runs_with_the_foundationpose_backend(
    scene: dict[str, Any], fp_dirs: dict[str, Path]
) -> None:
    renderer: Renderer = scene["renderer"]
    backend = create_coarse_backend("foundationpose", models_dir=fp_dirs["tao"])
    cfg = CoarsePoseConfig(
        n_views=12, n_inplane=1, iterations=2, score_k=0, backend="foundationpose", recenter=False
    )
    est = CoarsePoseEstimator(renderer, cfg, backend=backend)
    center = scene["T_world"][:3, 3] + np.array([3.0, -2.0, 4.0])
    res = est.estimate("box", scene["inst"], scene["views"], center)
    assert res.T_world_from_obj.shape == (4, 4)
    assert np.linalg.norm(res.T_world_from_obj[:3, 3] - scene["T_world"][:3, 3]) < 5.0
    assert np.isfinite(res.score) and len(res.candidate_scores) >= 2
