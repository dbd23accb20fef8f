"""Pose errors against hand-computed cases and a brute-force ADD-S reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from toolsight.eval.pose_errors import (
    add,
    add_or_adds,
    adds,
    mssd,
    rotation_error_deg,
    translation_error,
    within_mm_deg,
)
from toolsight.geometry.se3 import make_T, rotation_exp
from toolsight.instruments.model_info import ContinuousSymmetry, ModelInfo, symmetry_transforms


def _rot(axis: list[float], deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    return rotation_exp(a / np.linalg.norm(a) * np.radians(deg))


def _circle(r: float, n: int = 360) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([r * np.cos(a), r * np.sin(a), np.zeros(n)], axis=1)


def _cylinder(r: float, h: float, n_ang: int = 720, n_h: int = 5) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * np.pi, n_ang, endpoint=False)
    z = np.linspace(-h / 2, h / 2, n_h)
    A, Z = np.meshgrid(a, z)
    return np.stack([r * np.cos(A).ravel(), r * np.sin(A).ravel(), Z.ravel()], axis=1)


def _adds_brute(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> float:
    pe = pts @ T_est[:3, :3].T + T_est[:3, 3]
    pg = pts @ T_gt[:3, :3].T + T_gt[:3, 3]
    d = np.linalg.norm(pg[:, None, :] - pe[None, :, :], axis=2)
    return float(d.min(axis=1).mean())


T_GT = make_T(_rot([0.3, -0.5, 0.8], 37.0), [10.0, -20.0, 300.0])


def test_add_pure_translation_is_the_offset() -> None:
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 30.0
    T_est = T_GT.copy()
    T_est[:3, 3] += [0.0, 3.0, 0.0]
    assert add(T_est, T_GT, pts) == pytest.approx(3.0, abs=1e-9)
    assert translation_error(T_est, T_GT) == pytest.approx(3.0, abs=1e-9)
    assert rotation_error_deg(T_est, T_GT) == pytest.approx(0.0, abs=1e-6)
    assert mssd(T_est, T_GT, pts) == pytest.approx(3.0, abs=1e-9)


def test_add_rotation_about_z_of_circle() -> None:
    r = 25.0
    pts = _circle(r)
    T_gt = make_T(np.eye(3), [0.0, 0.0, 200.0])
    T_est = make_T(_rot([0, 0, 1], 2.0), [0.0, 0.0, 200.0])
    expected = 2.0 * r * np.sin(np.radians(1.0))
    assert add(T_est, T_gt, pts) == pytest.approx(expected, rel=1e-9)
    assert mssd(T_est, T_gt, pts) == pytest.approx(expected, rel=1e-9)
    assert rotation_error_deg(T_est, T_gt) == pytest.approx(2.0, abs=1e-6)
    assert translation_error(T_est, T_gt) == pytest.approx(0.0, abs=1e-12)


def test_adds_of_cylinder_rotated_about_axis_is_near_zero_while_add_is_not() -> None:
    r = 5.0
    pts = _cylinder(r, 100.0)
    T_est = T_GT @ make_T(_rot([0, 0, 1], 30.0), np.zeros(3))
    spacing = 2.0 * np.pi * r / 720
    assert adds(T_est, T_GT, pts) < 1e-6 * spacing + 1e-9
    assert add(T_est, T_GT, pts) == pytest.approx(2.0 * r * np.sin(np.radians(15.0)), rel=1e-9)
    assert add_or_adds(T_est, T_GT, pts, symmetric=True) == adds(T_est, T_GT, pts)
    assert add_or_adds(T_est, T_GT, pts, symmetric=False) == add(T_est, T_GT, pts)
    # A rotation off the grid of the samples: ADD-S is at most half the sample spacing.
    T_off = T_GT @ make_T(_rot([0, 0, 1], 30.25), np.zeros(3))
    assert adds(T_off, T_GT, pts) <= spacing / 2 + 1e-9


def test_adds_matches_brute_force() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3)) * np.array([40.0, 10.0, 5.0])
    for _ in range(5):
        T_est = make_T(_rot(rng.normal(size=3), rng.uniform(0, 90)), rng.normal(size=3) * 10)
        T_gt = make_T(_rot(rng.normal(size=3), rng.uniform(0, 90)), rng.normal(size=3) * 10)
        assert adds(T_est, T_gt, pts) == pytest.approx(_adds_brute(T_est, T_gt, pts), rel=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    rv=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    t=st.lists(st.floats(-50.0, 50.0), min_size=3, max_size=3),
)
def test_adds_never_exceeds_add(rv: list[float], t: list[float]) -> None:
    pts = np.random.default_rng(2).normal(size=(50, 3)) * 20.0
    T_est = make_T(rotation_exp(np.asarray(rv)), t)
    assert adds(T_est, T_GT, pts) <= add(T_est, T_GT, pts) + 1e-9
    assert add(T_GT, T_GT, pts) == 0.0


def test_rotation_error_with_discrete_symmetry() -> None:
    flip = make_T(_rot([0, 0, 1], 180.0), np.zeros(3))
    syms = np.stack([np.eye(4), flip])
    T_est = T_GT @ flip @ make_T(_rot([1, 0, 0], 3.0), np.zeros(3))
    assert rotation_error_deg(T_est, T_GT) == pytest.approx(180.0, abs=0.5)
    assert rotation_error_deg(T_est, T_GT, syms) == pytest.approx(3.0, abs=1e-6)
    box = np.array([[x, y, z] for x in (-20, 20) for y in (-5, 5) for z in (-2, 2)], float)
    assert mssd(T_GT @ flip, T_GT, box, syms) == pytest.approx(0.0, abs=1e-9)
    assert mssd(T_GT @ flip, T_GT, box) > 30.0


def test_within_mm_deg() -> None:
    T_est = T_GT @ make_T(_rot([1, 1, 0], 2.0), np.zeros(3))
    T_est[:3, 3] += [3.0, 0.0, 0.0]
    assert within_mm_deg(T_est, T_GT)
    assert not within_mm_deg(T_est, T_GT, max_mm=2.9)
    assert not within_mm_deg(T_est, T_GT, max_deg=1.9)
    T_far = T_est.copy()
    T_far[:3, 3] += [0.0, 0.0, 6.0]
    assert not within_mm_deg(T_far, T_GT)
    # Symmetric object rotated by 90 deg about its axis: passes only with the symmetries.
    info = ModelInfo(
        10.0, (0, 0, 0), (1, 1, 1), symmetries_continuous=(ContinuousSymmetry((0, 0, 1)),)
    )
    syms = symmetry_transforms(info)
    T_sym = T_GT @ make_T(_rot([0, 0, 1], 90.0), np.zeros(3))
    assert not within_mm_deg(T_sym, T_GT)
    assert within_mm_deg(T_sym, T_GT, syms)
    assert rotation_error_deg(T_sym, T_GT, syms) < 0.6  # discretisation step of the symmetry


def test_validation_messages() -> None:
    pts = np.zeros((4, 3))
    with pytest.raises(ValueError, match="T_est must have shape"):
        add(np.eye(3), np.eye(4), pts)
    with pytest.raises(ValueError, match="T_gt must be finite"):
        adds(np.eye(4), np.full((4, 4), np.nan), pts)
    with pytest.raises(ValueError, match="pts must have shape"):
        add(np.eye(4), np.eye(4), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="pts must have shape"):
        add(np.eye(4), np.eye(4), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="symmetries must have shape"):
        rotation_error_deg(np.eye(4), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="max_mm"):
        within_mm_deg(np.eye(4), np.eye(4), max_mm=-1.0)
