"""Camera rigs: import calibrations from COLMAP, Kalibr, OpenCV and ROS into one rig file.

`import_rig(fmt, paths, units)` reads one tool's files (`toolsight.rig.colmap`, `.kalibr`,
`.opencv`, `.ros`: one module per format, each documents what it reads) into a `Rig`: cameras
by `cam_id` in toolsight's conventions (OpenCV intrinsics, `T_cam_from_world` in mm).
`write_rig` / `read_rig` store it as `rig.json` (`toolsight.rig.rig_file`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from toolsight.rig.rig_file import (
    RIG_FORMAT,
    Rig,
    RigError,
    read_rig,
    rig_from_dict,
    rig_to_dict,
    write_rig,
)

#: Rig formats and the default unit of their translations (None: the files do not say; the
#: caller must).
FORMATS: dict[str, str | None] = {"colmap": None, "kalibr": "m", "opencv": None, "ros": "m"}


def import_rig(fmt: str, paths: Sequence[str | Path], units: str | None = None) -> Rig:
    """Read a calibration of format `fmt` ("colmap", "kalibr", "opencv", "ros") from `paths`
    with translations in `units` ("mm", "cm", "m"; default: the format's own, see `FORMATS`)."""
    if fmt not in FORMATS:
        raise RigError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    files = [Path(p) for p in paths]
    if not files:
        raise RigError(f"--format {fmt}: no input files given")
    unit = units or FORMATS[fmt]
    if unit is None:
        raise RigError(
            f"--format {fmt}: the files do not say their length unit; give --units "
            "(mm, cm or m: the unit of the translations in them)"
        )
    if fmt == "colmap":
        from toolsight.rig.colmap import read_colmap_rig

        return read_colmap_rig(files, unit)
    if fmt == "kalibr":
        from toolsight.rig.kalibr import read_kalibr_rig

        if len(files) != 1:
            raise RigError(f"--format kalibr: give one camchain YAML, got {len(files)} files")
        return read_kalibr_rig(files[0], unit)
    if fmt == "opencv":
        from toolsight.rig.opencv import read_opencv_rig

        return read_opencv_rig(files, unit)
    from toolsight.rig.ros import read_ros_rig

    return read_ros_rig(files, unit)


__all__ = [
    "FORMATS",
    "RIG_FORMAT",
    "Rig",
    "RigError",
    "import_rig",
    "read_rig",
    "rig_from_dict",
    "rig_to_dict",
    "write_rig",
]
