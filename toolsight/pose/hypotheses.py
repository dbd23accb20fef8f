"""Coarse-pose rotation hypotheses (docs/architecture.md step 5), deduplicated under object
symmetries.

FoundationPose samples 42 icosphere viewing directions x 6 in-plane rotations = 252 rotations;
toolsight expresses them in the world frame (through a reference camera) and puts them at the
instance's triangulated centre. Hypotheses that coincide modulo a symmetry of the instrument are
redundant work for the refiner, so they are dropped; for a continuous symmetry this collapses the
spin about the symmetry axis.
"""

from __future__ import annotations

import numpy as np

from toolsight.geometry.rotations import rotation_hypotheses
from toolsight.suppression import greedy_keep


def _check_rotations(Rs: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(Rs, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (3, 3):
        raise ValueError(f"{name} must have shape (N, 3, 3), got {arr.shape}")
    return arr


def _check_symmetries(symmetries: np.ndarray | None) -> np.ndarray:
    if symmetries is None:
        return np.eye(4)[None]
    arr = np.asarray(symmetries, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or len(arr) == 0:
        raise ValueError(f"symmetries must have shape (K, 4, 4) with K >= 1, got {arr.shape}")
    return arr


def symmetric_angle_matrix_deg(
    R_a: np.ndarray, R_b: np.ndarray, symmetries: np.ndarray | None = None
) -> np.ndarray:
    """Pairwise rotation distance modulo symmetry, min_S angle(R_a[i], R_b[j] @ S), in degrees.

    Args:
        R_a: (N, 3, 3) rotations (e.g. R_world_from_obj).
        R_b: (M, 3, 3) rotations in the same frames.
        symmetries: (K, 4, 4) object symmetry transforms (identity included) or None.
    Returns:
        (N, M) float64 angles in degrees.
    """
    R_a = _check_rotations(R_a, "R_a")
    R_b = _check_rotations(R_b, "R_b")
    S = _check_symmetries(symmetries)[:, :3, :3]
    # trace(R_a^T R_b S) = sum_ij R_a[i,j] (R_b S)[i,j]; max over S of the cosine
    RbS = np.einsum("mij,kjl->mkil", R_b, S).reshape(len(R_b), len(S), 9)
    Ra = R_a.reshape(len(R_a), 9)
    best = np.full((len(R_a), len(R_b)), -np.inf)
    chunk = max(1, 4_000_000 // max(1, len(R_a) * len(S)))
    for m0 in range(0, len(R_b), chunk):
        tr = np.einsum("ni,mki->nmk", Ra, RbS[m0 : m0 + chunk])
        best[:, m0 : m0 + chunk] = tr.max(axis=2)
    cos = np.clip((best - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def dedup_rotations(
    Rs: np.ndarray, symmetries: np.ndarray | None = None, threshold_deg: float = 10.0
) -> np.ndarray:
    """Indices of the rotations kept by greedy deduplication modulo symmetry.

    Rotation j is dropped when an earlier kept rotation i satisfies
    min_S angle(R_i, R_j @ S) < threshold_deg (S over the object's symmetries, right-multiplied:
    the object-frame symmetry of BOP `T_gt @ S`).

    Args:
        Rs: (N, 3, 3) rotations (any common left frame: camera or world).
        symmetries: (K, 4, 4) symmetry transforms (identity included) or None (asymmetric).
        threshold_deg: duplicate threshold in degrees (> 0).
    Returns:
        (M,) int64 indices into `Rs`, increasing.
    """
    Rs = _check_rotations(Rs, "Rs")
    if not threshold_deg > 0:
        raise ValueError(f"threshold_deg must be > 0, got {threshold_deg}")
    return greedy_keep(symmetric_angle_matrix_deg(Rs, Rs, symmetries) < threshold_deg)


def rotation_hypotheses_dedup(
    n_views: int = 42,
    n_inplane: int = 6,
    symmetries: np.ndarray | None = None,
    dedup_deg: float = 10.0,
) -> np.ndarray:
    """Icosphere x in-plane R_ref_from_obj hypotheses, deduplicated under `symmetries`.

    Args:
        n_views: icosphere viewing directions (12, 42, 162, 642, 2562).
        n_inplane: in-plane rotations per direction (>= 1).
        symmetries: (K, 4, 4) object symmetries (identity included) or None.
        dedup_deg: duplicate threshold (degrees); 0 disables deduplication.
    Returns:
        (M, 3, 3) float64 rotations of the object in a reference camera frame, M <= n_views *
        n_inplane (= for an asymmetric object).
    """
    if n_inplane < 1:
        raise ValueError(f"n_inplane must be >= 1, got {n_inplane}")
    Rs = rotation_hypotheses(n_views, n_inplane)
    if dedup_deg <= 0:
        return Rs
    return Rs[dedup_rotations(Rs, symmetries, dedup_deg)]


def pose_hypotheses_world(
    R_ref_from_obj: np.ndarray, T_world_from_ref: np.ndarray, center_world: np.ndarray
) -> np.ndarray:
    """World-frame pose hypotheses T_world_from_obj (M, 4, 4) mm.

    Args:
        R_ref_from_obj: (M, 3, 3) rotation hypotheses in a reference frame (e.g. a camera).
        T_world_from_ref: (4, 4) pose of that reference frame in the world, mm.
        center_world: (3,) mm, translation of every hypothesis (the triangulated centre).
    """
    R = _check_rotations(R_ref_from_obj, "R_ref_from_obj")
    T_ref = np.asarray(T_world_from_ref, dtype=np.float64)
    if T_ref.shape != (4, 4):
        raise ValueError(f"T_world_from_ref must have shape (4, 4), got {T_ref.shape}")
    c = np.asarray(center_world, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise ValueError(f"center_world must be a finite (3,) vector, got {c}")
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = np.einsum("ij,mjk->mik", T_ref[:3, :3], R)
    T[:, :3, 3] = c
    return T


__all__ = [
    "dedup_rotations",
    "pose_hypotheses_world",
    "rotation_hypotheses_dedup",
    "symmetric_angle_matrix_deg",
]
