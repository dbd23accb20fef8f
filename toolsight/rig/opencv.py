"""OpenCV FileStorage calibration files (YAML or XML, as written by `cv2.FileStorage`) -> `Rig`.

One file per camera, `cam_id` = the file's position on the command line. Keys (first found):

- intrinsics: `camera_matrix` | `K` | `cameraMatrix` (3x3);
- distortion: `distortion_coefficients` | `D` | `dist_coeffs` | `distCoeffs` (OpenCV order;
  optional);
- size: `image_width` + `image_height` | `width` + `height` | `image_size` [w, h];
- extrinsics (optional, world -> this camera, `x_cam = R @ x_world + T`): `R` (3x3 matrix or a
  3-vector Rodrigues) + `T`, or `rvec` + `tvec`. Without them the camera is the world frame.
  `cv2.stereoCalibrate`'s R, T map camera-1 points into camera 2: the first camera is the world.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from toolsight.geometry.camera import Camera
from toolsight.geometry.conventions import units_to_mm
from toolsight.rig.rig_file import Rig, RigError, check_rotation

_K_KEYS = ("camera_matrix", "K", "cameraMatrix")
_D_KEYS = ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs")


def _node(fs: cv2.FileStorage, keys: tuple[str, ...]) -> tuple[str, cv2.FileNode] | None:
    for k in keys:
        node = fs.getNode(k)
        if not node.empty():
            return k, node
    return None


def _mat(node: cv2.FileNode, where: str) -> np.ndarray:
    if node.isSeq():
        values = [node.at(i).real() for i in range(node.size())]
        m = np.asarray(values, dtype=np.float64)
    else:
        mat = node.mat()
        if mat is None:
            raise RigError(f"{where}: expected a matrix (!!opencv-matrix) or a list of numbers")
        m = np.asarray(mat, dtype=np.float64)
    if not np.all(np.isfinite(m)):
        raise RigError(f"{where}: non-finite values")
    return m


def _size(fs: cv2.FileStorage, where: str) -> tuple[int, int]:
    for kw, kh in (("image_width", "image_height"), ("width", "height")):
        nw, nh = fs.getNode(kw), fs.getNode(kh)
        if not nw.empty() and not nh.empty():
            return int(nw.real()), int(nh.real())
    node = fs.getNode("image_size")
    if not node.empty():
        wh = _mat(node, f"{where} image_size").reshape(-1)
        if wh.size == 2:
            return int(wh[0]), int(wh[1])
    raise RigError(f"{where}: no image size (image_width + image_height, or image_size [w, h])")


def _rotation(m: np.ndarray, where: str) -> np.ndarray:
    if m.size == 9:
        return check_rotation(m.reshape(3, 3), where, tol=1e-5)
    if m.size == 3:
        return np.asarray(cv2.Rodrigues(m.reshape(3, 1))[0], dtype=np.float64)
    raise RigError(f"{where}: expected a 3x3 rotation or a 3-vector Rodrigues, got {m.size} values")


def read_opencv_camera(path: Path, units: str) -> Camera:
    """One OpenCV FileStorage calibration file -> camera (translations in `units` -> mm)."""
    scale = units_to_mm(units)
    if not path.is_file():
        raise RigError(f"{path}: file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise RigError(f"{path}: not an OpenCV FileStorage file ({exc.msg.strip()})") from None
    if not fs.isOpened():
        raise RigError(f"{path}: cannot open as an OpenCV FileStorage file")
    try:
        where = str(path)
        found = _node(fs, _K_KEYS)
        if found is None:
            raise RigError(f"{where}: no intrinsics ({' | '.join(_K_KEYS)})")
        K = _mat(found[1], f"{where} {found[0]}")
        if K.size != 9:
            raise RigError(f"{where} {found[0]}: expected a 3x3 matrix, got {K.size} values")
        dist = np.zeros(0)
        found = _node(fs, _D_KEYS)
        if found is not None:
            dist = _mat(found[1], f"{where} {found[0]}").reshape(-1)
        w, h = _size(fs, where)
        T = np.eye(4)
        for kr, kt in (("R", "T"), ("rvec", "tvec")):
            nr, nt = fs.getNode(kr), fs.getNode(kt)
            if nr.empty() and nt.empty():
                continue
            if nr.empty() or nt.empty():
                raise RigError(f"{where}: '{kr}' and '{kt}' must be given together")
            T[:3, :3] = _rotation(_mat(nr, f"{where} {kr}"), f"{where} {kr}")
            t = _mat(nt, f"{where} {kt}").reshape(-1)
            if t.size != 3:
                raise RigError(f"{where} {kt}: expected 3 values, got {t.size}")
            T[:3, 3] = t * scale
            break
    finally:
        fs.release()
    try:
        return Camera(K.reshape(3, 3), w, h, T, dist)
    except ValueError as exc:
        raise RigError(f"{where}: {exc}") from None


def read_opencv_rig(paths: list[Path], units: str) -> Rig:
    """One OpenCV calibration file per camera (cam_id = position) -> `Rig` (mm)."""
    return Rig(
        {i: read_opencv_camera(Path(p), units) for i, p in enumerate(paths)},
        {i: Path(p).stem for i, p in enumerate(paths)},
    )
