"""COLMAP text model (`cameras.txt` + `images.txt`) -> `Rig`.

- `cameras.txt`: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`; pinhole models with OpenCV-style
  distortion are read (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV);
  fisheye and other models are refused.
- `images.txt`: two lines per image, `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` (quaternion
  w first, the world -> camera transform) and its 2D points (ignored).
- COLMAP puts the centre of the top-left pixel at (0.5, 0.5), toolsight (OpenCV) at (0, 0): the
  principal point moves by -0.5 px.
- A COLMAP model has no scale: the caller says in which unit its translations are.
- A model of one frame of the rig (one image per camera): the images' poses. A model of many
  frames: the rig calibration of `rigs.txt` (COLMAP >= 3.12), whose reference camera becomes
  the world frame; every camera must be a sensor of that one rig, with a pose.
- `cam_id` = COLMAP camera id - 1; the camera's name is its (first) image's NAME.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toolsight.geometry.camera import Camera
from toolsight.geometry.conventions import units_to_mm
from toolsight.rig.rig_file import Rig, RigError, read_text

#: COLMAP camera model -> (parameter names, OpenCV distortion built from the parameters).
_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}
#: COLMAP pixel-centre offset: COLMAP (u, v) = OpenCV (u, v) + 0.5.
COLMAP_PIXEL_OFFSET = 0.5


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the non-comment lines; blank lines are kept (images.txt uses an
    empty 2D-points line)."""
    text = read_text(path)
    return [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines()) if not ln.startswith("#")]


def _floats(parts: list[str], where: str) -> np.ndarray:
    try:
        v = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise RigError(f"{where}: expected numbers, got {' '.join(parts)!r}") from None
    if not np.all(np.isfinite(v)):
        raise RigError(f"{where}: non-finite numbers")
    return v


def camera_from_colmap(
    model: str, width: int, height: int, params: np.ndarray, where: str
) -> Camera:
    """Intrinsics of one `cameras.txt` line as an OpenCV camera (extrinsics = I)."""
    if model not in _MODELS:
        raise RigError(
            f"{where}: camera model {model} is not supported (supported: {', '.join(_MODELS)}; "
            "fisheye models have no OpenCV pinhole equivalent)"
        )
    names = _MODELS[model]
    if len(params) != len(names):
        raise RigError(f"{where}: {model} needs {len(names)} parameters, got {len(params)}")
    p = dict(zip(names, (float(v) for v in params), strict=True))
    fx = p.get("fx", p.get("f"))
    fy = p.get("fy", p.get("f"))
    assert fx is not None and fy is not None  # every model has f or fx/fy
    K = np.array(
        [
            [fx, 0.0, p["cx"] - COLMAP_PIXEL_OFFSET],
            [0.0, fy, p["cy"] - COLMAP_PIXEL_OFFSET],
            [0.0, 0.0, 1.0],
        ]
    )
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        dist = np.zeros(0)
    elif model == "FULL_OPENCV":
        dist = np.array([p[k] for k in names[4:]])
    else:
        dist = np.array([p.get("k1", 0.0), p.get("k2", 0.0), p.get("p1", 0.0), p.get("p2", 0.0)])
    try:
        return Camera(K, width, height, np.eye(4), dist)
    except ValueError as exc:
        raise RigError(f"{where}: {exc}") from None


def _model_files(paths: list[Path]) -> tuple[Path, Path, Path | None]:
    """cameras.txt, images.txt and rigs.txt (None when absent)."""
    if len(paths) == 1 and paths[0].is_dir():
        folder = paths[0]
        if not (folder / "cameras.txt").is_file() and (folder / "cameras.bin").is_file():
            raise RigError(
                f"{folder}: a binary COLMAP model; convert it to text first "
                "(colmap model_converter --output_type TXT, or pycolmap "
                "Reconstruction(path).write_text(out))"
            )
        rigs = folder / "rigs.txt"
        return folder / "cameras.txt", folder / "images.txt", rigs if rigs.is_file() else None
    by_name = {p.name: p for p in paths}
    needed = {"cameras.txt", "images.txt"}
    if not needed <= set(by_name) or set(by_name) - needed - {"rigs.txt"} or len(paths) > 3:
        raise RigError(
            "--format colmap: give the model folder or its cameras.txt and images.txt "
            "(and rigs.txt), got " + ", ".join(str(p) for p in paths)
        )
    return by_name["cameras.txt"], by_name["images.txt"], by_name.get("rigs.txt")


def _T_from_colmap(q_wxyz: np.ndarray, t: np.ndarray, scale: float, where: str) -> np.ndarray:
    """COLMAP `QW QX QY QZ TX TY TZ` (translation in the model's unit) -> (4, 4) mm."""
    from toolsight.export import R_from_quaternion_xyzw

    T = np.eye(4)
    try:
        T[:3, :3] = R_from_quaternion_xyzw(np.r_[q_wxyz[1:], q_wxyz[0]])
    except ValueError as exc:
        raise RigError(f"{where}: {exc}") from None
    T[:3, 3] = t * scale
    return T


def _rig_calibration(path: Path, cams: set[int], scale: float) -> dict[int, np.ndarray]:
    """T_cam_from_ref (mm) of every camera in `cams` from the one rig of `rigs.txt` that holds
    them all (`RIG_ID NUM_SENSORS REF_TYPE REF_ID` then per other sensor
    `TYPE ID HAS_POSE [QW QX QY QZ TX TY TZ]`)."""
    found = []
    for n, line in _data_lines(path):
        if not line:
            continue
        where = f"{path} line {n}"
        parts = line.split()
        try:
            if len(parts) < 4 or parts[2] != "CAMERA":
                continue  # a rig whose reference is not a camera
            poses = {int(parts[3]): np.eye(4)}
            k = 4
            while k < len(parts):
                kind, sid, has_pose = parts[k], int(parts[k + 1]), parts[k + 2] == "1"
                k += 3
                T = None
                if has_pose:
                    vals = _floats(parts[k : k + 7], where)
                    if vals.size != 7:
                        raise RigError(f"{where}: a sensor pose needs 7 numbers")
                    T = _T_from_colmap(vals[:4], vals[4:], scale, where)
                    k += 7
                if kind == "CAMERA" and T is not None:
                    poses[sid] = T
        except (ValueError, IndexError):
            raise RigError(f"{where}: not a rigs.txt line") from None
        if cams <= set(poses):
            found.append(poses)
    if len(found) != 1:
        raise RigError(
            f"{path}: {'no' if not found else 'more than one'} rig holds every camera "
            f"{sorted(cams)} with a pose; a rig import of a model with many frames needs one "
            "rig calibration of all cameras"
        )
    return {c: found[0][c] for c in sorted(cams)}


def read_colmap_rig(paths: list[Path], units: str) -> Rig:
    """A COLMAP text model (folder, or `cameras.txt` + `images.txt`) whose translations are in
    `units` ("mm", "cm", "m") -> `Rig` (mm)."""
    scale = units_to_mm(units)
    cameras_txt, images_txt, rigs_txt = _model_files([Path(p) for p in paths])
    intrinsics: dict[int, Camera] = {}
    for n, line in _data_lines(cameras_txt):
        if not line:
            continue
        where = f"{cameras_txt} line {n}"
        parts = line.split()
        if len(parts) < 4:
            raise RigError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
        try:
            cid, w, h = int(parts[0]), int(parts[2]), int(parts[3])
        except ValueError:
            raise RigError(f"{where}: CAMERA_ID, WIDTH and HEIGHT must be integers") from None
        if cid in intrinsics:
            raise RigError(f"{where}: camera {cid} appears twice")
        intrinsics[cid] = camera_from_colmap(parts[1], w, h, _floats(parts[4:], where), where)
    if not intrinsics:
        raise RigError(f"{cameras_txt}: no cameras")
    lines = _data_lines(images_txt)
    poses: dict[int, list[tuple[np.ndarray, str]]] = {}
    k = 0
    while k < len(lines):
        n, line = lines[k]
        if not line:  # a stray blank line between records
            k += 1
            continue
        where = f"{images_txt} line {n}"
        parts = line.split(maxsplit=9)
        if len(parts) < 10:
            raise RigError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        q_wxyz = _floats(parts[1:5], where)
        t = _floats(parts[5:8], where)
        try:
            cid = int(parts[8])
        except ValueError:
            raise RigError(f"{where}: CAMERA_ID must be an integer, got {parts[8]!r}") from None
        if cid not in intrinsics:
            raise RigError(f"{where}: camera {cid} is not in {cameras_txt.name}")
        poses.setdefault(cid, []).append((_T_from_colmap(q_wxyz, t, scale, where), parts[9]))
        k += 2  # the POINTS2D line follows every image line
    missing = sorted(set(intrinsics) - set(poses))
    if missing:
        raise RigError(f"{images_txt}: cameras {missing} of {cameras_txt.name} have no image")
    extrinsics = {cid: lst[0][0] for cid, lst in poses.items()}
    many = sorted(cid for cid, lst in poses.items() if len(lst) > 1)
    if many:
        if rigs_txt is None:
            cid = many[0]
            raise RigError(
                f"{images_txt}: camera {cid} has {len(poses[cid])} images and the model has no "
                "rigs.txt; rig import needs a model of one frame of the rig (one image per "
                "camera) or a rig calibration (rigs.txt, COLMAP >= 3.12)"
            )
        extrinsics = _rig_calibration(rigs_txt, set(intrinsics), scale)
    cams: dict[int, Camera] = {}
    names: dict[int, str] = {}
    for cid in sorted(poses):
        if cid < 1:
            raise RigError(f"{cameras_txt}: camera id {cid}: COLMAP ids start at 1")
        c = intrinsics[cid]
        cams[cid - 1] = Camera(c.K, c.width, c.height, extrinsics[cid], c.dist)
        names[cid - 1] = poses[cid][0][1]
    return Rig(cams, names)
