"""tf frame names for toolsight's cameras and instruments.

ROS 2 frame ids have no leading slash (tf2 rejects it); names use letters, digits and `_`.
Cameras are *optical* frames (REP 103: z forward, x right, y down = OpenCV), hence the
`_optical_frame` suffix.
"""

from __future__ import annotations

import re

#: Default world frame of a rig (the frame of `T_cam_from_world`).
WORLD_FRAME = "world"
_BAD = re.compile(r"[^A-Za-z0-9_]+")


def frame_name(text: str) -> str:
    """`text` as a valid tf frame id: other characters become `_`, no leading digit/slash."""
    name = _BAD.sub("_", str(text)).strip("_")
    if not name:
        raise ValueError(f"cannot make a tf frame name of {text!r}")
    return f"f_{name}" if name[0].isdigit() else name


def camera_frame(cam_id: int, prefix: str = "toolsight") -> str:
    """Optical frame of camera `cam_id`: `toolsight_cam3_optical_frame`."""
    if isinstance(cam_id, bool) or int(cam_id) != cam_id or cam_id < 0:
        raise ValueError(f"cam_id must be a non-negative integer, got {cam_id!r}")
    return frame_name(f"{prefix}_cam{int(cam_id)}_optical_frame")


def instrument_frame(name: str | int, prefix: str = "toolsight") -> str:
    """Frame of a registered instrument (its model frame): `toolsight_needle_holder`, or
    `toolsight_obj_3` for an integer id."""
    label = f"obj_{name}" if isinstance(name, int) else name
    return frame_name(f"{prefix}_{label}")
