"""ROS `camera_calibration` CameraInfo YAMLs + one extrinsics YAML -> `Rig`.

The CameraInfo files give the intrinsics (`toolsight.ros.camera_info`); `cam_id` = their order
on the command line. ROS has no file for extrinsics, so the extrinsics YAML has tf's shape::

    world_frame: world                  optional (default "world")
    transforms:                         each: the pose of child_frame_id in frame_id
      - frame_id: world                 (T_parent_from_child, as tf / static_transform_publisher)
        child_frame_id: left_camera_optical_frame
        translation: [x, y, z]          metres (or {x, y, z})
        rotation: [x, y, z, w]          quaternion, scalar last (or {x, y, z, w})
      - {header: {frame_id: ...}, child_frame_id: ..., transform: {translation: ..., rotation: ...}}
                                        (a geometry_msgs/TransformStamped as `ros2 topic echo`
                                        prints it also works)
    cameras:                            optional: camera_name -> its frame
      left_camera: left_camera_optical_frame

A camera's frame defaults to its `camera_name`, else `<camera_name>_optical_frame`. Chains of
transforms are followed up to `world_frame`. Camera frames must be optical frames (z forward,
x right, y down: REP 103), as OpenCV.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from toolsight.geometry.camera import Camera
from toolsight.geometry.conventions import units_to_mm
from toolsight.geometry.se3 import inverse
from toolsight.rig.rig_file import Rig, RigError
from toolsight.rig.yaml_io import field, load_yaml
from toolsight.ros.camera_info import camera_from_camera_info
from toolsight.ros.messages import T_from_ros_pose


def _transform(entry: Any, units: float, where: str) -> tuple[str, str, np.ndarray]:
    if not isinstance(entry, dict):
        raise RigError(f"{where}: expected a mapping")
    if "header" in entry:  # geometry_msgs/TransformStamped
        parent = field(field(entry, "header", where), "frame_id", f"{where} header")
        tf = field(entry, "transform", where)
        trans, rot = field(tf, "translation", where), field(tf, "rotation", where)
    else:
        parent = field(entry, "frame_id", where)
        trans, rot = field(entry, "translation", where), field(entry, "rotation", where)
    child = field(entry, "child_frame_id", where)
    try:
        T = T_from_ros_pose(trans, rot, where, units)
    except ValueError as exc:
        raise RigError(str(exc)) from None
    return str(parent).lstrip("/"), str(child).lstrip("/"), T


def _world_poses(path: Path, units: float) -> tuple[dict[str, np.ndarray], dict[str, str], str]:
    """T_world_from_frame of every frame the extrinsics reach, camera_name -> frame, world."""
    data = load_yaml(path)
    transforms = field(data, "transforms", str(path))
    if not isinstance(transforms, list) or not transforms:
        raise RigError(f"{path}: field 'transforms' must be a non-empty list")
    world = str(data.get("world_frame", "world")).lstrip("/")
    parent_of: dict[str, tuple[str, np.ndarray]] = {}
    for k, e in enumerate(transforms):
        parent, child, T = _transform(e, units, f"{path} transforms[{k}]")
        if child in parent_of:
            raise RigError(f"{path} transforms[{k}]: frame {child!r} has two parents")
        parent_of[child] = (parent, T)
    poses: dict[str, np.ndarray] = {world: np.eye(4)}

    def resolve(frame: str, seen: tuple[str, ...]) -> np.ndarray:
        if frame in poses:
            return poses[frame]
        if frame in seen:
            raise RigError(f"{path}: transforms form a loop through {frame!r}")
        if frame not in parent_of:
            raise RigError(f"{path}: frame {seen[0]!r} is not connected to {world!r}")
        parent, T = parent_of[frame]
        poses[frame] = resolve(parent, (*seen, frame)) @ T
        return poses[frame]

    for frame in list(parent_of):
        try:
            resolve(frame, ())
        except RigError:
            continue  # only camera frames must reach the world; checked by the caller
    cams = data.get("cameras") or {}
    if not isinstance(cams, dict):
        raise RigError(f"{path}: field 'cameras' must map camera_name -> frame")
    return poses, {str(k): str(v).lstrip("/") for k, v in cams.items()}, world


def read_ros_rig(paths: list[Path], units: str = "m") -> Rig:
    """CameraInfo YAMLs (one per camera, in cam_id order) and one extrinsics YAML (the file with
    a `transforms` list, anywhere among `paths`) -> `Rig` (mm)."""
    scale = units_to_mm(units)
    docs = [(Path(p), load_yaml(Path(p))) for p in paths]
    extr = [p for p, d in docs if isinstance(d, dict) and "transforms" in d]
    if len(extr) != 1:
        raise RigError(
            "--format ros: give the CameraInfo YAMLs and exactly one extrinsics YAML (with a "
            f"'transforms' list), got {len(extr)} extrinsics files among "
            + ", ".join(str(p) for p, _ in docs)
        )
    poses, frames, world = _world_poses(extr[0], scale)
    cams: dict[int, Camera] = {}
    names: dict[int, str] = {}
    for p, d in docs:
        if p == extr[0]:
            continue
        try:
            cam = camera_from_camera_info(d, str(p))
        except ValueError as exc:
            raise RigError(str(exc)) from None
        name = str(d.get("camera_name") or p.stem)
        candidates = [frames[name]] if name in frames else [name, f"{name}_optical_frame"]
        frame = next((f for f in candidates if f in poses), None)
        if frame is None:
            raise RigError(
                f"{p}: camera {name!r}: no transform from {world!r} to frame "
                f"{' or '.join(repr(c) for c in candidates)} in {extr[0]} "
                f"(frames reached: {sorted(poses)})"
            )
        n = len(cams)
        cams[n] = Camera(cam.K, cam.width, cam.height, inverse(poses[frame]), cam.dist)
        names[n] = name
    if not cams:
        raise RigError("--format ros: no CameraInfo YAML given")
    return Rig(cams, names)
