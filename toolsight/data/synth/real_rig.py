"""Real-rig errors for the synthetic benchmark (`SynthConfig.real_rig`).

Frames rendered with the exact CAD model and exact extrinsics flatter every method. A real OR
rig differs from its description in three ways, all injected here while the ground truth stays
what the cameras really saw (poses in each camera's *true* frame):

* Calibration error: per recording and camera, the extrinsics written to `scene_camera.json`
  are `T_written_from_true @ T_true_cam_from_world`, with `T_written_from_true` a rotation of
  exactly `extrinsic_deg` about a random axis and a translation of exactly `extrinsic_mm` in a
  random direction (camera frame), fixed over the recording (an aged calibration).
* CAD mismatch: the model written to `models/` is the imaged instrument scaled by
  `1 + model_scale` about its origin (the bbox centre), warped by a smooth displacement field of
  at most `surface_mm` (three sine waves of 40-90 mm wavelength) and, optionally, with its tip
  along the longest axis shortened by `missing_tip_mm` (a missing small part).
* Time offsets: each camera captures `sync_offset_us` (fixed per recording, drawn in
  [0, sync_offset_us)) plus the per-frame jitter after the frame's nominal time, inside the 8 ms
  multi-view group; instruments and hands move between frames, so each view sees them at a
  slightly different pose (interpolated between the frame and the next one). The written
  `time_us` is the true capture time.
* Motion blur (optional, `exposure_us > 0`): the colour image is the mean of renders at 3 times
  across the exposure; masks, depth and ground truth are at the capture time.

What was injected is written to `real_rig.json` at the dataset root (`read_real_rig`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import trimesh

from toolsight.data.synth.config import RealRig
from toolsight.data.synth.recording import Body, Recording, rng_stream
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import make_T, rotation_exp, rotation_log
from toolsight.instruments.instrument import Instrument, compute_mesh_hash
from toolsight.instruments.loading import compute_model_info

#: Spawn-key head of the real-rig random streams (synth_recording uses 0-4, synth_or 5).
STREAM_REAL_RIG = 7
#: Name of the file that records the injected errors.
REAL_RIG_FILE = "real_rig.json"


def extrinsic_error(seed: int, rec: int, cam_id: int, rr: RealRig) -> np.ndarray:
    """(4, 4) `T_written_from_true` of one camera of one recording: exactly `extrinsic_deg`
    about a random axis and `extrinsic_mm` along a random direction, camera frame, mm."""
    rng = rng_stream(seed, STREAM_REAL_RIG, 0, rec, cam_id)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return make_T(rotation_exp(np.radians(rr.extrinsic_deg) * axis), rr.extrinsic_mm * direction)


def written_camera(camera: Camera, T_written_from_true: np.ndarray) -> Camera:
    """The camera as the rig's calibration describes it (same intrinsics)."""
    return replace(camera, T_cam_from_world=T_written_from_true @ camera.T_cam_from_world)


def sync_offset_us(seed: int, rec: int, cam_id: int, rr: RealRig) -> int:
    """Capture offset of one camera of one recording, [0, sync_offset_us) microseconds."""
    if rr.sync_offset_us <= 0:
        return 0
    return int(rng_stream(seed, STREAM_REAL_RIG, 1, rec, cam_id).integers(0, rr.sync_offset_us))


# --- CAD mismatch --------------------------------------------------------------------------------


def _warp_vertices(
    v: np.ndarray, rr: RealRig, waves: np.ndarray, tip: tuple[int, float, float]
) -> np.ndarray:
    """Registered-model vertices (N, 3) mm of imaged-model vertices `v` (N, 3) mm."""
    k, phase = waves[:, :3], waves[:, 3]
    d = np.sin(v @ k.T + phase) * (rr.surface_mm / np.sqrt(3.0))  # |d| <= surface_mm
    out = v * (1.0 + rr.model_scale) + d
    axis, end, limit = tip
    if rr.missing_tip_mm > 0:
        out[:, axis] = (
            np.minimum(out[:, axis], limit) if end > 0 else np.maximum(out[:, axis], limit)
        )
    return out


def registered_model(inst: Instrument, seed: int, rr: RealRig) -> Instrument:
    """The CAD model the rig registers for the imaged instrument `inst` (see the module
    docstring); same obj_id, name, visual and symmetries (translations scaled)."""
    rng = rng_stream(seed, STREAM_REAL_RIG, 2, inst.obj_id)
    wavelength = rng.uniform(40.0, 90.0, 3)
    dirs = rng.normal(size=(3, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    waves = np.hstack(
        [dirs * (2.0 * np.pi / wavelength)[:, None], rng.uniform(0, 2 * np.pi, (3, 1))]
    )
    v = np.asarray(inst.mesh.vertices, dtype=np.float64)
    axis = int(np.argmax(v.max(axis=0) - v.min(axis=0)))
    end = 1.0 if rng.random() < 0.5 else -1.0
    lo, hi = v[:, axis].min(), v[:, axis].max()
    scaled = (hi if end > 0 else lo) * (1.0 + rr.model_scale)
    limit = scaled - end * rr.missing_tip_mm
    tip = (axis, end, float(limit))

    def warped(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        out = mesh.copy()
        out.vertices = _warp_vertices(np.asarray(mesh.vertices, np.float64), rr, waves, tip)
        return out

    mesh, render = warped(inst.mesh), warped(inst.render_mesh)
    s = 1.0 + rr.model_scale
    disc = [np.array(S, np.float64) for S in inst.info.symmetries_discrete]
    for S in disc:
        S[:3, 3] *= s
    cont = [
        {"axis": list(c.axis), "offset": list(np.asarray(c.offset, np.float64) * s)}
        for c in inst.info.symmetries_continuous
    ]
    info = compute_model_info(mesh, disc, cont)
    return replace(
        inst,
        mesh=mesh,
        render_mesh=render,
        info=info,
        source=f"{inst.source}+real_rig",
        mesh_hash=compute_mesh_hash(mesh, render),
    )


# --- time offsets and motion blur ----------------------------------------------------------------


def moving_bodies(scene: Recording) -> list[Body]:
    """The bodies that move between frames: registered instruments, their hands, free hands."""
    out = [t.body for t in scene.tracks] + list(scene.free_gloves)
    return out + [t.glove for t in scene.tracks if t.glove is not None]


def snapshot(scene: Recording) -> list[np.ndarray]:
    """Poses (4, 4) of `moving_bodies(scene)` (copies)."""
    return [b.T_world_from_obj.copy() for b in moving_bodies(scene)]


def interpolate_pose(T_a: np.ndarray, T_b: np.ndarray, alpha: float) -> np.ndarray:
    """Pose a fraction `alpha` of the way from T_a to T_b (translation linear, rotation along
    the geodesic; alpha outside [0, 1] extrapolates)."""
    R = rotation_exp(alpha * rotation_log(T_b[:3, :3] @ T_a[:3, :3].T)) @ T_a[:3, :3]
    return make_T(R, (1.0 - alpha) * T_a[:3, 3] + alpha * T_b[:3, 3])


def set_time(scene: Recording, frames: list[list[np.ndarray]], frame: int, alpha: float) -> None:
    """Move the scene's moving bodies to `frame + alpha` frames (`frames[f]` = `snapshot` at
    frame f; the last frame extrapolates from the one before)."""
    if frame + 1 < len(frames):
        a, b, t = frames[frame], frames[frame + 1], alpha
    elif frame > 0:
        a, b, t = frames[frame - 1], frames[frame], 1.0 + alpha
    else:
        a, b, t = frames[frame], frames[frame], 0.0
    for body, Ta, Tb in zip(moving_bodies(scene), a, b, strict=True):
        body.T_world_from_obj = interpolate_pose(Ta, Tb, t)


# --- record --------------------------------------------------------------------------------------


def write_real_rig_json(
    out_dir: Path, rr: RealRig, cameras: dict[int, dict[int, tuple[np.ndarray, int]]]
) -> Path:
    """Write `real_rig.json`: the settings and, per recording and camera, `T_written_from_true`
    (4x4, mm), its angle (deg) and translation (mm), and the capture offset (us)."""
    recs = {}
    for rec, cams in sorted(cameras.items()):
        recs[str(rec)] = {
            str(c): {
                "T_written_from_true": np.round(T, 9).tolist(),
                "angle_deg": float(np.degrees(np.linalg.norm(rotation_log(T[:3, :3])))),
                "translation_mm": float(np.linalg.norm(T[:3, 3])),
                "sync_offset_us": int(off),
            }
            for c, (T, off) in sorted(cams.items())
        }
    path = Path(out_dir) / REAL_RIG_FILE
    path.write_text(json.dumps({"settings": asdict(rr), "recordings": recs}, indent=1))
    return path


def read_real_rig(dataset_dir: Path | str) -> dict[int, dict[int, np.ndarray]] | None:
    """recording -> cam_id -> (4, 4) `T_written_from_true` from `real_rig.json`, or None when
    the dataset has none."""
    path = Path(dataset_dir) / REAL_RIG_FILE
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return {
        int(r): {int(c): np.asarray(v["T_written_from_true"], np.float64) for c, v in cams.items()}
        for r, cams in data["recordings"].items()
    }
