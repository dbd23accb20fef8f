"""`toolsight rig import` / `toolsight rig show`: calibrations of other tools -> rig.json."""

from __future__ import annotations

import argparse
from pathlib import Path

from toolsight.cli.common import user_errors
from toolsight.cli.options import command_group, command_parser, int_list

#: `toolsight.rig.FORMATS`, spelled out so that building the parser imports no cv2.
RIG_FORMATS = ("colmap", "kalibr", "opencv", "ros")


def run_import(args: argparse.Namespace) -> int:
    from toolsight.rig import RigError, import_rig, write_rig

    with user_errors(RigError):
        rig = import_rig(args.format, args.paths, args.units)
        if args.cam_ids is not None:
            rig = rig.relabelled(args.cam_ids)
        if args.world_cam is not None:
            rig = rig.relative_to(args.world_cam)
    out = write_rig(Path(args.out), rig)
    print(f"wrote {len(rig)} cameras ({', '.join(str(c) for c in rig.cameras)}) to {out}")
    return 0


def format_rig(rig: object) -> str:
    """A table of the rig's cameras: id, name, size, intrinsics, centre and viewing axis."""
    import numpy as np

    from toolsight.rig import Rig

    assert isinstance(rig, Rig)
    lines = [
        f"{'cam':>4}  {'name':<20} {'size':>10}  {'fx':>8} {'fy':>8} {'cx':>8} {'cy':>8}  "
        f"{'dist':>4}  {'centre in world (mm)':>26}  {'optical axis':>20}"
    ]
    for c, cam in rig.cameras.items():
        K = cam.K
        ctr = cam.center_world
        axis = cam.T_world_from_cam[:3, 2]
        name = rig.names.get(c, "")
        lines.append(
            f"{c:>4}  {name[:20]:<20} {f'{cam.width}x{cam.height}':>10}  "
            f"{K[0, 0]:8.2f} {K[1, 1]:8.2f} {K[0, 2]:8.2f} {K[1, 2]:8.2f}  {cam.dist.size:>4}  "
            + " ".join(f"{v:8.1f}" for v in ctr)
            + "  "
            + " ".join(f"{v:6.3f}" for v in axis)
        )
    if len(rig) > 1:
        ids = list(rig.cameras)
        base = [
            float(np.linalg.norm(rig.cameras[a].center_world - rig.cameras[b].center_world))
            for i, a in enumerate(ids)
            for b in ids[i + 1 :]
        ]
        lines.append(f"baselines: {min(base):.1f} to {max(base):.1f} mm")
    return "\n".join(lines)


def run_show(args: argparse.Namespace) -> int:
    from toolsight.rig import RigError, read_rig, rig_to_dict
    from toolsight.rig.rig_file import dumps_rig_json

    with user_errors(RigError):
        rig = read_rig(args.rig)
    if args.json:
        doc = rig_to_dict(rig)
        print(dumps_rig_json({"cameras": doc["cameras"]}))
    else:
        print(format_rig(rig))
    return 0


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """`toolsight rig import|show` on the top-level subparsers `sub`."""
    rsub = command_group(sub, "rig", help="camera rigs: import a calibration, show a rig file")
    p = command_parser(
        rsub,
        common,
        "import",
        run_import,
        help="read a COLMAP / Kalibr / OpenCV / ROS calibration into rig.json (docs/rigs.md)",
    )
    p.add_argument("--format", required=True, choices=RIG_FORMATS)
    p.add_argument(
        "paths",
        nargs="+",
        metavar="PATH",
        help="colmap: the text model folder (or cameras.txt images.txt); kalibr: the camchain "
        "YAML; opencv: one FileStorage YAML/XML per camera; ros: one CameraInfo YAML per "
        "camera + one extrinsics YAML",
    )
    p.add_argument(
        "--units",
        choices=["mm", "cm", "m"],
        default=None,
        help="unit of the translations in the files (kalibr, ros: m by default; colmap, "
        "opencv: required)",
    )
    p.add_argument(
        "--cam-ids",
        type=int_list,
        default=None,
        help="comma-separated dataset camera ids for the cameras in import order "
        "(default: colmap camera id - 1, kalibr camN -> N, opencv/ros file order)",
    )
    p.add_argument(
        "--world-cam",
        type=int,
        default=None,
        metavar="CAM_ID",
        help="move the world frame to this camera (default: the files' world frame)",
    )
    p.add_argument("--out", required=True, help="rig file to write (JSON)")
    p = command_parser(rsub, common, "show", run_show, help="print the cameras of a rig file")
    p.add_argument("rig", help="rig.json")
    p.add_argument(
        "--json",
        action="store_true",
        help='print {"cameras": [{cam_id, K, dist, width, height, T_cam_from_world (mm)}]}',
    )
