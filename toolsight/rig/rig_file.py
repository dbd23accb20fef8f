"""The rig file (`rig.json`): the calibrated cameras of a multi-camera rig, in toolsight's
conventions (OpenCV intrinsics with pixel centres at integer coordinates, OpenCV distortion,
`T_cam_from_world` in mm).

Format (`toolsight rig show --json` prints the same document)::

    {"format": "toolsight-rig/1",
     "cameras": [{"cam_id": 0, "name": "cam0",
                  "K": [[fx, s, cx], [0, fy, cy], [0, 0, 1]],
                  "dist": [k1, k2, p1, p2, ...],          OpenCV order, may be []
                  "width": 1920, "height": 1080,
                  "T_cam_from_world": [[...4], ...4]},     row-major, translation in mm
                 ...]}

`cam_id` is the camera number of the dataset (`scene_id = recording * 1000 + cam_id`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolsight.geometry.camera import Camera

RIG_FORMAT = "toolsight-rig/1"


class RigError(ValueError):
    """A calibration or rig file that cannot be read; the message names the file and field."""


@dataclass(frozen=True)
class Rig:
    """Cameras of a rig by cam_id (ascending), with an optional name per camera (the name it
    had in the calibration tool: Kalibr `cam1`, a ROS `camera_name`, a COLMAP image name)."""

    cameras: Mapping[int, Camera]
    names: Mapping[int, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.cameras:
            raise RigError("a rig needs at least one camera")
        for cam_id in self.cameras:
            if not isinstance(cam_id, int) or isinstance(cam_id, bool) or cam_id < 0:
                raise RigError(f"cam_id must be a non-negative integer, got {cam_id!r}")
        unknown = sorted(set(self.names) - set(self.cameras))
        if unknown:
            raise RigError(f"names given for cameras {unknown} that the rig does not have")
        object.__setattr__(self, "cameras", dict(sorted(self.cameras.items())))
        object.__setattr__(self, "names", dict(sorted(self.names.items())))

    def __iter__(self) -> Iterator[int]:
        return iter(self.cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    def relabelled(self, cam_ids: list[int]) -> Rig:
        """The same cameras numbered `cam_ids` (in the current cam_id order)."""
        if len(cam_ids) != len(self.cameras):
            raise RigError(
                f"--cam-ids: {len(cam_ids)} ids for {len(self.cameras)} cameras "
                f"({', '.join(self.names.get(c, str(c)) for c in self.cameras)})"
            )
        if len(set(cam_ids)) != len(cam_ids):
            raise RigError(f"--cam-ids must be unique, got {cam_ids}")
        old = list(self.cameras)
        return Rig(
            {new: self.cameras[o] for new, o in zip(cam_ids, old, strict=True)},
            {new: self.names[o] for new, o in zip(cam_ids, old, strict=True) if o in self.names},
        )

    def relative_to(self, cam_id: int) -> Rig:
        """The same rig with the world frame moved to camera `cam_id` (its extrinsics = I)."""
        if cam_id not in self.cameras:
            raise RigError(f"no camera {cam_id} in the rig (cameras: {list(self.cameras)})")
        T_world_from_ref = self.cameras[cam_id].T_world_from_cam
        return Rig(
            {
                c: Camera(
                    cam.K, cam.width, cam.height, cam.T_cam_from_world @ T_world_from_ref, cam.dist
                )
                for c, cam in self.cameras.items()
            },
            self.names,
        )


def camera_to_dict(cam_id: int, cam: Camera, name: str | None = None) -> dict[str, Any]:
    """One camera as the JSON object of the rig file."""
    out: dict[str, Any] = {"cam_id": int(cam_id)}
    if name is not None:
        out["name"] = name
    out.update(
        K=cam.K.tolist(),
        dist=cam.dist.tolist(),
        width=cam.width,
        height=cam.height,
        T_cam_from_world=cam.T_cam_from_world.tolist(),
    )
    return out


def rig_to_dict(rig: Rig) -> dict[str, Any]:
    """The rig as the JSON document of the rig file."""
    return {
        "format": RIG_FORMAT,
        "cameras": [camera_to_dict(c, cam, rig.names.get(c)) for c, cam in rig.cameras.items()],
    }


_NUMBER_LIST = re.compile(r"\[\s+([-+0-9.eE,\s]+?)\s+\]")


def dumps_rig_json(doc: Any) -> str:
    """JSON text with every list of numbers on one line (a matrix row per line)."""
    text = json.dumps(doc, indent=2)
    return _NUMBER_LIST.sub(lambda m: "[" + " ".join(m.group(1).split()) + "]", text)


def write_rig(path: str | Path, rig: Rig) -> Path:
    """Write `rig` as JSON to `path` (parent folders are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps_rig_json(rig_to_dict(rig)) + "\n")
    return path


def _matrix(entry: Mapping[str, Any], key: str, shape: tuple[int, int], where: str) -> np.ndarray:
    if key not in entry:
        raise RigError(f"{where}: field '{key}' is missing")
    try:
        M = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise RigError(f"{where}: field '{key}' must be a {shape[0]}x{shape[1]} matrix") from None
    if M.shape != shape:
        raise RigError(f"{where}: field '{key}' must be {shape[0]}x{shape[1]}, got {M.shape}")
    if not np.all(np.isfinite(M)):
        raise RigError(f"{where}: field '{key}' has non-finite values")
    return M


def _int_field(entry: Mapping[str, Any], key: str, where: str) -> int:
    v = entry.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v):
        raise RigError(f"{where}: field '{key}' must be an integer, got {v!r}")
    return int(v)


def check_rotation(R: np.ndarray, where: str, tol: float = 1e-6) -> np.ndarray:
    """`R` if it is a rotation matrix (orthonormal to `tol`, det +1), else `RigError`."""
    if np.abs(R.T @ R - np.eye(3)).max() > tol or np.linalg.det(R) <= 0:
        raise RigError(f"{where}: not a rotation matrix (R^T R != I or det <= 0)")
    return R


def rig_from_dict(data: Any, where: str = "rig") -> Rig:
    """Parse a rig document (`rig_to_dict`); `RigError` naming the field on bad input."""
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), list):
        raise RigError(f"{where}: expected an object with a 'cameras' list")
    fmt = data.get("format", RIG_FORMAT)
    if fmt != RIG_FORMAT:
        raise RigError(f"{where}: field 'format' is {fmt!r}, this version reads {RIG_FORMAT!r}")
    cameras: dict[int, Camera] = {}
    names: dict[int, str] = {}
    for k, e in enumerate(data["cameras"]):
        w = f"{where} cameras[{k}]"
        if not isinstance(e, dict):
            raise RigError(f"{w}: expected an object")
        cam_id = _int_field(e, "cam_id", w)
        if cam_id < 0:
            raise RigError(f"{w}: field 'cam_id' must be >= 0, got {cam_id}")
        if cam_id in cameras:
            raise RigError(f"{w}: cam_id {cam_id} appears twice")
        K = _matrix(e, "K", (3, 3), w)
        T = _matrix(e, "T_cam_from_world", (4, 4), w)
        check_rotation(T[:3, :3], f"{w} field 'T_cam_from_world'")
        try:
            dist = np.asarray(e.get("dist", []), dtype=np.float64).reshape(-1)
            cameras[cam_id] = Camera(
                K, _int_field(e, "width", w), _int_field(e, "height", w), T, dist
            )
        except (TypeError, ValueError) as exc:
            raise RigError(f"{w}: {exc}") from None
        if "name" in e:
            names[cam_id] = str(e["name"])
    return Rig(cameras, names)


def read_text(path: Path) -> str:
    """The text of a rig input file; `RigError` when it is absent or unreadable."""
    try:
        return path.read_text()
    except FileNotFoundError:
        raise RigError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RigError(f"{path}: cannot read ({exc})") from None


def read_rig(path: str | Path) -> Rig:
    """Read a rig file written by `write_rig` (or by hand in its format)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RigError(f"{path}: rig file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RigError(f"{path}: cannot read the rig file ({exc})") from None
    return rig_from_dict(data, str(path))
