"""Overlays: estimated poses drawn onto the views (rendered silhouette contour + axes + label)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from toolsight.data.frameset import View
from toolsight.render.base import Renderer, RenderItem

#: Distinct BGR-free RGB colours for instances.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (255, 80, 80),
    (80, 220, 80),
    (90, 140, 255),
    (255, 200, 40),
    (230, 90, 230),
    (60, 220, 220),
    (255, 140, 60),
    (170, 120, 255),
)


def draw_pose_overlay(
    view: View,
    renderer: Renderer,
    poses: Sequence[tuple[str, np.ndarray, str]],
    axis_mm: float = 30.0,
) -> np.ndarray:
    """Draw poses on a copy of `view.rgb`.

    Args:
        poses: (mesh_key, T_cam_from_obj (4, 4) mm, label) per instance.
    Returns:
        (H, W, 3) uint8 RGB with each instance's rendered silhouette outline, its object axes
        (x red, y green, z blue) and its label.
    """
    # poses are drawn on the ideal (undistorted) image, where the renderer's pinhole model holds
    out = view.camera.undistort_image(view.rgb)
    cam = view.camera.undistorted()
    for i, (key, T, label) in enumerate(poses):
        if not np.all(np.isfinite(T)) or T[2, 3] <= 0:
            continue
        colour = PALETTE[i % len(PALETTE)]
        r = renderer.render([RenderItem(key, T, 1)], cam, rgb=False)
        contours, _ = cv2.findContours(
            r.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
        )
        tint = out.copy()
        tint[r.mask] = (0.5 * tint[r.mask] + 0.5 * np.array(colour)).astype(np.uint8)
        out = cv2.addWeighted(tint, 0.6, out, 0.4, 0)
        cv2.drawContours(out, contours, -1, colour, 1, cv2.LINE_AA)
        axes = np.array([[0, 0, 0], [axis_mm, 0, 0], [0, axis_mm, 0], [0, 0, axis_mm]], float)
        X = axes @ T[:3, :3].T + T[:3, 3]
        if np.all(X[:, 2] > 1.0):
            uv = cam.project_cam(X)
            o = tuple(int(round(c)) for c in uv[0])
            for k, c in enumerate(((255, 0, 0), (0, 255, 0), (0, 0, 255))):
                cv2.line(out, o, tuple(int(round(v)) for v in uv[k + 1]), c, 2, cv2.LINE_AA)
        if r.mask.any():
            ys, xs = np.nonzero(r.mask)
            org = (int(xs.min()), max(int(ys.min()) - 4, 10))
            cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return out


def tile_images(images: Sequence[np.ndarray], cols: int = 3) -> np.ndarray:
    """Images of one size -> one mosaic (rows of `cols`), black padding."""
    if not images:
        raise ValueError("images: need at least one image")
    h, w = images[0].shape[:2]
    rows = (len(images) + cols - 1) // cols
    canvas = np.zeros((rows * h, min(cols, len(images)) * w, 3), np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        canvas[r * h : (r + 1) * h, c * w : (c + 1) * w] = im
    return canvas
