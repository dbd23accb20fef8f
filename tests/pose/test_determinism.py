"""The pose pipeline is bit-reproducible: repeated calls in one process, and a fresh process,
give identical arrays (the services compare in-process and service results).

The cause of the earlier 1e-7 to 1e-5 mm differences: `cv2.distanceTransform(...,
DIST_MASK_PRECISE)` rounds by where its output buffer starts (modulo 32 bytes), which changed
with the allocation history; `toolsight.pose.backends.classical.exact_distance_transform`
writes into an aligned buffer. Its test catches that cause every time; the pipeline tests
guard the whole path (caches, renderer state) but caught the old cause only now and then (the
1-ulp differences in far-field distances rarely reach a pose).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from toolsight.data.frameset import FrameSet, View
from toolsight.detection.types import Instance3D, Masklet
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at, make_T, random_rotation
from toolsight.instruments.bundled import bundled_instrument
from toolsight.instruments.instrument import Instrument
from toolsight.pose.backends.classical import exact_distance_transform
from toolsight.pose.pipeline import PipelineConfig, PosePipeline
from toolsight.render import RenderItem, create_renderer
from toolsight.render.base import Renderer


def _jitter(rng: np.random.Generator) -> list[np.ndarray]:
    """Allocations of odd sizes, so that later arrays land at other addresses."""
    return [np.empty(int(rng.integers(1, 3000)), np.uint8) for _ in range(int(rng.integers(1, 9)))]


def test_exact_distance_transform_does_not_depend_on_the_allocation_history() -> None:
    from scipy import ndimage

    yy, xx = np.mgrid[:56, :61]
    outside = np.ones((56, 61), bool)
    outside[20:25, 5:56] = False
    outside[((xx - 40) / 9.0) ** 2 + ((yy - 38) / 5.0) ** 2 < 1] = False
    rng = np.random.default_rng(0)
    keep = []
    first = exact_distance_transform(outside)
    assert first.dtype == np.float32 and first.shape == outside.shape
    for _ in range(64):
        keep.append(_jitter(rng))
        np.testing.assert_array_equal(exact_distance_transform(outside), first)
    ref = ndimage.distance_transform_edt(outside)
    np.testing.assert_allclose(first, ref, atol=1e-4)
    with pytest.raises(ValueError, match="outside"):
        exact_distance_transform(outside[None])


# far enough for masks of ~50-150 px, whose crops' distance transforms varied with the
# buffer address in every view before the fix
_CAM_DIST_MM = 2000.0


def _cameras(n: int) -> list[Camera]:
    K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    cams = []
    for i in range(n):
        az = np.radians(360.0 * i / n + 15.0)
        el = np.radians(35.0 + 25.0 * (i % 2))
        eye = _CAM_DIST_MM * np.array(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
        )
        cams.append(Camera(K, 640, 480, inverse(look_at(eye, np.zeros(3), np.array([0, 0, 1.0])))))
    return cams


def _scene(
    renderer: Renderer, ins: Instrument, seed: int, n_cams: int
) -> tuple[FrameSet, Instance3D]:
    rng = np.random.default_rng(seed)
    T = make_T(random_rotation(rng), rng.uniform(-30.0, 30.0, size=3))
    key = f"gt_{ins.name}"
    if not renderer.has_mesh(key):
        renderer.add_mesh(key, ins.render_mesh)
    views, masklets = [], {}
    for cam_id, cam in enumerate(_cameras(n_cams)):
        out = renderer.render([RenderItem(key, cam.T_cam_from_world @ T)], cam, rgb=False)
        depth = np.where(out.mask, out.depth, 0.0).astype(np.float32)
        views.append(View(cam_id, cam, np.zeros((cam.height, cam.width, 3), np.uint8), depth))
        masklets[cam_id] = Masklet.from_mask(cam_id, out.mask.copy())
    center = T[:3, 3] + np.array([8.0, -6.0, 5.0])
    return FrameSet(views), Instance3D(ins.obj_id, center, 1.0, masklets)


_CASES = (("forceps", 3, 5), ("scalpel", 7, 2))  # (instrument, scene seed, views)


def _estimate_all(renderer: Renderer, jitter_seed: int | None) -> np.ndarray:
    """(cases, 4 + 3 + 1, 4, 4): per case the refined pose, the coarse candidates (padded
    with nan) and a matrix of the scores, for bitwise comparison."""
    rng = np.random.default_rng(jitter_seed)
    keep = []
    inss = [bundled_instrument(name) for name, _, _ in _CASES]
    pipe = PosePipeline(inss, renderer, PipelineConfig())
    scenes = [_scene(renderer, ins, s, n) for ins, (_, s, n) in zip(inss, _CASES, strict=True)]
    rows = []
    for fs, inst in scenes:
        if jitter_seed is not None:
            keep.append(_jitter(rng))
        coarse = pipe.coarse_instance(fs, inst)
        keep.append(_jitter(rng) if jitter_seed is not None else [])
        pose = pipe.refine_instance(fs, inst, coarse)
        cand = np.full((3, 4, 4), np.nan)
        cand[: len(coarse.candidates_T_world_from_obj)] = coarse.candidates_T_world_from_obj[:3]
        scores = np.full((4, 4), np.nan)
        scores[0, : min(4, len(coarse.candidate_scores))] = coarse.candidate_scores[:4]
        scores[1, :3] = (pose.coarse_score, pose.final_score, pose.score_margin)
        rows.append(np.concatenate([pose.T_world_from_obj[None], cand, scores[None]]))
    return np.stack(rows)


@pytest.fixture(scope="module")
def first_results(renderer: Renderer) -> np.ndarray:
    return _estimate_all(renderer, None)


def test_repeated_estimates_in_one_process_are_identical(
    renderer: Renderer, first_results: np.ndarray
) -> None:
    assert np.isfinite(first_results[:, 0]).all()
    for seed in (1, 2, 3):
        again = _estimate_all(renderer, seed)
        assert np.array_equal(again, first_results, equal_nan=True), (
            f"max difference {np.nanmax(np.abs(again - first_results))}"
        )


def test_a_fresh_process_gives_identical_estimates(
    first_results: np.ndarray, tmp_path: Path
) -> None:
    out = tmp_path / "poses.npy"
    subprocess.run([sys.executable, __file__, str(out)], check=True, timeout=300)
    fresh = np.load(out)
    assert np.array_equal(fresh, first_results, equal_nan=True), (
        f"max difference {np.nanmax(np.abs(fresh - first_results))}"
    )


if __name__ == "__main__":  # the fresh process of the test above
    _r = create_renderer("egl")
    np.save(sys.argv[1], _estimate_all(_r, None))
    _r.release()
