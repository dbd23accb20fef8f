"""Pinhole camera with OpenCV distortion, in mm, OpenCV axes (x right, y down, z forward)."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from toolsight.geometry.se3 import inverse, transform_points


def _as_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


@dataclass(frozen=True)
class Camera:
    """A calibrated view.

    Attributes:
        K: (3, 3) intrinsics in pixels; pixel (u, v) has its centre at integer coordinates.
        width, height: image size in pixels.
        T_cam_from_world: (4, 4) extrinsics, mm.
        dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]) or empty.
    """

    K: np.ndarray
    width: int
    height: int
    T_cam_from_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", _as_K(self.K))
        T = np.asarray(self.T_cam_from_world, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_cam_from_world must have shape (4, 4), got {T.shape}")
        object.__setattr__(self, "T_cam_from_world", T)
        d = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if d.size not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"dist must have 0, 4, 5, 8, 12 or 14 coefficients, got {d.size}")
        object.__setattr__(self, "dist", d)
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def has_distortion(self) -> bool:
        return bool(self.dist.size) and bool(np.any(self.dist != 0))

    @property
    def T_world_from_cam(self) -> np.ndarray:
        return inverse(self.T_cam_from_world)

    @property
    def center_world(self) -> np.ndarray:
        """Camera centre in the world frame, (3,) mm."""
        return self.T_world_from_cam[:3, 3]

    def project_cam(self, X_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) mm -> distorted pixels (N, 2). Points need z > 0."""
        X = np.asarray(X_cam, dtype=np.float64).reshape(-1, 3)
        if not self.has_distortion:
            z = X[:, 2:3]
            uv1 = (X / z) @ self.K.T
            return uv1[:, :2]
        uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def project(self, X_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) mm -> (pixels (N, 2), camera depth z (N,) mm)."""
        X_cam = transform_points(self.T_cam_from_world, X_world)
        return self.project_cam(X_cam), X_cam[:, 2]

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> ideal (undistorted) pixels (N, 2) under the same K."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            return uv.copy()
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
        pts = uv.reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
            out = cv2.undistortPointsIter(pts, self.K, self.dist, None, self.K, criteria)
        else:  # OpenCV 5 folded the iterative variant into undistortPoints
            out = cv2.undistortPoints(pts, self.K, self.dist, R=None, P=self.K, criteria=criteria)
        return out.reshape(-1, 2)

    def undistort_image(
        self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR
    ) -> np.ndarray:
        """Resample an image of this camera to the ideal pinhole image with the same K."""
        if not self.has_distortion:
            return image.copy()
        map1, map2 = cv2.initUndistortRectifyMap(
            self.K, self.dist, None, self.K, (self.width, self.height), cv2.CV_32FC1
        )
        return cv2.remap(image, map1, map2, interpolation)

    def undistorted(self) -> Camera:
        """The same camera without distortion (for images passed through `undistort_image`)."""
        return Camera(self.K, self.width, self.height, self.T_cam_from_world)

    def backproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) and depth z (N,) mm -> camera-frame points (N, 3) mm."""
        uv_u = self.undistort_points(uv)
        z = np.asarray(depth, dtype=np.float64).reshape(-1, 1)
        ones = np.ones((uv_u.shape[0], 1))
        rays = np.hstack([uv_u, ones]) @ np.linalg.inv(self.K).T
        return rays * z

    def rays_world(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) -> ray origins (N, 3) mm and unit directions (N, 3), world frame."""
        d_cam = self.backproject(uv, np.ones(len(np.asarray(uv).reshape(-1, 2))))
        R_world_from_cam = self.T_cam_from_world[:3, :3].T
        d = d_cam @ R_world_from_cam.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.center_world, d.shape).copy(), d

    def crop(self, left: float, top: float, width: int, height: int, scale: float = 1.0) -> Camera:
        """Camera of the window [left, left+width/scale) x [top, top+height/scale), resized by
        `scale`, as an image of width x height pixels (distortion is dropped: use ideal pixels)."""
        S = np.array([[scale, 0.0, 0.0], [0.0, scale, 0.0], [0.0, 0.0, 1.0]])
        Tr = np.array([[1.0, 0.0, -left], [0.0, 1.0, -top], [0.0, 0.0, 1.0]])
        # pixel centres at integers: a crop pixel centre i maps to left + (i + 0.5)/scale - 0.5
        K = S @ Tr @ self.K
        K[0, 2] += 0.5 * scale - 0.5
        K[1, 2] += 0.5 * scale - 0.5
        return Camera(K, width, height, self.T_cam_from_world)
