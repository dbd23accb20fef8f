"""The one place where frame, unit and file-format conventions are converted.

toolsight works in millimetres with OpenCV cameras (x right, y down, z forward). A 4x4 transform
`T_a_from_b` maps homogeneous points in frame b to frame a: `x_a = T_a_from_b @ x_b`.
BOP stores `cam_R_m2c`/`cam_t_m2c` (object -> camera) and `cam_R_w2c`/`cam_t_w2c`
(world -> camera) as row-major 3x3 lists and mm translations; OpenGL uses y up, z backward.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Length unit names accepted at the I/O edge and their factor to millimetres.
UNIT_TO_MM: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0}

#: OpenCV camera frame -> OpenGL camera frame (flip y and z).
T_gl_from_cv: np.ndarray = np.diag([1.0, -1.0, -1.0, 1.0])


def units_to_mm(unit: str) -> float:
    """Return the factor that converts `unit` ("mm", "cm", "m") to millimetres."""
    try:
        return UNIT_TO_MM[unit]
    except KeyError:
        raise ValueError(f"units must be one of {sorted(UNIT_TO_MM)}, got {unit!r}") from None


def T_from_bop(R: Sequence[float] | np.ndarray, t: Sequence[float] | np.ndarray) -> np.ndarray:
    """BOP `cam_R_*` (9 values, row-major) and `cam_t_*` (3 values, mm) -> (4, 4) float64."""
    R_arr = np.asarray(R, dtype=np.float64).reshape(-1)
    t_arr = np.asarray(t, dtype=np.float64).reshape(-1)
    if R_arr.size != 9:
        raise ValueError(f"BOP rotation needs 9 values, got {R_arr.size}")
    if t_arr.size != 3:
        raise ValueError(f"BOP translation needs 3 values, got {t_arr.size}")
    T = np.eye(4)
    T[:3, :3] = R_arr.reshape(3, 3)
    T[:3, 3] = t_arr
    return T


def T_to_bop(T: np.ndarray) -> tuple[list[float], list[float]]:
    """(4, 4) transform -> BOP (`R` 9 floats row-major, `t` 3 floats mm)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T must have shape (4, 4), got {T.shape}")
    return [float(v) for v in T[:3, :3].reshape(-1)], [float(v) for v in T[:3, 3]]


def K_from_bop(cam_K: Sequence[float] | np.ndarray) -> np.ndarray:
    """BOP `cam_K` (9 values, row-major) -> (3, 3) float64 intrinsics."""
    K = np.asarray(cam_K, dtype=np.float64).reshape(-1)
    if K.size != 9:
        raise ValueError(f"cam_K needs 9 values, got {K.size}")
    return K.reshape(3, 3)


def gl_projection_from_K(
    K: np.ndarray, width: int, height: int, near: float, far: float
) -> np.ndarray:
    """OpenGL clip-from-camera matrix for OpenCV intrinsics `K` and an image of width x height.

    Apply it to OpenGL camera coordinates (`T_gl_from_cv @ x_cv`). Pixel centres follow OpenCV:
    pixel (u, v) covers [u-0.5, u+0.5]; row 0 is the top image row after a vertical flip of the
    framebuffer (`flip_gl_image`).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    s = K[0, 1]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 1] = -2.0 * s / width
    P[0, 2] = 1.0 - 2.0 * (cx + 0.5) / width
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 0.5) / height - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P


def flip_gl_image(img: np.ndarray) -> np.ndarray:
    """OpenGL framebuffer rows (bottom first) -> image rows (top first)."""
    return np.ascontiguousarray(img[::-1])


def quaternion_xyzw_from_R(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) unit quaternion (x, y, z, w), canonical: w >= 0.

    q and -q are the same rotation; toolsight reports the one with w >= 0 (and, when w = 0,
    the first non-zero of z, y, x positive), the order of ROS `geometry_msgs/Quaternion` and
    scipy's `as_quat()` (docs/conventions.md). Raises ValueError for a matrix that is not a
    rotation (R^T R != I beyond 1e-5 or det <= 0).
    """
    from scipy.spatial.transform import Rotation

    M = np.asarray(R, dtype=np.float64)
    if M.shape != (3, 3) or not np.all(np.isfinite(M)):
        raise ValueError(f"R must be a finite (3, 3) rotation matrix, got shape {M.shape}")
    if np.abs(M.T @ M - np.eye(3)).max() > 1e-5 or np.linalg.det(M) <= 0:
        raise ValueError("R is not a rotation matrix (R^T R != I or det <= 0)")
    q = np.asarray(Rotation.from_matrix(M).as_quat(), dtype=np.float64)
    q /= np.linalg.norm(q)
    for i in (3, 2, 1, 0):  # the first non-zero component from w down decides the sign
        if q[i] != 0.0:
            return -q if q[i] < 0 else q
    return q
