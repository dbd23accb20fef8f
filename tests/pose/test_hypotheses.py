"""Rotation hypotheses: icosphere x in-plane, symmetry deduplication, coverage, world poses."""

from __future__ import annotations

import numpy as np
import pytest

from toolsight.geometry.se3 import random_rotation, rotation_angle_deg, rotation_exp
from toolsight.instruments.model_info import ContinuousSymmetry, ModelInfo, symmetry_transforms
from toolsight.pose.hypotheses import (
    dedup_rotations,
    pose_hypotheses_world,
    rotation_hypotheses_dedup,
    symmetric_angle_matrix_deg,
)


def _info(**kw: object) -> ModelInfo:
    return ModelInfo(150.0, (-75.0, -5.0, -2.0), (150.0, 10.0, 4.0), **kw)  # type: ignore[arg-type]


CONTINUOUS_X = symmetry_transforms(
    _info(symmetries_continuous=(ContinuousSymmetry((1.0, 0.0, 0.0)),)), 0.04
)
FLIP_X = symmetry_transforms(_info(symmetries_discrete=(np.diag([1.0, -1.0, -1.0, 1.0]),)))


def _coverage_deg(Rs: np.ndarray, syms: np.ndarray | None, n: int = 1500) -> np.ndarray:
    """Angle from random rotations to the nearest hypothesis modulo symmetry."""
    Q = random_rotation(np.random.default_rng(7), n)
    return symmetric_angle_matrix_deg(Q, Rs, syms).min(axis=1)


def test_asymmetric_object_keeps_all_252() -> None:
    Rs = rotation_hypotheses_dedup(42, 6, None)
    assert Rs.shape == (252, 3, 3)
    assert np.allclose(np.einsum("nji,njk->nik", Rs, Rs), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(Rs), 1.0)
    # the identity-only symmetry set is the same as none
    assert len(rotation_hypotheses_dedup(42, 6, np.eye(4)[None])) == 252


def test_continuous_symmetry_collapses_the_spin() -> None:
    Rs = rotation_hypotheses_dedup(42, 6, CONTINUOUS_X, dedup_deg=10.0)
    assert 20 <= len(Rs) <= 80  # ~ one per axis direction instead of 252
    # no two kept hypotheses are duplicates modulo the symmetry
    D = symmetric_angle_matrix_deg(Rs, Rs, CONTINUOUS_X)
    np.fill_diagonal(D, np.inf)
    assert D.min() >= 10.0


def test_discrete_flip_halves_the_set() -> None:
    Rs = rotation_hypotheses_dedup(42, 6, FLIP_X, dedup_deg=10.0)
    assert 100 <= len(Rs) <= 160


@pytest.mark.parametrize("syms", [None, FLIP_X, CONTINUOUS_X], ids=["asym", "flip", "axial"])
def test_coverage_modulo_symmetry(syms: np.ndarray | None) -> None:
    Rs = rotation_hypotheses_dedup(42, 6, syms, dedup_deg=10.0)
    d = _coverage_deg(Rs, syms)
    assert np.percentile(d, 95) <= 30.0
    assert d.max() <= 36.0


def test_symmetric_angle_matches_symmetry() -> None:
    R = random_rotation(np.random.default_rng(1))
    S = FLIP_X[1, :3, :3]
    assert symmetric_angle_matrix_deg(R[None], (R @ S)[None], FLIP_X)[0, 0] < 1e-5
    assert symmetric_angle_matrix_deg(R[None], (R @ S)[None], None)[0, 0] == pytest.approx(180.0)
    spun = R @ rotation_exp(np.array([0.7, 0.0, 0.0]))
    assert symmetric_angle_matrix_deg(R[None], spun[None], CONTINUOUS_X)[0, 0] < 2.5


def test_dedup_drops_near_copies_only() -> None:
    rng = np.random.default_rng(3)
    base = random_rotation(rng, 20)
    jitter = rotation_exp(rng.normal(size=(20, 3)) * np.radians(1.0)) @ base
    keep = dedup_rotations(np.concatenate([base, jitter]), None, threshold_deg=5.0)
    # the random base set is far apart; each jittered copy is a duplicate of its original
    D = rotation_angle_deg(base[:, None], base[None])
    np.fill_diagonal(D, np.inf)
    assert D.min() > 5.0
    assert np.array_equal(keep, np.arange(20))
    with pytest.raises(ValueError, match="threshold_deg"):
        dedup_rotations(base, None, threshold_deg=0.0)


def test_world_hypotheses_sit_at_the_centre() -> None:
    Rs = rotation_hypotheses_dedup(12, 2, None)
    T_ref = np.eye(4)
    T_ref[:3, :3] = random_rotation(np.random.default_rng(5))
    T_ref[:3, 3] = [10.0, 20.0, 30.0]
    c = np.array([1.0, -2.0, 800.0])
    T = pose_hypotheses_world(Rs, T_ref, c)
    assert T.shape == (24, 4, 4)
    assert np.allclose(T[:, :3, 3], c)
    assert np.allclose(T[:, :3, :3], T_ref[:3, :3] @ Rs)
    with pytest.raises(ValueError, match="center_world"):
        pose_hypotheses_world(Rs, T_ref, np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="R_ref_from_obj"):
        pose_hypotheses_world(Rs[:, :2], T_ref, c)
