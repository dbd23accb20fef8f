"""MVPSP-like static camera rig for the synthetic benchmark.

World frame: the table (drape) surface is the plane z = 0, z points up, the surgical site is
around the origin; the surgeon stands on the -y side. Five cameras look at the site from
0.8-1.5 m: 0 left (-x), 1 opposite-left and 2 opposite-right (the +y side, across the table from
the surgeon: the 2-camera subset {1, 2}), 3 right (+x), 4 ceiling (nearly top-down).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at


@dataclass(frozen=True)
class RigCameraSpec:
    """Nominal placement of one rig camera.

    Attributes:
        azimuth_deg: direction of the camera from the site, degrees from +x towards +y.
        elevation_deg: angle of the camera above the table plane seen from the site, degrees.
        distance_mm: distance from the look-at point, mm.
        focal_px: focal length at 640 px image width (scaled with the image width).
        principal_offset_px: (dx, dy) offset of the principal point from the image centre at
            640 px width, pixels.
    """

    azimuth_deg: float
    elevation_deg: float
    distance_mm: float
    focal_px: float
    principal_offset_px: tuple[float, float] = (0.0, 0.0)


#: The five MVPSP-like cameras (index = camera id).
MVPSP_RIG: tuple[RigCameraSpec, ...] = (
    RigCameraSpec(198.0, 42.0, 960.0, 612.0, (3.0, -2.0)),  # 0 left (surgeon's side, -x)
    RigCameraSpec(118.0, 46.0, 1180.0, 640.0, (-2.5, 1.5)),  # 1 opposite-left
    RigCameraSpec(62.0, 45.0, 1150.0, 636.0, (1.5, 2.5)),  # 2 opposite-right
    RigCameraSpec(-18.0, 40.0, 1000.0, 618.0, (-3.0, -1.0)),  # 3 right (+x)
    RigCameraSpec(96.0, 76.0, 1100.0, 628.0, (0.5, -3.0)),  # 4 ceiling, nearly top-down
)


@dataclass(frozen=True)
class RigPerturbation:
    """Per-recording jitter of the rig (uniform in +-value).

    Attributes:
        position_mm: camera centre offset per axis, mm.
        target_mm: look-at point offset per axis, mm (per camera).
        site_mm: shift of the common look-at point (x, y), mm.
        angle_deg: azimuth / elevation jitter, degrees.
        roll_deg: camera roll about its optical axis, degrees.
        focal_frac: relative focal length jitter.
        principal_px: principal point jitter at 640 px width, pixels.
    """

    position_mm: float = 30.0
    target_mm: float = 30.0
    site_mm: float = 20.0
    angle_deg: float = 3.0
    roll_deg: float = 2.0
    focal_frac: float = 0.01
    principal_px: float = 2.0


def _rng_dist(rng: np.random.Generator, distortion: float) -> np.ndarray:
    """Small OpenCV (k1, k2, p1, p2, k3) distortion scaled by `distortion` (0 = none)."""
    if distortion <= 0.0:
        return np.zeros(0)
    k1 = distortion * rng.uniform(-1.0, 0.2)
    k2 = distortion * rng.uniform(-0.3, 0.3)
    p = distortion * rng.uniform(-0.01, 0.01, size=2)
    return np.array([k1, k2, p[0], p[1], 0.0])


def make_rig_camera(
    cam_id: int,
    width: int,
    height: int,
    rng: np.random.Generator | None,
    *,
    site_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    perturbation: RigPerturbation | None = None,
    distortion: float = 0.0,
    rig: tuple[RigCameraSpec, ...] = MVPSP_RIG,
) -> Camera:
    """One camera of the rig: nominal placement jittered by `rng` (None = nominal).

    Args:
        cam_id: index into `rig`.
        width, height: image size, pixels (focal lengths scale with width / 640).
        rng: draws the per-recording jitter of this camera; None gives the nominal camera.
        site_mm: (3,) common look-at point of the recording (already jittered), mm, world.
        perturbation: jitter ranges; None = `RigPerturbation()`.
        distortion: 0 = no distortion, ~1 = a small but visible barrel distortion
            (k1 ~ -0.1 ... 0.02).
        rig: the nominal camera specs.

    Returns:
        Camera with K, size, `T_cam_from_world` (mm) and `dist`.
    """
    if not 0 <= cam_id < len(rig):
        raise ValueError(f"cam_id must be in [0, {len(rig)}), got {cam_id}")
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    spec = rig[cam_id]
    p = perturbation or RigPerturbation()
    az, el, dist_mm = spec.azimuth_deg, spec.elevation_deg, spec.distance_mm
    d_pos = np.zeros(3)
    d_tgt = np.zeros(3)
    roll = 0.0
    focal = spec.focal_px
    pp = np.asarray(spec.principal_offset_px, dtype=np.float64)
    if rng is not None:
        az += rng.uniform(-p.angle_deg, p.angle_deg)
        el += rng.uniform(-p.angle_deg, p.angle_deg)
        d_pos = rng.uniform(-p.position_mm, p.position_mm, size=3)
        d_tgt = rng.uniform(-p.target_mm, p.target_mm, size=3) * np.array([1.0, 1.0, 0.3])
        roll = rng.uniform(-p.roll_deg, p.roll_deg)
        focal *= 1.0 + rng.uniform(-p.focal_frac, p.focal_frac)
        pp = pp + rng.uniform(-p.principal_px, p.principal_px, size=2)
    a, e = np.radians(az), np.radians(el)
    site = np.asarray(site_mm, dtype=np.float64)
    target = site + d_tgt
    direction = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    eye = target + dist_mm * direction + d_pos
    T_world_from_cam = look_at(eye, target, np.array([0.0, 0.0, 1.0]))
    if roll != 0.0:
        c, s = np.cos(np.radians(roll)), np.sin(np.radians(roll))
        R_roll = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        T_world_from_cam[:3, :3] = T_world_from_cam[:3, :3] @ R_roll
    scale = width / 640.0
    fx = focal * scale
    fy = fx * (1.0 + (rng.uniform(-0.002, 0.002) if rng is not None else 0.0))
    K = np.array(
        [
            [fx, 0.0, (width - 1) / 2.0 + pp[0] * scale],
            [0.0, fy, (height - 1) / 2.0 + pp[1] * scale],
            [0.0, 0.0, 1.0],
        ]
    )
    dist = _rng_dist(rng, distortion) if rng is not None else np.zeros(0)
    return Camera(K, width, height, inverse(T_world_from_cam), dist)


def camera_elevation_deg(camera: Camera, site_mm: np.ndarray | None = None) -> float:
    """Elevation of the camera centre above the z = 0 plane seen from `site_mm` (default
    origin), degrees."""
    site = np.zeros(3) if site_mm is None else np.asarray(site_mm, dtype=np.float64)
    d = camera.center_world - site
    return float(np.degrees(np.arctan2(d[2], np.linalg.norm(d[:2]))))
