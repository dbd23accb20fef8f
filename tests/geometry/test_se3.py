from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from toolsight.geometry.se3 import (
    compose,
    inverse,
    look_at,
    make_T,
    perturbed,
    project_to_so3,
    random_rotation,
    rotation_angle_deg,
    rotation_exp,
    rotation_log,
    transform_points,
)

seeds = st.integers(min_value=0, max_value=2**31 - 1)


def _random_T(rng: np.random.Generator) -> np.ndarray:
    return make_T(random_rotation(rng), rng.normal(scale=500.0, size=3))


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_random_rotation_is_proper(seed: int) -> None:
    R = random_rotation(np.random.default_rng(seed))
    assert np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(seeds, st.floats(0.0, 170.0), st.floats(0.0, 100.0))
def test_perturbed_moves_by_exactly_the_given_angle_and_distance(
    seed: int, deg: float, mm: float
) -> None:
    rng = np.random.default_rng(seed)
    T = _random_T(rng)
    P = perturbed(T, rng, deg, mm)
    assert np.isclose(rotation_angle_deg(P[:3, :3], T[:3, :3]), deg, atol=1e-5)
    assert np.isclose(np.linalg.norm(P[:3, 3] - T[:3, 3]), mm, atol=1e-9)
    np.testing.assert_allclose(P[3], [0, 0, 0, 1])


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_inverse_round_trip(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T = _random_T(rng)
    np.testing.assert_allclose(compose(T, inverse(T)), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(inverse(inverse(T)), T, atol=1e-9)
    np.testing.assert_allclose(inverse(T), np.linalg.inv(T), atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_compose_matches_point_mapping(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T_a_from_b, T_b_from_c = _random_T(rng), _random_T(rng)
    X_c = rng.normal(scale=100.0, size=(10, 3))
    direct = transform_points(compose(T_a_from_b, T_b_from_c), X_c)
    chained = transform_points(T_a_from_b, transform_points(T_b_from_c, X_c))
    np.testing.assert_allclose(direct, chained, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_exp_log_round_trip(seed: int) -> None:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    rv = axis / np.linalg.norm(axis) * rng.uniform(0.0, np.pi - 1e-3)
    np.testing.assert_allclose(rotation_log(rotation_exp(rv)), rv, atol=1e-9)
    assert np.isclose(
        rotation_angle_deg(np.eye(3), rotation_exp(rv)), np.degrees(np.linalg.norm(rv))
    )


def test_project_to_so3_recovers_rotation_from_noise() -> None:
    rng = np.random.default_rng(0)
    R = random_rotation(rng)
    R_hat = project_to_so3(R + rng.normal(scale=1e-3, size=(3, 3)))
    assert np.isclose(np.linalg.det(R_hat), 1.0)
    assert rotation_angle_deg(R, R_hat) < 0.2


def test_look_at_points_camera_z_at_target() -> None:
    eye = np.array([1000.0, 200.0, 800.0])
    T_world_from_cam = look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    z_world = T_world_from_cam[:3, 2]
    np.testing.assert_allclose(z_world, -eye / np.linalg.norm(eye), atol=1e-12)
    assert np.isclose(np.linalg.det(T_world_from_cam[:3, :3]), 1.0)
    # image "up" (-y) points roughly to world +z
    assert -T_world_from_cam[2, 1] > 0
