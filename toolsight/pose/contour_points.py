"""Contour samples of binary masks for contour refinement (docs/architecture.md step 6).

Both the observed masklet and the rendered silhouette go through the same extraction, so their
conventions match exactly: the boundary pixels of the mask (`cv2.findContours`, all outer and
hole boundaries, `CHAIN_APPROX_NONE`), an outward unit normal from the gradient of the
Gaussian-blurred mask, and a sub-pixel position where the blurred mask crosses 0.5 along that
normal (one linearised step). At equal masks the samples are identical; near equal masks the
sub-pixel shift turns the 1-px staircase of a binary boundary into a nearly continuous curve.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Blurred-mask gradients below this (per pixel) have no reliable direction (1-px wide spurs).
_MIN_GRADIENT = 0.05


@dataclass(frozen=True)
class ContourSamples:
    """Boundary samples of one mask, in the mask's pixel grid.

    Attributes:
        pix: (N, 2) int64 boundary pixel (x, y) inside the mask.
        uv: (N, 2) float64 sub-pixel contour position (x, y), pixels.
        normal: (N, 2) float64 unit outward normal (towards the background).
    """

    pix: np.ndarray
    uv: np.ndarray
    normal: np.ndarray

    def __len__(self) -> int:
        return int(self.pix.shape[0])

    def take(self, idx: np.ndarray) -> ContourSamples:
        """The samples at integer or boolean index `idx`."""
        return ContourSamples(self.pix[idx], self.uv[idx], self.normal[idx])


def empty_samples() -> ContourSamples:
    """No samples."""
    return ContourSamples(
        np.zeros((0, 2), np.int64), np.zeros((0, 2), np.float64), np.zeros((0, 2), np.float64)
    )


def even_subsample(n: int, n_max: int) -> np.ndarray:
    """Indices (min(n, n_max),) int64 spread evenly over range(n) (contour order is kept)."""
    if n <= n_max:
        return np.arange(n, dtype=np.int64)
    return np.floor(np.arange(n_max) * (n / n_max)).astype(np.int64)


def mask_contour_samples(
    mask: np.ndarray,
    sigma_px: float,
    *,
    offset: tuple[int, int] = (0, 0),
    exclude_border: tuple[int, int] | None = None,
) -> ContourSamples:
    """Boundary samples of a binary mask.

    Args:
        mask: (H, W) bool.
        sigma_px: std of the Gaussian blur used for normals and the sub-pixel step, pixels.
        offset: (x0, y0) added to every output coordinate (the position of `mask` in a larger
            image).
        exclude_border: (width, height) of the full image: drop boundary pixels on its border
            (there the mask is cut by the image, not by the object's outline). None keeps all.

    Returns:
        Samples in contour order (outer and hole boundaries concatenated).
    """
    m = np.ascontiguousarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {m.shape}")
    x0, y0, bw, bh = cv2.boundingRect(m.view(np.uint8))
    if bw == 0 or bh == 0:
        return empty_samples()
    pad = int(np.ceil(3.0 * sigma_px)) + 2
    x1, y1 = x0 + bw, y0 + bh
    sub = np.zeros((y1 - y0 + 2 * pad, x1 - x0 + 2 * pad), np.uint8)
    sub[pad:-pad, pad:-pad] = m[y0:y1, x0:x1]
    contours, _ = cv2.findContours(sub, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return empty_samples()
    pts = np.concatenate([c.reshape(-1, 2) for c in contours], axis=0).astype(np.int64)
    blur = cv2.GaussianBlur(
        sub.astype(np.float32), (0, 0), sigmaX=sigma_px, borderType=cv2.BORDER_CONSTANT
    )
    px, py = pts[:, 0], pts[:, 1]
    gx = 0.5 * (blur[py, px + 1] - blur[py, px - 1])
    gy = 0.5 * (blur[py + 1, px] - blur[py - 1, px])
    gnorm = np.hypot(gx, gy)
    keep = gnorm > _MIN_GRADIENT
    pts, gx, gy, gnorm = pts[keep], gx[keep], gy[keep], gnorm[keep]
    normal = -np.stack([gx, gy], axis=1) / gnorm[:, None]
    # linearised distance from the pixel centre to the 0.5 level of the blurred mask, along n
    step = np.clip((blur[pts[:, 1], pts[:, 0]] - 0.5) / gnorm, -0.5, 1.5)
    pix = pts + np.array([x0 - pad + offset[0], y0 - pad + offset[1]], dtype=np.int64)
    uv = pix.astype(np.float64) + step[:, None] * normal
    samples = ContourSamples(pix, uv, normal.astype(np.float64))
    if exclude_border is not None:
        w, h = exclude_border
        inside = (pix[:, 0] > 0) & (pix[:, 0] < w - 1) & (pix[:, 1] > 0) & (pix[:, 1] < h - 1)
        samples = samples.take(inside)
    return samples


def projected_normal_direction(X_cam: np.ndarray, N_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Image direction of 3D surface normals: d/de pi(X + e N) at e = 0, unnormalised.

    Args:
        X_cam: (N, 3) camera-frame points, mm (z > 0).
        N_cam: (N, 3) camera-frame unit normals.
        K: (3, 3) pinhole intrinsics (ideal pixels).

    Returns:
        (N, 2) float64 pixel-space direction; for a point on an object's limb it points out of
        the object's silhouette.
    """
    x, y, z = X_cam[:, 0], X_cam[:, 1], X_cam[:, 2]
    nx, ny, nz = N_cam[:, 0], N_cam[:, 1], N_cam[:, 2]
    dxn = (nx * z - x * nz) / (z * z)
    dyn = (ny * z - y * nz) / (z * z)
    du = K[0, 0] * dxn + K[0, 1] * dyn
    dv = K[1, 1] * dyn
    return np.stack([du, dv], axis=1)
