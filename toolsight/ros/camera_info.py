"""`sensor_msgs/CameraInfo` <-> `Camera`.

Read: a ROS 2 message as a dict (`rosidl_runtime_py.message_to_ordereddict`: `width`, `height`,
`distortion_model`, `d`, `k`, ...), a ROS 1 one (`D`, `K`, ...) or the YAML of
`camera_calibration` / `camera_info_manager` (`image_width`, `image_height`,
`camera_matrix: {data}`, `distortion_coefficients: {data}`, `distortion_model`). The camera is
the raw (unrectified) image: K and D; R and P (rectification) are not used. ROS distortion
models `plumb_bob` (k1, k2, t1, t2, k3) and `rational_polynomial` (k1..k6 with t1, t2 after k2)
are OpenCV's coefficient orders; `equidistant` (fisheye) is refused.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from toolsight.geometry.camera import Camera

_MODELS = {"plumb_bob": (4, 5), "rational_polynomial": (8,)}


def _get(info: Mapping[str, Any], keys: tuple[str, ...]) -> Any:
    for k in keys:
        if k in info and info[k] is not None:
            return info[k]
    return None


def _data(value: Any) -> Any:
    """`camera_matrix: {rows, cols, data}` (YAML) or a flat list (message)."""
    if isinstance(value, Mapping):
        return value.get("data")
    return value


def _numbers(value: Any, where: str) -> np.ndarray:
    try:
        arr = np.asarray(_data(value), dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected a list of numbers, got {value!r}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: non-finite numbers")
    return arr


def camera_from_camera_info(info: Mapping[str, Any], where: str = "CameraInfo") -> Camera:
    """A CameraInfo dict (ROS 2, ROS 1 or camera_calibration YAML) -> `Camera` with
    `T_cam_from_world` = I (CameraInfo carries no extrinsics). `ValueError` naming the field."""
    if not isinstance(info, Mapping):
        raise ValueError(f"{where}: expected a mapping, got {type(info).__name__}")
    size = []
    for keys in (("width", "image_width"), ("height", "image_height")):
        v = _get(info, keys)
        if v is None:
            raise ValueError(f"{where}: field '{keys[0]}' (or '{keys[1]}') is missing")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v <= 0:
            raise ValueError(f"{where}: field '{keys[0]}' must be a positive integer, got {v!r}")
        size.append(int(v))
    k_raw = _get(info, ("k", "K", "camera_matrix"))
    if k_raw is None:
        raise ValueError(f"{where}: field 'k' (or 'K', 'camera_matrix') is missing")
    K = _numbers(k_raw, f"{where} k")
    if K.size != 9:
        raise ValueError(f"{where}: field 'k' needs 9 numbers, got {K.size}")
    d = _numbers(_get(info, ("d", "D", "distortion_coefficients")) or [], f"{where} d")
    model = str(_get(info, ("distortion_model",)) or ("plumb_bob" if d.size else ""))
    if d.size and np.any(d != 0):
        if model not in _MODELS:
            raise ValueError(
                f"{where}: distortion_model {model!r} is not supported "
                f"({', '.join(_MODELS)}; equidistant/fisheye has no OpenCV pinhole equivalent)"
            )
        if d.size not in _MODELS[model]:
            raise ValueError(f"{where}: {model} needs {_MODELS[model]} coefficients, got {d.size}")
    else:
        d = np.zeros(0)
    for key in ("binning_x", "binning_y"):
        b = info.get(key)
        if b not in (None, 0, 1):
            raise ValueError(f"{where}: field '{key}' = {b}: binned images are not supported")
    roi = info.get("roi")
    if isinstance(roi, Mapping):
        offset = (roi.get("x_offset") or 0, roi.get("y_offset") or 0)
        window = (roi.get("width") or 0, roi.get("height") or 0)
        if offset != (0, 0) or window not in ((0, 0), tuple(size)):
            raise ValueError(f"{where}: field 'roi' is a sub-window: not supported")
    return Camera(K.reshape(3, 3), size[0], size[1], np.eye(4), d)


def camera_info_from_camera(
    camera: Camera, frame_id: str, stamp: Mapping[str, int] | None = None
) -> dict[str, Any]:
    """`Camera` -> a ROS 2 `sensor_msgs/msg/CameraInfo` dict (field names of the message,
    `set_message_fields` fills a message from it). `P` = [K | 0] (a monocular camera, no
    rectification). 12- and 14-coefficient distortions have no ROS model: `ValueError`."""
    d = camera.dist
    if d.size == 0 or not np.any(d != 0):
        model, coeffs = "plumb_bob", [0.0] * 5
    elif d.size in (4, 5):
        model, coeffs = "plumb_bob", [float(v) for v in np.r_[d, np.zeros(5 - d.size)]]
    elif d.size == 8:
        model, coeffs = "rational_polynomial", [float(v) for v in d]
    else:
        raise ValueError(f"camera.dist: {d.size} coefficients have no ROS distortion model")
    P = np.hstack([camera.K, np.zeros((3, 1))])
    return {
        "header": {
            "stamp": dict(stamp) if stamp is not None else {"sec": 0, "nanosec": 0},
            "frame_id": frame_id,
        },
        "height": camera.height,
        "width": camera.width,
        "distortion_model": model,
        "d": coeffs,
        "k": [float(v) for v in camera.K.reshape(-1)],
        "r": [float(v) for v in np.eye(3).reshape(-1)],
        "p": [float(v) for v in P.reshape(-1)],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }
