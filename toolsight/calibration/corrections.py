"""Per-camera extrinsic corrections: how they are parametrised, applied, gauge-fixed and scored.

A correction of camera c is a small world-frame motion `E_c` (4, 4) with

    T_cam_from_world_corrected = T_cam_from_world_written @ E_c,

i.e. the camera sees the world moved by `E_c`. Reported in the camera's own frame it is
`T_true_from_written = T_written @ E_c @ inverse(T_written)` (rotation degrees, translation mm):
the transform that takes the written camera frame to the corrected one, the inverse of an
injected `T_written_from_true` (`toolsight.data.synth.real_rig`).

Gauge: the instruments fix the cameras only relative to each other; moving the whole world by G
(`E_c -> E_c @ inverse(G)` for every camera, instrument poses `G @ T_world_from_obj`) changes no
pose in any camera frame. `zero_mean_gauge` picks the G that makes the world-frame twists of the
corrections (about a pivot point, the instruments' centroid) average to zero.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from toolsight.geometry.se3 import inverse, make_T, rotation_exp, rotation_log


def exp_about(delta: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """(4, 4) motion of twist `delta` = (omega rad, upsilon mm) (6,): rotation Exp(omega)
    about `pivot` (3,) mm, then translation upsilon."""
    R = rotation_exp(np.asarray(delta[:3], np.float64))
    p = np.asarray(pivot, np.float64)
    return make_T(R, p - R @ p + np.asarray(delta[3:], np.float64))


def log_about(T: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """Twist (6,) (omega rad, upsilon mm) with `exp_about(twist, pivot) == T`."""
    p = np.asarray(pivot, np.float64)
    return np.concatenate([rotation_log(T[:3, :3]), T[:3, :3] @ p + T[:3, 3] - p])


def camera_frame_correction(T_cam_from_world_written: np.ndarray, E: np.ndarray) -> np.ndarray:
    """`T_true_from_written` (4, 4): world-frame correction `E` seen in the camera's frame."""
    return T_cam_from_world_written @ E @ inverse(T_cam_from_world_written)


def angle_deg(T: np.ndarray) -> float:
    """Rotation angle of a (4, 4) transform, degrees."""
    return float(np.degrees(np.linalg.norm(rotation_log(T[:3, :3]))))


def translation_mm(T: np.ndarray) -> float:
    """Translation length of a (4, 4) transform, mm."""
    return float(np.linalg.norm(T[:3, 3]))


def zero_mean_gauge(E: Mapping[int, np.ndarray], pivot: np.ndarray) -> np.ndarray:
    """The world motion G (4, 4) after which `E_c @ inverse(G)` have zero mean twist about
    `pivot` (first order: G = Exp(mean twist))."""
    if not E:
        return np.eye(4)
    mean = np.mean([log_about(T, pivot) for T in E.values()], axis=0)
    return exp_about(mean, pivot)


def correction_errors(
    T_true: Mapping[int, np.ndarray],
    T_corrected: Mapping[int, np.ndarray],
    pivot: np.ndarray,
) -> dict[int, tuple[float, float]]:
    """Per camera (rotation error deg, translation error mm) of corrected extrinsics against
    the true ones, camera frame, after removing the best common world motion (the gauge the
    instruments cannot observe).

    Args:
        T_true, T_corrected: cam_id -> (4, 4) `T_cam_from_world`, mm (same cam_ids).
        pivot: (3,) world point the gauge twists are taken about (e.g. the site), mm.
    """
    if set(T_true) != set(T_corrected):
        raise ValueError(
            f"T_true and T_corrected must name the same cameras, got {sorted(T_true)} and "
            f"{sorted(T_corrected)}"
        )
    # T_corrected = T_true @ H for one common world motion H when the calibration is right
    H = {c: inverse(T_true[c]) @ T_corrected[c] for c in T_true}
    H_mean = zero_mean_gauge(H, pivot)
    out = {}
    for c in sorted(T_true):
        err = T_corrected[c] @ inverse(H_mean) @ inverse(T_true[c])  # identity when right
        out[c] = (angle_deg(err), translation_mm(err))
    return out
