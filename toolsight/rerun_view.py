"""A 3D view of multi-view results as one rerun recording (`.rrd`; open it with `rerun FILE.rrd`
or in the rerun web viewer): per frame set (timeline `frame_set`) every camera as a frustum at
its `T_world_from_cam` with its image and the instances' masks, every instrument's mesh at its
final pose (green: ok, red: not ok) and at its coarse pose (grey), and per camera the contour
residual of each instance (px, `residuals/cam<C>/<instrument>`).

Needs the `rerun` extra (`pip install toolsight[rerun]`). Entity paths: `world/cam<C>` (the
camera's pose), `world/cam<C>/image` (pinhole, OpenCV axes), `.../image/rgb`, `.../image/masks`,
`world/instruments/<label>/{final,coarse}`; mm throughout.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

_OK = (60, 200, 90, 255)
_NOT_OK = (220, 70, 60, 255)
_COARSE = (150, 150, 150, 120)


def _rerun() -> Any:
    try:
        import rerun as rr
    except ImportError:
        raise ImportError(
            "the 3D view needs rerun-sdk: pip install 'toolsight[rerun]' (or rerun-sdk)"
        ) from None
    return rr


@dataclass(frozen=True)
class CameraFrame:
    """One camera of a frame set: `K` (3, 3) px, `T_cam_from_world` (4, 4) mm, the RGB image
    (H, W, 3) uint8 and the instance masks (H, W) bool by instance label."""

    cam_id: int
    K: np.ndarray
    T_cam_from_world: np.ndarray
    rgb: np.ndarray
    masks: Mapping[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class PosedInstrument:
    """One posed instance: `label` (unique in its frame set), `obj_id` (its mesh), `status`,
    `T_world_from_obj` and the coarse pose (4, 4) mm (None when unknown), the contour residual
    per camera (px)."""

    label: str
    obj_id: int
    status: str
    T_world_from_obj: np.ndarray | None
    T_world_from_obj_coarse: np.ndarray | None = None
    residual_px: Mapping[int, float] = field(default_factory=dict)
    confidence: float | None = None


class RerunRecording:
    """Writes frame sets into a `.rrd` file; `meshes`: obj_id -> (vertices (N, 3) mm, faces
    (F, 3) int), the models the poses refer to."""

    def __init__(
        self, path: str | Path, meshes: Mapping[int, tuple[np.ndarray, np.ndarray]]
    ) -> None:
        rr = _rerun()
        self.rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.meshes = {
            int(k): (np.asarray(v, np.float32), np.asarray(f, np.uint32))
            for k, (v, f) in meshes.items()
        }
        self.rec = rr.RecordingStream("toolsight")
        self.rec.save(str(self.path))
        self.frames = 0

    def log_frame_set(
        self, index: int, cameras: Sequence[CameraFrame], instruments: Sequence[PosedInstrument]
    ) -> None:
        """Frame set `index` (the `frame_set` timeline): its cameras and posed instruments."""
        rr, rec = self.rr, self.rec
        rec.set_time("frame_set", sequence=int(index))
        labels = sorted({lab for cam in cameras for lab in cam.masks})
        class_of = {lab: k + 1 for k, lab in enumerate(labels)}
        rec.log(
            "world",
            rr.AnnotationContext([(0, "background", (0, 0, 0, 0))])
            if not labels
            else rr.AnnotationContext(
                [(0, "background", (0, 0, 0, 0))]
                + [(class_of[lab], lab, _color(k)) for k, lab in enumerate(labels)]
            ),
        )
        for cam in cameras:
            T_world_from_cam = np.linalg.inv(np.asarray(cam.T_cam_from_world, np.float64))
            base = f"world/cam{cam.cam_id}"
            rec.log(
                base,
                rr.Transform3D(
                    translation=T_world_from_cam[:3, 3], mat3x3=T_world_from_cam[:3, :3]
                ),
            )
            h, w = cam.rgb.shape[:2]
            rec.log(
                f"{base}/image",
                rr.Pinhole(
                    image_from_camera=np.asarray(cam.K, np.float64),
                    resolution=[w, h],
                    camera_xyz=rr.ViewCoordinates.RDF,  # OpenCV: x right, y down, z forward
                    image_plane_distance=100.0,  # mm
                ),
            )
            rec.log(f"{base}/image/rgb", rr.Image(cam.rgb))
            seg = np.zeros((h, w), np.uint16)
            for lab, mask in cam.masks.items():
                seg[np.asarray(mask, bool)] = class_of[lab]
            rec.log(f"{base}/image/masks", rr.SegmentationImage(seg))
        rec.log("world/instruments", rr.Clear(recursive=True))  # last frame set's poses go
        for ins in instruments:
            base = f"world/instruments/{_path_part(ins.label)}"
            ok = ins.status == "ok"
            for kind, T, color in (
                ("final", ins.T_world_from_obj, _OK if ok else _NOT_OK),
                ("coarse", ins.T_world_from_obj_coarse, _COARSE),
            ):
                if T is None or ins.obj_id not in self.meshes:
                    continue
                T = np.asarray(T, np.float64)
                rec.log(f"{base}/{kind}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
                v, f = self.meshes[ins.obj_id]
                rec.log(
                    f"{base}/{kind}/mesh",
                    rr.Mesh3D(vertex_positions=v, triangle_indices=f, albedo_factor=color),
                )
            for cam_id, px in ins.residual_px.items():
                if np.isfinite(px):
                    rec.log(f"residuals/cam{cam_id}/{_path_part(ins.label)}", rr.Scalars(float(px)))
            conf = "" if ins.confidence is None else f" confidence {ins.confidence:.2f}"
            rec.log("log", rr.TextLog(f"frame set {index}: {ins.label} {ins.status}{conf}"))
        self.frames += 1

    def close(self) -> None:
        """Flush and close the file."""
        self.rec.flush()
        self.rec.disconnect()


def _path_part(label: str) -> str:
    return "".join(c if c.isalnum() or c in "_-." else "_" for c in label) or "_"


def _color(k: int) -> tuple[int, int, int, int]:
    palette = ((230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (0, 114, 178))
    r, g, b = palette[k % len(palette)]
    return (r, g, b, 140)


def instance_labels(names: Sequence[str]) -> list[str]:
    """Unique labels of a frame set's instances: the name, `name#2`, ... when it repeats."""
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}#{seen[n]}")
    return out


def instrument_meshes(instruments: Sequence[Any]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """obj_id -> (vertices mm, faces) of `toolsight.instruments.Instrument`s (the decimated
    render mesh: the view needs the shape, not every face)."""
    out = {}
    for ins in instruments:
        mesh = ins.render_mesh if ins.render_mesh is not None else ins.mesh
        out[int(ins.obj_id)] = (np.asarray(mesh.vertices), np.asarray(mesh.faces))
    return out


class PredictRecorder:
    """`toolsight.predict.predict_dataset` `on_sample` callback: each sample as a frame set of
    the recording (cameras, images, the posed instances' masks, final and coarse poses,
    contour residuals per camera)."""

    def __init__(
        self, path: str | Path, instruments: Sequence[Any], names: Mapping[int, str] | None = None
    ) -> None:
        self.recording = RerunRecording(path, instrument_meshes(instruments))
        self.names = {int(i.obj_id): str(i.name) for i in instruments} | dict(names or {})

    def __call__(self, result: Any, frameset: Any, posed: Sequence[Any]) -> None:
        names = [self.names.get(p.obj_id, f"obj_{p.obj_id:06d}") for p in result.poses]
        labels = instance_labels(names)
        cameras = []
        for view in frameset.views:
            masks = {
                lab: inst.masklets[view.cam_id].mask
                for lab, inst in zip(labels, posed, strict=False)
                if view.cam_id in inst.masklets
            }
            cam = view.camera
            cameras.append(CameraFrame(view.cam_id, cam.K, cam.T_cam_from_world, view.rgb, masks))
        instruments = [
            PosedInstrument(
                label=lab,
                obj_id=p.obj_id,
                status=str(getattr(p.status, "value", p.status)),
                T_world_from_obj=p.T_world_from_obj,
                T_world_from_obj_coarse=p.T_world_from_obj_coarse,
                residual_px=dict(p.contour_residual_px),
                confidence=None if not np.isfinite(p.confidence) else float(p.confidence),
            )
            for lab, p in zip(labels, result.poses, strict=True)
        ]
        self.recording.log_frame_set(self.recording.frames, cameras, instruments)

    def close(self) -> None:
        self.recording.close()
