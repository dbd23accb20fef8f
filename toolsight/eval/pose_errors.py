"""6D pose errors: ADD, ADD-S, ADD(-S), MSSD, translation / rotation errors, the mm/deg test.

All transforms are `T_cam_from_obj`-style (4, 4) float64 with translations in mm; model points
are (N, 3) in the object frame, mm. Definitions follow Hinterstoisser et al. (ACCV 2012) and the
BOP toolkit (`bop_toolkit_lib/pose_error.py`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from toolsight.geometry.rotations import symmetric_pose_error, symmetric_rotation_error_deg
from toolsight.geometry.se3 import transform_points


def _check_T(T: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def _check_pts(pts: np.ndarray) -> np.ndarray:
    arr = np.asarray(pts, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
        raise ValueError(f"pts must have shape (N, 3) with N >= 1, got {arr.shape}")
    return arr


def _check_syms(symmetries: np.ndarray | None) -> np.ndarray | None:
    if symmetries is None:
        return None
    arr = np.asarray(symmetries, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"symmetries must have shape (K, 4, 4), got {arr.shape}")
    return arr


def add(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> float:
    """ADD (mm): mean distance between model points `pts` (N, 3) mm moved by T_est and by T_gt."""
    T_est, T_gt, pts = _check_T(T_est, "T_est"), _check_T(T_gt, "T_gt"), _check_pts(pts)
    d = transform_points(T_est, pts) - transform_points(T_gt, pts)
    return float(np.linalg.norm(d, axis=1).mean())


def adds(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> float:
    """ADD-S (mm): mean over the GT-posed model points of the distance to the closest
    estimate-posed model point (Hinterstoisser 2012 / BOP `adi`); `pts` (N, 3) mm."""
    T_est, T_gt, pts = _check_T(T_est, "T_est"), _check_T(T_gt, "T_gt"), _check_pts(pts)
    pts_est = transform_points(T_est, pts)
    pts_gt = transform_points(T_gt, pts)
    dists, _ = cKDTree(pts_est).query(pts_gt, k=1)
    return float(np.mean(dists))


def add_or_adds(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray, symmetric: bool) -> float:
    """ADD(-S) (mm): ADD-S for symmetric objects, ADD otherwise."""
    return adds(T_est, T_gt, pts) if symmetric else add(T_est, T_gt, pts)


def mssd(
    T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray, symmetries: np.ndarray | None = None
) -> float:
    """MSSD (mm, BOP19): min over symmetry transforms S (K, 4, 4) of the max distance between
    `pts` (N, 3) mm posed by T_est and by T_gt @ S. Without symmetries: identity only."""
    T_est, T_gt, pts = _check_T(T_est, "T_est"), _check_T(T_gt, "T_gt"), _check_pts(pts)
    syms = _check_syms(symmetries)
    if syms is None or len(syms) == 0:
        syms = np.eye(4)[None]
    pts_est = transform_points(T_est, pts)
    T_sym = np.einsum("ij,kjl->kil", T_gt, syms)
    pts_gt = np.einsum("kij,nj->kni", T_sym[:, :3, :3], pts) + T_sym[:, None, :3, 3]
    return float(np.min(np.linalg.norm(pts_gt - pts_est[None], axis=2).max(axis=1)))


def translation_error(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Δt (mm): Euclidean distance between the translations of T_est and T_gt."""
    T_est, T_gt = _check_T(T_est, "T_est"), _check_T(T_gt, "T_gt")
    return float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def rotation_error_deg(
    T_est: np.ndarray, T_gt: np.ndarray, symmetries: np.ndarray | None = None
) -> float:
    """ΔR (deg): geodesic angle between the rotations, minimised over the object's symmetry
    transforms (K, 4, 4) (identity included, see `symmetry_transforms`) when given."""
    T_est, T_gt = _check_T(T_est, "T_est"), _check_T(T_gt, "T_gt")
    syms = _check_syms(symmetries)
    return symmetric_rotation_error_deg(T_est[:3, :3], T_gt[:3, :3], syms)


def within_mm_deg(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    symmetries: np.ndarray | None = None,
    max_mm: float = 5.0,
    max_deg: float = 5.0,
) -> bool:
    """The n mm / n° test (default 5 mm / 5°), symmetry-aware: rotation and translation errors
    are taken for the same symmetry transform (`symmetric_pose_error`)."""
    if max_mm < 0 or max_deg < 0:
        raise ValueError(f"max_mm and max_deg must be >= 0, got {max_mm}, {max_deg}")
    T_est, T_gt = _check_T(T_est, "T_est"), _check_T(T_gt, "T_gt")
    r, t = symmetric_pose_error(T_est, T_gt, _check_syms(symmetries))
    return bool(r < max_deg and t < max_mm)


__all__ = [
    "add",
    "add_or_adds",
    "adds",
    "mssd",
    "rotation_error_deg",
    "translation_error",
    "within_mm_deg",
]
