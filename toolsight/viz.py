"""Overlays: what was detected and where each instrument is believed to be, per view.

Everything is drawn on the ideal (undistorted) image of the view, where the renderer's pinhole
model holds: `View.rgb` and the masklets are resampled with `Camera.undistort_image`, contour
points are already in ideal pixels (`toolsight.pose.contour_diagnostics`).

Layers, bottom to top (RGB colours below):
- masklet: tinted with the instance colour (`PALETTE`), its box in the instance colour and a
  label "name score status" above it;
- coarse pose (optional): the rendered silhouette outline in `COARSE_COLOUR`, 1 px;
- contour points of the refinement at the final pose: used points `USED_COLOUR` (1 px dots),
  points dropped by the occlusion filter `DROPPED_COLOUR` (x marks), matches beyond the shrunk
  gate `OUTLIER_COLOUR` (dots);
- final pose: the rendered silhouette outline in the instance colour (1 px) and the object axes
  (x red, y green, z blue, `axis_mm` long);
- a legend in the lower left corner.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from toolsight.data.frameset import FrameSet, View
from toolsight.geometry.camera import Camera
from toolsight.render.base import Renderer, RenderItem

if TYPE_CHECKING:
    from toolsight.detection.types import Instance3D
    from toolsight.instruments.model_info import ModelInfo
    from toolsight.pose.contour_config import ContourRefineConfig
    from toolsight.pose.contour_diagnostics import ContourViewDiagnostics
    from toolsight.pose.types import PoseResult

#: Distinct RGB colours for instances.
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
#: Outline of the coarse pose.
COARSE_COLOUR = (190, 190, 190)
#: Observed contour points the refinement uses / the occlusion filter drops / beyond the gate.
USED_COLOUR = (255, 255, 255)
DROPPED_COLOUR = (255, 0, 0)
OUTLIER_COLOUR = (255, 170, 0)
#: Object axes x, y, z.
AXIS_COLOURS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))


@dataclass
class OverlayInstance:
    """One instance as drawn in one view.

    Attributes:
        label: text drawn at the box (e.g. "scalpel 0.97 ok").
        colour: RGB instance colour.
        mesh_key: the instance's mesh in the renderer (None: no pose drawn).
        T_cam_from_obj: (4, 4) mm final pose in this camera, or None.
        T_cam_from_obj_coarse: (4, 4) mm coarse pose in this camera, or None.
        mask: (H, W) bool masklet on the view's (distorted) image grid, or None.
        contour: contour-refinement diagnostics of this view (ideal pixels), or None.
    """

    label: str
    colour: tuple[int, int, int]
    mesh_key: str | None = None
    T_cam_from_obj: np.ndarray | None = None
    T_cam_from_obj_coarse: np.ndarray | None = None
    mask: np.ndarray | None = None
    contour: ContourViewDiagnostics | None = None


def _drawable(T: np.ndarray | None) -> bool:
    return T is not None and bool(np.all(np.isfinite(T))) and float(T[2, 3]) > 0


def _outline(renderer: Renderer, cam: Camera, key: str, T: np.ndarray) -> tuple[list, np.ndarray]:
    """External contours (OpenCV point lists) and the (H, W) bool mask of the render at T."""
    r = renderer.render([RenderItem(key, T, 1)], cam, rgb=False)
    contours, _ = cv2.findContours(
        r.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
    )
    return list(contours), np.asarray(r.mask, dtype=bool)


def _text(
    img: np.ndarray, text: str, org: tuple[int, int], colour: tuple[int, int, int], scale: float
) -> None:
    """`text` with its baseline at `org`, on a dark box (readable on any background)."""
    if not text:
        return
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = org
    dark = img[max(y - h - 2, 0) : y + base, max(x - 1, 0) : x + w + 1]
    dark[:] = (0.35 * dark).astype(np.uint8)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _points(img: np.ndarray, uv: np.ndarray, colour: tuple[int, int, int], cross: bool) -> None:
    h, w = img.shape[:2]
    pix = np.rint(np.asarray(uv, dtype=np.float64).reshape(-1, 2)).astype(np.int64)
    pix = pix[(pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)]
    if not cross:
        img[pix[:, 1], pix[:, 0]] = colour
        return
    for x, y in pix:
        cv2.line(img, (int(x) - 2, int(y) - 2), (int(x) + 2, int(y) + 2), colour, 1)
        cv2.line(img, (int(x) - 2, int(y) + 2), (int(x) + 2, int(y) - 2), colour, 1)


def _font_scale(img: np.ndarray) -> float:
    """Label font scale: 0.4 at 640 x 480, smaller for small images."""
    return float(np.clip(min(img.shape[:2]) / 1200.0, 0.28, 0.6))


def _legend(img: np.ndarray, entries: Sequence[tuple[str, tuple[int, int, int]]]) -> None:
    h = img.shape[0]
    scale = _font_scale(img)
    step = int(round(30 * scale)) + 2
    for k, (name, colour) in enumerate(reversed(entries)):
        y = h - 6 - step * k
        s = step - 5
        cv2.rectangle(img, (5, y - s), (5 + s, y), colour, -1)
        _text(img, name, (9 + s, y), (255, 255, 255), scale)


def draw_view_overlay(
    view: View,
    renderer: Renderer,
    instances: Sequence[OverlayInstance],
    *,
    axis_mm: float = 30.0,
    masks: bool = True,
    boxes: bool = True,
    coarse: bool = True,
    contour_points: bool = True,
    legend: bool = True,
) -> np.ndarray:
    """Draw `instances` on the ideal image of `view` (layers: module docstring).

    Args:
        view: the view (its camera may be distorted).
        renderer: renderer with every `mesh_key` registered.
        instances: what to draw; each layer is skipped where its data is None.
        axis_mm: length of the drawn object axes, mm (0: no axes).
        masks, boxes, coarse, contour_points, legend: switch layers off.
    Returns:
        (H, W, 3) uint8 RGB.
    """
    cam = view.camera
    out = cam.undistort_image(view.rgb)
    ideal = cam.undistorted()
    labels: list[tuple[str, tuple[int, int], tuple[int, int, int]]] = []
    out = _draw_masklets(out, cam, instances, masks, boxes, labels)
    finals = _render_poses(out, renderer, ideal, instances, coarse, labels)
    if contour_points:
        for ins in instances:
            if ins.contour is None:
                continue
            _points(out, ins.contour.used_uv, USED_COLOUR, cross=False)
            _points(out, ins.contour.outlier_uv, OUTLIER_COLOUR, cross=False)
            _points(out, ins.contour.dropped_uv, DROPPED_COLOUR, cross=True)
    for ins, cs in finals:
        assert ins.T_cam_from_obj is not None
        cv2.drawContours(out, cs, -1, ins.colour, 1)
        _axes(out, ideal, ins.T_cam_from_obj, axis_mm)
    for text, org, colour in labels:
        _text(out, text, org, colour, _font_scale(out))
    if legend:
        entries: list[tuple[str, tuple[int, int, int]]] = []
        if any(ins.contour is not None for ins in instances) and contour_points:
            entries += [
                ("contour used", USED_COLOUR),
                ("dropped (occlusion)", DROPPED_COLOUR),
                ("beyond gate", OUTLIER_COLOUR),
            ]
        if coarse and any(_drawable(ins.T_cam_from_obj_coarse) for ins in instances):
            entries.append(("coarse pose", COARSE_COLOUR))
        if entries:
            _legend(out, entries)
    return out


def _draw_masklets(
    out: np.ndarray,
    cam: Camera,
    instances: Sequence[OverlayInstance],
    masks: bool,
    boxes: bool,
    labels: list[tuple[str, tuple[int, int], tuple[int, int, int]]],
) -> np.ndarray:
    """Tint (`masks`) and box (`boxes`) every masklet, undistorted, on `out`; queue its label
    above its box. Returns the image drawn on (a new array when tinted)."""
    for ins in instances:
        if ins.mask is None:
            continue
        m = np.asarray(ins.mask, dtype=bool)
        if m.shape != (cam.height, cam.width):
            raise ValueError(
                f"instance {ins.label!r}: mask must have shape {(cam.height, cam.width)}, "
                f"got {m.shape}"
            )
        if cam.has_distortion:
            m = cam.undistort_image(m.astype(np.uint8), cv2.INTER_NEAREST).astype(bool)
        if not m.any():
            continue
        if masks:
            tint = out.copy()
            tint[m] = (0.55 * tint[m] + 0.45 * np.array(ins.colour)).astype(np.uint8)
            out = tint
        ys, xs = np.nonzero(m)
        x0, y0, x1, y1 = int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())
        if boxes:
            cv2.rectangle(out, (x0, y0), (x1, y1), ins.colour, 1)
        labels.append((ins.label, (x0, max(y0 - 4, 10)), ins.colour))
    return out


def _render_poses(
    out: np.ndarray,
    renderer: Renderer,
    ideal: Camera,
    instances: Sequence[OverlayInstance],
    coarse: bool,
    labels: list[tuple[str, tuple[int, int], tuple[int, int, int]]],
) -> list[tuple[OverlayInstance, list]]:
    """Draw the coarse poses' outlines (`coarse`); render the final poses: (instance, its
    outline) to draw later, above the contour points. An instance without a masklet has its
    label queued at its rendered pose."""
    finals: list[tuple[OverlayInstance, list]] = []
    for ins in instances:
        if ins.mesh_key is None:
            continue
        if coarse and _drawable(ins.T_cam_from_obj_coarse):
            assert ins.T_cam_from_obj_coarse is not None
            cs, _ = _outline(renderer, ideal, ins.mesh_key, ins.T_cam_from_obj_coarse)
            cv2.drawContours(out, cs, -1, COARSE_COLOUR, 1)
        if _drawable(ins.T_cam_from_obj):
            assert ins.T_cam_from_obj is not None
            cs, rmask = _outline(renderer, ideal, ins.mesh_key, ins.T_cam_from_obj)
            finals.append((ins, cs))
            if ins.mask is None and rmask.any():  # no masklet: label at the rendered pose
                ys, xs = np.nonzero(rmask)
                labels.append((ins.label, (int(xs.min()), max(int(ys.min()) - 4, 10)), ins.colour))
    return finals


def _axes(out: np.ndarray, ideal: Camera, T: np.ndarray, axis_mm: float) -> None:
    """The object axes of pose T (x, y, z in `AXIS_COLOURS`), `axis_mm` long, when in front."""
    axes = np.array([[0, 0, 0], [axis_mm, 0, 0], [0, axis_mm, 0], [0, 0, axis_mm]], float)
    X = axes @ T[:3, :3].T + T[:3, 3]
    if axis_mm > 0 and np.all(X[:, 2] > 1.0):
        uv = ideal.project_cam(X)
        if np.all(np.abs(uv) < 1e5):
            o = (int(round(uv[0, 0])), int(round(uv[0, 1])))
            for k, c in enumerate(AXIS_COLOURS):
                tip = (int(round(uv[k + 1, 0])), int(round(uv[k + 1, 1])))
                cv2.line(out, o, tip, c, 2, cv2.LINE_AA)


def draw_pose_overlay(
    view: View,
    renderer: Renderer,
    poses: Sequence[tuple[str, np.ndarray, str]],
    axis_mm: float = 30.0,
) -> np.ndarray:
    """Draw poses on the ideal image of `view` (final outline, axes, label; no masklets).

    Args:
        poses: (mesh_key, T_cam_from_obj (4, 4) mm, label) per instance.
    Returns:
        (H, W, 3) uint8 RGB.
    """
    items = [
        OverlayInstance(label, PALETTE[i % len(PALETTE)], key, T)
        for i, (key, T, label) in enumerate(poses)
    ]
    return draw_view_overlay(view, renderer, items, axis_mm=axis_mm, legend=False)


def sample_overlays(
    frameset: FrameSet,
    renderer: Renderer,
    poses: Sequence[PoseResult],
    instances: Sequence[Instance3D],
    mesh_keys: Mapping[int, str],
    model_infos: Mapping[int, ModelInfo] | None = None,
    names: Mapping[int, str] | None = None,
    contour_config: ContourRefineConfig | None = None,
    *,
    coarse: bool = True,
    min_mask_px: int = 20,
    axis_mm: float = 30.0,
) -> dict[int, np.ndarray]:
    """Overlays of every view of one frame set.

    Args:
        frameset: the frame set the poses were estimated on.
        renderer: renderer with the instruments' meshes under `mesh_keys`.
        poses: pose results; poses[i] belongs to instances[i] (as `predict_dataset`'s
            `on_sample` gives them); instances beyond `poses` are drawn as detections only.
        instances: 3D instances (masklets per view, class `obj_id`, `score`).
        mesh_keys: obj_id -> mesh key in `renderer`.
        model_infos: obj_id -> `ModelInfo`; with it the contour points used / dropped by the
            refinement are recomputed at each final pose (`contour_diagnostics`), without it
            they are not drawn.
        names: obj_id -> display name (default "obj <id>").
        contour_config: the refinement settings the poses were made with (default settings).
        coarse: also draw the coarse pose's outline where the pose result has it.
        min_mask_px: masklets smaller than this were not used by the pose stage (as
            `PipelineConfig.min_mask_px`).
    Returns:
        cam_id -> (H, W, 3) uint8 RGB overlay.
    """
    from toolsight.pose.types import PoseStatus

    names = names or {}
    per_view: dict[int, list[OverlayInstance]] = {v.cam_id: [] for v in frameset.views}
    cams = {v.cam_id: v.camera for v in frameset.views}
    for i, inst in enumerate(instances):
        colour = PALETTE[i % len(PALETTE)]
        name = names.get(inst.obj_id, f"obj {inst.obj_id}")
        pose = poses[i] if i < len(poses) else None
        has_pose = (
            pose is not None
            and pose.status != PoseStatus.REJECTED
            and bool(np.all(np.isfinite(pose.T_world_from_obj)))
        )
        diag: dict[int, ContourViewDiagnostics] = {}
        if pose is not None and has_pose and model_infos is not None:
            diag = _contour_points_of(
                renderer, inst, pose, cams, mesh_keys, model_infos, min_mask_px, contour_config
            )
        for cam_id, cam in cams.items():
            m = inst.masklets.get(cam_id)
            score = inst.score if m is None else m.class_scores.get(inst.obj_id, inst.score)
            status = f" {pose.status.value}" if pose is not None else ""
            T_final = T_coarse = None
            if pose is not None and has_pose:
                T_final = cam.T_cam_from_world @ pose.T_world_from_obj
                if coarse and pose.T_world_from_obj_coarse is not None:
                    T_coarse = cam.T_cam_from_world @ pose.T_world_from_obj_coarse
            if m is None and T_final is None:
                continue
            per_view[cam_id].append(
                OverlayInstance(
                    label=f"{name} {float(score):.2f}{status}",
                    colour=colour,
                    mesh_key=mesh_keys.get(inst.obj_id) if T_final is not None else None,
                    T_cam_from_obj=T_final,
                    T_cam_from_obj_coarse=T_coarse,
                    mask=None if m is None else m.mask,
                    contour=diag.get(cam_id),
                )
            )
    return {
        v.cam_id: draw_view_overlay(v, renderer, per_view[v.cam_id], axis_mm=axis_mm, coarse=coarse)
        for v in frameset.views
    }


def _contour_points_of(
    renderer: Renderer,
    inst: Instance3D,
    pose: PoseResult,
    cams: Mapping[int, Camera],
    mesh_keys: Mapping[int, str],
    model_infos: Mapping[int, ModelInfo],
    min_mask_px: int,
    contour_config: ContourRefineConfig | None,
) -> dict[int, ContourViewDiagnostics]:
    """cam_id -> the refinement's contour points at the final pose, recomputed from the
    instance's masklets of at least `min_mask_px` pixels (none without its model info, mesh
    key or such masklets)."""
    from toolsight.pose.contour_diagnostics import contour_diagnostics
    from toolsight.pose.types import PoseView

    info = model_infos.get(inst.obj_id)
    views = [
        PoseView(c, cams[c], m.mask)
        for c, m in sorted(inst.masklets.items())
        if c in cams and int(np.count_nonzero(m.mask)) >= min_mask_px
    ]
    key = mesh_keys.get(inst.obj_id)
    if info is not None and views and key is not None:
        return contour_diagnostics(
            renderer, key, info, views, pose.T_world_from_obj, contour_config
        )
    return {}


def draw_calibration_warning(overlay: np.ndarray, residual_px: float, others_px: float) -> None:
    """Mark a view whose camera the calibration check flags (`toolsight.calibration.check`):
    a red frame and its residual against the fused poses next to the other cameras'."""
    h, w = overlay.shape[:2]
    cv2.rectangle(overlay, (1, 1), (w - 2, h - 2), (255, 40, 40), 3)
    text = f"calibration? {residual_px:.1f} px vs {others_px:.1f} px (others)"
    _text(overlay, text, (8, h - 10), (255, 40, 40), 0.5)


def write_sample_overlays(
    out_dir: str | Path, stem: str, overlays: Mapping[int, np.ndarray], cols: int = 3
) -> list[Path]:
    """Write one sample's overlays: `{stem}.png` (mosaic of the views in cam_id order, `cols`
    per row) and `{stem}_cam{cam_id}.png` per view. Returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    ids = sorted(overlays)
    mosaic = out / f"{stem}.png"
    _write_png(mosaic, tile_images([overlays[c] for c in ids], cols=cols))
    paths.append(mosaic)
    for c in ids:
        p = out / f"{stem}_cam{c}.png"
        _write_png(p, overlays[c])
        paths.append(p)
    return paths


def _write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


def encode_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG file bytes (e.g. for an HTTP response)."""
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {a.dtype} {a.shape}")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(a, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("rgb: PNG encoding failed")
    return bytes(buf.tobytes())


def tile_images(images: Sequence[np.ndarray], cols: int = 3) -> np.ndarray:
    """(H_i, W_i, 3) uint8 images -> one mosaic (rows of `cols` cells of the largest size, each
    image at its cell's top left), black padding."""
    if not images:
        raise ValueError("images: need at least one image")
    if cols < 1:
        raise ValueError(f"cols must be >= 1, got {cols}")
    h = max(im.shape[0] for im in images)
    w = max(im.shape[1] for im in images)
    rows = (len(images) + cols - 1) // cols
    canvas = np.zeros((rows * h, min(cols, len(images)) * w, 3), np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        canvas[r * h : r * h + im.shape[0], c * w : c * w + im.shape[1]] = im
    return canvas
