"""SE(3) and SO(3) helpers on 4x4 / 3x3 float64 arrays (translations in mm)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) and translation (3,) -> (4, 4) transform."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (..., 4, 4) without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def compose(*Ts: np.ndarray) -> np.ndarray:
    """Product of transforms left to right: compose(T_a_from_b, T_b_from_c) = T_a_from_c."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply T (4, 4) to points X (N, 3) -> (N, 3)."""
    X = np.asarray(X, dtype=np.float64)
    return X @ T[:3, :3].T + T[:3, 3]


def rotation_exp(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3) in radians -> rotation matrices (..., 3, 3)."""
    rv = np.asarray(rotvec, dtype=np.float64)
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(rv.shape[:-1] + (3, 3))


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> axis-angle (..., 3) in radians."""
    Rm = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(Rm.reshape(-1, 3, 3)).as_rotvec().reshape(Rm.shape[:-2] + (3,))


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius) to a 3x3 matrix, via SVD with det = +1."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniformly random rotation(s): (3, 3) or (n, 3, 3)."""
    R = Rotation.random(1 if n is None else n, random_state=rng).as_matrix()
    return R[0] if n is None else R


def perturbed(T: np.ndarray, rng: np.random.Generator, deg: float, mm: float) -> np.ndarray:
    """(4, 4) `T` with its rotation turned by exactly `deg` about a random axis through the
    frame's origin and its translation moved by exactly `mm` in a random direction (in the
    frame `T` maps into): a test or benchmark start pose at a known distance."""
    axis = rng.normal(size=3)
    step = rng.normal(size=3)
    out = np.array(T, dtype=np.float64, copy=True)
    out[:3, :3] = rotation_exp(axis / np.linalg.norm(axis) * np.radians(deg)) @ out[:3, :3]
    out[:3, 3] += step / np.linalg.norm(step) * mm
    return out


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations (..., 3, 3), in degrees."""
    R_rel = np.einsum("...ji,...jk->...ik", np.asarray(R_a), np.asarray(R_b))
    cos = (np.trace(R_rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """T_world_from_cam of an OpenCV camera at `eye` looking at `target` (image y ~ -up)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along `up`: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(x) < 1e-9:
            x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)
