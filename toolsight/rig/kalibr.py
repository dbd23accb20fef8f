"""Kalibr camchain YAML (`camchain-*.yaml`) -> `Rig`.

Per camera `camN`: `camera_model` (pinhole only), `intrinsics` [fu, fv, pu, pv],
`distortion_model` (radtan -> OpenCV k1, k2, p1, p2; none), `distortion_coeffs`,
`resolution` [width, height] and, from cam1 on, `T_cn_cnm1`: the 4x4 transform from camera N-1
to camera N in metres (`x_camN = T_cn_cnm1 @ x_camN-1`). The world frame is cam0;
`cam_id` = N. Kalibr's pixel convention is OpenCV's (pixel centres at integers).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from toolsight.geometry.camera import Camera
from toolsight.geometry.conventions import units_to_mm
from toolsight.rig.rig_file import Rig, RigError, check_rotation
from toolsight.rig.yaml_io import field, load_yaml, numbers

_CAM_KEY = re.compile(r"^cam(\d+)$")


def _distortion(model: str, coeffs: np.ndarray, where: str) -> np.ndarray:
    if model == "none":
        return np.zeros(0)
    if model in ("radtan", "plumb_bob"):
        if coeffs.size != 4:
            raise RigError(f"{where}: radtan needs 4 distortion_coeffs, got {coeffs.size}")
        return coeffs
    raise RigError(
        f"{where}: distortion_model {model!r} is not supported (radtan or none; equidistant "
        "and fov have no OpenCV pinhole equivalent)"
    )


def read_kalibr_rig(path: Path, units: str = "m") -> Rig:
    """A Kalibr camchain YAML (translations in `units`, Kalibr: metres) -> `Rig` (mm)."""
    scale = units_to_mm(units)
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise RigError(f"{path}: expected a mapping of cam0, cam1, ...")
    ids = {}
    for key in data:
        m = _CAM_KEY.match(str(key))
        if m is None:
            raise RigError(f"{path}: unexpected top-level key {key!r} (expected cam0, cam1, ...)")
        ids[int(m.group(1))] = key
    if sorted(ids) != list(range(len(ids))):
        raise RigError(f"{path}: cameras must be cam0..camN without gaps, got {sorted(ids)}")
    cams: dict[int, Camera] = {}
    names: dict[int, str] = {}
    T_prev = np.eye(4)
    for n in range(len(ids)):
        e = data[ids[n]]
        where = f"{path} {ids[n]}"
        model = str(field(e, "camera_model", where))
        if model != "pinhole":
            raise RigError(f"{where}: camera_model {model!r} is not supported (pinhole)")
        fu, fv, pu, pv = numbers(field(e, "intrinsics", where), 4, f"{where} intrinsics")
        dist = _distortion(
            str(e.get("distortion_model", "none")),
            numbers(e.get("distortion_coeffs", []), None, f"{where} distortion_coeffs"),
            where,
        )
        w, h = numbers(field(e, "resolution", where), 2, f"{where} resolution")
        if n == 0:
            T = np.eye(4)
        else:
            T_rel = numbers(field(e, "T_cn_cnm1", where), 16, f"{where} T_cn_cnm1").reshape(4, 4)
            check_rotation(T_rel[:3, :3], f"{where} T_cn_cnm1", tol=1e-5)
            if not np.allclose(T_rel[3], [0, 0, 0, 1]):
                raise RigError(f"{where} T_cn_cnm1: last row must be 0 0 0 1")
            T_rel = T_rel.copy()
            T_rel[:3, 3] *= scale
            T = T_rel @ T_prev
        K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
        try:
            cams[n] = Camera(K, int(w), int(h), T, dist)
        except ValueError as exc:
            raise RigError(f"{where}: {exc}") from None
        names[n] = str(ids[n])
        T_prev = T
    return Rig(cams, names)
