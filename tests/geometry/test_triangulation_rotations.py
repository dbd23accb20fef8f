from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from toolsight.geometry.rotations import (
    average_rotations,
    icosphere_directions,
    rotation_hypotheses,
    symmetric_pose_error,
    symmetric_rotation_error_deg,
)
from toolsight.geometry.se3 import make_T, random_rotation, rotation_angle_deg, rotation_exp
from toolsight.geometry.triangulation import closest_points_of_rays
from toolsight.instruments.model_info import ContinuousSymmetry, ModelInfo, symmetry_transforms

seeds = st.integers(min_value=0, max_value=2**31 - 1)


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_rays_with_known_intersection_and_miss(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = rng.normal(scale=300.0, size=3)
    d1, d2 = rng.normal(size=3), rng.normal(size=3)
    d1 /= np.linalg.norm(d1)
    d2 /= np.linalg.norm(d2)
    if abs(d1 @ d2) > 0.99:
        return
    n = np.cross(d1, d2)
    n /= np.linalg.norm(n)
    miss = rng.uniform(0.0, 20.0)
    # the rays' closest points are p -/+ miss/2 along the common normal
    o1 = p - 0.5 * miss * n - rng.uniform(500, 1500) * d1
    o2 = p + 0.5 * miss * n - rng.uniform(500, 1500) * d2
    mid, dist = closest_points_of_rays(o1, d1, o2, 3.0 * d2)
    np.testing.assert_allclose(mid, p, atol=1e-6)
    assert np.isclose(dist, miss, atol=1e-6)


def test_parallel_rays_do_not_divide_by_zero() -> None:
    mid, dist = closest_points_of_rays(
        np.zeros(3), np.array([0, 0, 1.0]), np.array([10.0, 0, 0]), np.array([0, 0, 2.0])
    )
    assert np.all(np.isfinite(mid)) and np.isclose(dist, 10.0)


def test_rays_vectorised_over_pairs() -> None:
    rng = np.random.default_rng(0)
    o1, d1, o2, d2 = (rng.normal(size=(7, 5, 3)) for _ in range(4))
    mid, dist = closest_points_of_rays(o1, d1, o2, d2)
    assert mid.shape == (7, 5, 3) and dist.shape == (7, 5)
    m0, d0 = closest_points_of_rays(o1[3, 2], d1[3, 2], o2[3, 2], d2[3, 2])
    np.testing.assert_allclose(mid[3, 2], m0)
    assert np.isclose(dist[3, 2], d0)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_average_of_identical_rotations_is_exact(seed: int) -> None:
    R = random_rotation(np.random.default_rng(seed))
    np.testing.assert_allclose(average_rotations(np.stack([R] * 5)), R, atol=1e-12)
    np.testing.assert_allclose(
        average_rotations(np.stack([R] * 3), np.array([1, 2, 3.0])), R, atol=1e-12
    )


def test_averaging_noise_reduces_with_views() -> None:
    rng = np.random.default_rng(7)
    errs: dict[int, list[float]] = {1: [], 2: [], 5: [], 20: []}
    for _ in range(200):
        R = random_rotation(rng)
        for n in errs:
            noisy = np.stack(
                [rotation_exp(rng.normal(scale=np.radians(3.0), size=3)) @ R for _ in range(n)]
            )
            errs[n].append(float(rotation_angle_deg(average_rotations(noisy), R)))
    med = {n: np.median(v) for n, v in errs.items()}
    assert med[1] > med[2] > med[5] > med[20]
    assert med[20] < 0.35 * med[1]


def test_weighted_average_follows_weights() -> None:
    R_a = np.eye(3)
    R_b = rotation_exp(np.array([0.0, 0.0, np.radians(20.0)]))
    R = average_rotations(np.stack([R_a, R_b]), np.array([1.0, 3.0]))
    assert rotation_angle_deg(R, R_b) < rotation_angle_deg(R, R_a)


def test_icosphere_and_hypotheses() -> None:
    for n in (42, 162, 642):
        d = icosphere_directions(n)
        assert d.shape == (n, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    R = rotation_hypotheses(42, 6)
    assert R.shape == (252, 3, 3)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    # all distinct, and the viewsphere covers SO(3): a random rotation is within ~30 deg
    rng = np.random.default_rng(0)
    worst = max(
        float(rotation_angle_deg(np.broadcast_to(Q, R.shape), R).min())
        for Q in random_rotation(rng, 200)
    )
    assert worst < 40.0


def test_symmetry_aware_errors() -> None:
    info = ModelInfo(
        100.0,
        (-5, -5, -50),
        (10, 10, 100),
        symmetries_continuous=(ContinuousSymmetry((0.0, 0.0, 1.0)),),
    )
    syms = symmetry_transforms(info)
    R_gt = random_rotation(np.random.default_rng(3))
    T_gt = make_T(R_gt, [10.0, 20.0, 800.0])
    spin = rotation_exp(np.array([0.0, 0.0, np.radians(73.0)]))  # about the symmetry axis
    T_est = make_T(R_gt @ spin, [10.0, 20.0, 803.0])
    assert rotation_angle_deg(T_est[:3, :3], R_gt) > 70
    assert symmetric_rotation_error_deg(T_est[:3, :3], R_gt, syms) < 0.6
    r, t = symmetric_pose_error(T_est, T_gt, syms)
    assert r < 0.6 and np.isclose(t, 3.0)
    r0, t0 = symmetric_pose_error(T_est, T_gt, None)
    assert r0 > 70 and np.isclose(t0, 3.0)
