"""Per-view data of the contour refinement: observed contours, renders, model contour points."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, transform_points
from toolsight.instruments.model_info import ModelInfo
from toolsight.pose.contour_config import ContourRefineConfig
from toolsight.pose.contour_points import (
    ContourSamples,
    even_subsample,
    mask_contour_samples,
    projected_normal_direction,
)
from toolsight.pose.types import PoseView
from toolsight.render.base import Renderer, RenderItem, RenderOutput


@dataclass
class ObservedView:
    """Pose-independent data of one view.

    Attributes:
        cam_id, camera: the view's id and (possibly distorted) camera.
        K: (3, 3) ideal pinhole intrinsics; T_cam_from_world: (4, 4) mm.
        uv: (O, 2) float64 observed contour points, ideal pixels; normal: (O, 2) outward unit.
        mask: (H, W) bool masklet (image grid); mask_area: its pixel count.
        depth: (H, W) float32 mm (0 = missing) when the depth term is on, else None.
        weight: the view's residual weight (`PoseView.weight`).
    """

    cam_id: int
    camera: Camera
    K: np.ndarray  # ideal pinhole intrinsics
    T_cam_from_world: np.ndarray
    uv: np.ndarray  # (O, 2) ideal pixels
    normal: np.ndarray  # (O, 2)
    mask: np.ndarray  # (H, W) bool, image grid
    mask_area: int
    depth: np.ndarray | None
    weight: float = 1.0


@dataclass
class ModelView:
    """One render of one view: model contour points and (optional) depth pairs.

    Attributes:
        X_obj: (M, 3) float64 model contour points (X_mask), object frame, mm, contour order.
        normal2d: (M, 2) rendered silhouette outward unit normals.
        crop_mask: (h, w) bool rendered mask of the crop; crop_origin: its (left, top), ideal px.
        gate_px: initial match gate, pixels.
        depth_X_obj: (D, 3) rendered interior points, object frame, mm.
        depth_P_cam: (D, 3) observed depth points at the same pixels, camera frame, mm.
        depth_N_obj: (D, 3) rendered unit normals there, object frame.
    """

    X_obj: np.ndarray
    normal2d: np.ndarray
    crop_mask: np.ndarray
    crop_origin: tuple[int, int]
    gate_px: float
    depth_X_obj: np.ndarray
    depth_P_cam: np.ndarray
    depth_N_obj: np.ndarray


def bbox_corners(info: ModelInfo) -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) bounding box corners and (3,) bbox centre of the model, object frame, mm."""
    lo = np.asarray(info.min_xyz, dtype=np.float64)
    size = np.asarray(info.size_xyz, dtype=np.float64)
    grid = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)
    return lo + grid * size, lo + 0.5 * size


def check_views(views: Sequence[PoseView]) -> None:
    """Validate the views' mask / depth shapes and unique cam_ids (ValueError naming them)."""
    if len(views) == 0:
        raise ValueError("views must contain at least one PoseView")
    seen: set[int] = set()
    for v in views:
        cam = v.camera
        m = np.asarray(v.mask)
        if m.shape != (cam.height, cam.width):
            raise ValueError(
                f"views[cam_id={v.cam_id}].mask must have shape {(cam.height, cam.width)}, "
                f"got {m.shape}"
            )
        if v.depth is not None and np.asarray(v.depth).shape != (cam.height, cam.width):
            raise ValueError(
                f"views[cam_id={v.cam_id}].depth must have shape {(cam.height, cam.width)}, "
                f"got {np.asarray(v.depth).shape}"
            )
        if not (np.isfinite(v.weight) and v.weight > 0):
            raise ValueError(f"views[cam_id={v.cam_id}].weight must be > 0, got {v.weight}")
        if v.cam_id in seen:
            raise ValueError(f"views has cam_id {v.cam_id} twice")
        seen.add(v.cam_id)


def prepare_observed(view: PoseView, cfg: ContourRefineConfig) -> ObservedView:
    """Observed contour samples of one view (undistorted, subsampled evenly)."""
    cam = view.camera
    mask = np.asarray(view.mask, dtype=bool)
    s = mask_contour_samples(mask, cfg.blur_sigma_px, exclude_border=(cam.width, cam.height))
    s = s.take(even_subsample(len(s), cfg.max_contour_points))
    outset = cfg.mask_outset_px + (cfg.mask_supersample - 1) / (2.0 * cfg.mask_supersample) * (
        np.abs(s.normal[:, 0]) + np.abs(s.normal[:, 1])
    )
    if np.any(outset != 0):
        s = ContourSamples(s.pix, s.uv - outset[:, None] * s.normal, s.normal)
    # the outward normal is kept as measured: distortion is locally near-conformal
    uv = cam.undistort_points(s.uv) if cam.has_distortion else s.uv
    depth = None
    if view.depth is not None and cfg.depth_weight > 0:
        depth = np.asarray(view.depth, dtype=np.float32)
    return ObservedView(
        cam_id=view.cam_id,
        camera=cam,
        K=cam.K,
        T_cam_from_world=cam.T_cam_from_world,
        uv=uv,
        normal=s.normal,
        mask=mask,
        mask_area=int(mask.sum()),
        depth=depth,
        weight=float(view.weight),
    )


def _distorted_pixels(cam: Camera, X_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) -> (N, 2) int64 nearest pixel (x, y) of the real image."""
    return np.rint(cam.project_cam(X_cam)).astype(np.int64)


def _in_image(cam: Camera, pix: np.ndarray, border: int) -> np.ndarray:
    return (
        (pix[:, 0] >= border)
        & (pix[:, 0] < cam.width - border)
        & (pix[:, 1] >= border)
        & (pix[:, 1] < cam.height - border)
    )


def _crop_window(
    ov: ObservedView, T_co: np.ndarray, corners: np.ndarray, cfg: ContourRefineConfig
) -> tuple[int, int, int, int] | None:
    """(left, top, width, height) of the clipped, margin-padded projected bounding box."""
    C = transform_points(T_co, corners)
    if np.any(C[:, 2] <= 1e-3):
        return None
    uvc = (C / C[:, 2:3]) @ ov.K.T
    m = cfg.crop_margin_px
    left = max(int(np.floor(uvc[:, 0].min())) - m, 0)
    top = max(int(np.floor(uvc[:, 1].min())) - m, 0)
    right = min(int(np.ceil(uvc[:, 0].max())) + m + 1, ov.camera.width)
    bottom = min(int(np.ceil(uvc[:, 1].max())) + m + 1, ov.camera.height)
    if right - left < 3 or bottom - top < 3:
        return None
    return left, top, right - left, bottom - top


def render_all(
    renderer: Renderer,
    mesh_key: str,
    observed: Sequence[ObservedView],
    T_world_from_obj: np.ndarray,
    corners: np.ndarray,
    cfg: ContourRefineConfig,
) -> list[tuple[RenderOutput, int, int] | None]:
    """Render the object in one crop per view; all crops share one (aligned) size so a renderer
    with `render_many` draws them in one pass."""
    wins: list[tuple[int, int, int, int] | None] = []
    T_cos = [ov.T_cam_from_world @ T_world_from_obj for ov in observed]
    for ov, T_co in zip(observed, T_cos, strict=True):
        wins.append(_crop_window(ov, T_co, corners, cfg))
    valid = [i for i, w in enumerate(wins) if w is not None]
    out: list[tuple[RenderOutput, int, int] | None] = [None] * len(observed)
    if not valid:
        return out
    a = cfg.crop_align_px
    W = -(-max(wins[i][2] for i in valid) // a) * a  # type: ignore[index]
    H = -(-max(wins[i][3] for i in valid) // a) * a  # type: ignore[index]
    cams, items = [], []
    for i in valid:
        left, top = wins[i][0], wins[i][1]  # type: ignore[index]
        ov = observed[i]
        cams.append(Camera(ov.K, ov.camera.width, ov.camera.height).crop(left, top, W, H))
        items.append([RenderItem(mesh_key, T_cos[i], 1)])
    outs = renderer.render_many(items, cams, rgb=False, normals=True)
    for i, o in zip(valid, outs, strict=True):
        out[i] = (o, wins[i][0], wins[i][1])  # type: ignore[index]
    return out


def model_view(
    rendered: tuple[RenderOutput, int, int] | None,
    ov: ObservedView,
    T_world_from_obj: np.ndarray,
    diameter: float,
    cfg: ContourRefineConfig,
) -> ModelView | None:
    """Model contour points X_mask of one render: rendered contour samples back-projected with
    the rendered depth, minus image-border points and (with the occlusion filter) points whose
    projected surface normal points into the silhouette where the surface is grazing."""
    if rendered is None:
        return None
    out, left, top = rendered
    cam, K = ov.camera, ov.K
    T_co = ov.T_cam_from_world @ T_world_from_obj
    T_oc = inverse(T_co)
    mask = np.asarray(out.mask, dtype=bool)
    z_c = float(T_co[2, 3]) if T_co[2, 3] > 1e-3 else 1e3
    gate = max(cfg.match_gate_min_px, cfg.match_gate_frac * K[0, 0] * diameter / z_c)
    s = mask_contour_samples(mask, cfg.blur_sigma_px)
    empty3 = np.zeros((0, 3))
    if len(s) == 0 or out.normals is None:
        return ModelView(empty3, np.zeros((0, 2)), mask, (left, top), gate, *(empty3,) * 3)
    px, py = s.pix[:, 0], s.pix[:, 1]
    # read the contour pixels, then widen (not the whole crop)
    z = np.asarray(out.depth)[py, px].astype(np.float64)
    N_c = np.asarray(out.normals)[py, px].astype(np.float64)
    uv_full = s.uv + np.array([left, top], dtype=np.float64)
    X_c = (np.hstack([uv_full, np.ones((len(s), 1))]) @ np.linalg.inv(K).T) * z[:, None]
    keep = (z > 0) & _in_image(cam, _distorted_pixels(cam, X_c), 1)
    if cfg.occlusion_filter:
        d = projected_normal_direction(X_c, N_c, K)
        dn = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        cos = np.einsum("ij,ij->i", d, s.normal) / dn
        ray = X_c / np.maximum(np.linalg.norm(X_c, axis=1, keepdims=True), 1e-12)
        sin = np.linalg.norm(np.cross(N_c, ray), axis=1)
        keep &= ~((cos <= cfg.limb_min_cos) & (sin > cfg.limb_min_sin))
    idx = np.nonzero(keep)[0]
    idx = idx[even_subsample(idx.size, cfg.max_model_points)]
    dX, dP, dN = empty3, empty3, empty3
    if ov.depth is not None:
        dX, dP, dN = _depth_pairs(out, mask, left, top, ov, T_oc, cfg)
    return ModelView(
        transform_points(T_oc, X_c[idx]), s.normal[idx], mask, (left, top), gate, dX, dP, dN
    )


def _depth_pairs(
    out: RenderOutput,
    mask: np.ndarray,
    left: int,
    top: int,
    ov: ObservedView,
    T_oc: np.ndarray,
    cfg: ContourRefineConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rendered interior points (object frame) paired with the observed depth point at the same
    pixel (camera frame) and the rendered normal (object frame), each (D, 3)."""
    empty3 = np.zeros((0, 3))
    if ov.depth is None or out.normals is None:
        return empty3, empty3, empty3
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    ys, xs = np.nonzero(inner)
    if ys.size == 0:
        return empty3, empty3, empty3
    sel = even_subsample(ys.size, 4 * cfg.max_depth_points)
    ys, xs = ys[sel], xs[sel]
    z = np.asarray(out.depth)[ys, xs].astype(np.float64)
    uv = np.stack([xs + left, ys + top], axis=1).astype(np.float64)
    X_c = (np.hstack([uv, np.ones((uv.shape[0], 1))]) @ np.linalg.inv(ov.K).T) * z[:, None]
    pix = _distorted_pixels(ov.camera, X_c)
    ok = _in_image(ov.camera, pix, 0) & (z > 0)
    pix_c = np.where(ok[:, None], pix, 0)
    d_obs = ov.depth[pix_c[:, 1], pix_c[:, 0]].astype(np.float64)
    ok &= ov.mask[pix_c[:, 1], pix_c[:, 0]] & (d_obs > 0)
    idx = np.nonzero(ok)[0]
    idx = idx[even_subsample(idx.size, cfg.max_depth_points)]
    if idx.size == 0:
        return empty3, empty3, empty3
    P_c = ov.camera.backproject(pix[idx].astype(np.float64), d_obs[idx])
    N_c = np.asarray(out.normals)[ys[idx], xs[idx]].astype(np.float64)
    return transform_points(T_oc, X_c[idx]), P_c, N_c @ T_oc[:3, :3].T


def mask_overlap(ov: ObservedView, mv: ModelView) -> tuple[float, float]:
    """(IoU, coverage) of the rendered crop mask R and the observed mask O: |R & O| / |R | O|,
    and the fraction of O within 1 px of R (the observed pixels the render explains; unlike
    the IoU it stays ~1 under occlusion and for masks drawn a little wider than the render).
    Rendered pixels are mapped through the camera's distortion."""
    if ov.mask_area == 0 or not mv.crop_mask.any():
        return 0.0, 0.0
    grown = cv2.dilate(mv.crop_mask.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    if not ov.camera.has_distortion:
        # the same counts in the crop's window of the image (rendered pixels map 1:1)
        left, top = mv.crop_origin
        h, w = mv.crop_mask.shape
        H, W = ov.mask.shape
        x0, y0 = max(left, 0), max(top, 0)
        x1, y1 = min(left + w, W), min(top + h, H)
        if x1 <= x0 or y1 <= y0:
            return 0.0, 0.0
        obs = ov.mask[y0:y1, x0:x1]
        win = np.s_[y0 - top : y1 - top, x0 - left : x1 - left]
        r, g = mv.crop_mask[win], grown[win]
        n_r, inter = int(np.count_nonzero(r)), int(np.count_nonzero(r & obs))
        inter_grown = int(np.count_nonzero(g & obs))
        return inter / max(n_r + ov.mask_area - inter, 1), inter_grown / ov.mask_area
    return _mask_overlap_mapped(ov, mv, grown)


def _mask_overlap_mapped(ov: ObservedView, mv: ModelView, grown: np.ndarray) -> tuple[float, float]:
    """`mask_overlap` with every rendered pixel mapped through the camera (distortion)."""
    counts = []
    for m in (mv.crop_mask, grown):
        ys, xs = np.nonzero(m)
        uv = np.stack([xs + mv.crop_origin[0], ys + mv.crop_origin[1]], 1).astype(np.float64)
        if ov.camera.has_distortion:
            rays = np.hstack([uv, np.ones((uv.shape[0], 1))]) @ np.linalg.inv(ov.K).T
            pix = _distorted_pixels(ov.camera, rays)
        else:
            pix = uv.astype(np.int64)
        pix = pix[_in_image(ov.camera, pix, 0)]
        hit = np.zeros(ov.mask.shape, bool)
        hit[pix[:, 1], pix[:, 0]] = True  # distinct image pixels
        counts.append((int(hit.sum()), int(np.count_nonzero(hit & ov.mask))))
    (n_r, inter), (_, inter_grown) = counts
    return inter / max(n_r + ov.mask_area - inter, 1), inter_grown / ov.mask_area
