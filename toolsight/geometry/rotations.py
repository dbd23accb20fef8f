"""Rotation averaging, viewsphere sampling and symmetry-aware pose errors."""

from __future__ import annotations

import numpy as np
import trimesh

from toolsight.geometry.se3 import project_to_so3, rotation_angle_deg, rotation_exp


def average_rotations(Rs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """SVD projection of the (weighted) sum of rotations (..., N, 3, 3) -> (..., 3, 3).

    The chordal L2 mean (docs/architecture.md step 5: "rotations by SVD projection of the summed
    matrices"). Identical inputs give exactly that rotation.
    """
    Rs = np.asarray(Rs, dtype=np.float64)
    if Rs.ndim < 3 or Rs.shape[-2:] != (3, 3):
        raise ValueError(f"Rs must have shape (..., N, 3, 3), got {Rs.shape}")
    if weights is None:
        M = Rs.sum(axis=-3)
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != Rs.shape[:-2]:
            raise ValueError(f"weights must have shape {Rs.shape[:-2]}, got {w.shape}")
        M = np.einsum("...n,...nij->...ij", w, Rs)
    U, _, Vt = np.linalg.svd(M)
    det = np.linalg.det(U @ Vt)
    D = np.zeros(M.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = np.where(det < 0, -1.0, 1.0)
    return U @ D @ Vt


def icosphere_directions(n_views: int) -> np.ndarray:
    """Unit viewing directions (n_views, 3) from an icosphere: 12, 42, 162, 642 or 2562."""
    levels = {12: 0, 42: 1, 162: 2, 642: 3, 2562: 4}
    if n_views not in levels:
        raise ValueError(f"n_views must be one of {sorted(levels)}, got {n_views}")
    v = trimesh.creation.icosphere(subdivisions=levels[n_views]).vertices
    return np.asarray(v / np.linalg.norm(v, axis=1, keepdims=True), dtype=np.float64)


def R_cam_from_obj_looking_at(direction: np.ndarray) -> np.ndarray:
    """Rotations (N, 3, 3) of a camera on the viewsphere at `direction` (N, 3) (object frame)
    looking at the object origin: camera z = -direction."""
    d = np.asarray(direction, dtype=np.float64).reshape(-1, 3)
    z = -d / np.linalg.norm(d, axis=1, keepdims=True)
    up = np.tile([0.0, 0.0, 1.0], (len(z), 1))
    near_pole = np.abs(z[:, 2]) > 0.99
    up[near_pole] = [0.0, 1.0, 0.0]
    x = np.cross(z, up)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R_obj_from_cam = np.stack([x, y, z], axis=2)
    return np.swapaxes(R_obj_from_cam, 1, 2)


def rotation_hypotheses(n_views: int = 42, n_inplane: int = 6) -> np.ndarray:
    """R_cam_from_obj hypotheses (n_views * n_inplane, 3, 3): viewsphere x in-plane rotations."""
    R_view = R_cam_from_obj_looking_at(icosphere_directions(n_views))
    angles = np.arange(n_inplane) * (2.0 * np.pi / n_inplane)
    R_inplane = rotation_exp(np.stack([np.zeros_like(angles)] * 2 + [angles], axis=1))
    return np.einsum("aij,bjk->baik", R_inplane, R_view).reshape(-1, 3, 3)


def symmetric_rotation_error_deg(
    R_est: np.ndarray, R_gt: np.ndarray, symmetries: np.ndarray | None = None
) -> float:
    """Minimum geodesic angle (deg) between R_est and R_gt @ S over symmetry transforms S (K,4,4)
    of the object (BOP form, including the identity). Without symmetries: plain angle."""
    if symmetries is None or len(symmetries) == 0:
        return float(rotation_angle_deg(R_est, R_gt))
    R_sym = np.einsum("ij,kjl->kil", np.asarray(R_gt), np.asarray(symmetries)[:, :3, :3])
    return float(np.min(rotation_angle_deg(np.broadcast_to(R_est, R_sym.shape), R_sym)))


def symmetric_pose_error(
    T_est: np.ndarray, T_gt: np.ndarray, symmetries: np.ndarray | None = None
) -> tuple[float, float]:
    """(rotation error deg, translation error mm) minimised jointly over symmetry transforms.

    For symmetry S the ground truth T_gt @ S is equally correct; we take the S with the smallest
    rotation error and report its translation error (S may carry an offset, BOP style).
    """
    if symmetries is None or len(symmetries) == 0:
        symmetries = np.eye(4)[None]
    T_sym = np.einsum("ij,kjl->kil", np.asarray(T_gt), np.asarray(symmetries))
    r = rotation_angle_deg(np.broadcast_to(T_est[:3, :3], T_sym[:, :3, :3].shape), T_sym[:, :3, :3])
    t = np.linalg.norm(T_sym[:, :3, 3] - T_est[:3, 3], axis=1)
    k = int(np.argmin(r + 1e-6 * t))
    return float(r[k]), float(t[k])


__all__ = [
    "R_cam_from_obj_looking_at",
    "average_rotations",
    "icosphere_directions",
    "project_to_so3",
    "rotation_hypotheses",
    "symmetric_pose_error",
    "symmetric_rotation_error_deg",
]
