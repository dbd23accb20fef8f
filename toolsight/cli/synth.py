"""`toolsight synth`: a synthetic multi-view BOP dataset (or tracking sequence)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from toolsight.cli.common import bar_progress, user_errors
from toolsight.cli.options import add_image_size_options, command_parser, float_range, str_list


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = command_parser(
        sub, common, "synth", run, help="generate a synthetic multi-view BOP dataset"
    )
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--recordings", type=int, default=4)
    p.add_argument("--frames", type=int, default=5, help="frames per recording")
    add_image_size_options(p)
    p.add_argument("--split", default="test", help="split folder (MVPSP: test_wetlab, test_orx)")
    p.add_argument(
        "--image-ext",
        choices=[".png", ".jpg"],
        default=".png",
        help="rgb image format (the published MVPSP tree: .jpg); models/ is also written as "
        "models_eval/",
    )
    p.add_argument("--seed", type=int, default=1)
    p.add_argument(
        "--instruments",
        type=str_list,
        default=None,
        help="comma-separated bundled instrument names or ids (default: the tuning set); "
        "--domain or: its design names or ids 21-26 (default: all of them)",
    )
    p.add_argument(
        "--hard",
        action="store_true",
        help="hard mode: grey steel, shared grip palette, bad depth, dark/over-exposed",
    )
    p.add_argument(
        "--domain",
        default="standard",
        help="standard (default) or or: the second validation domain (other designs, specular "
        "steel under an OR lamp, trays/towels, stacked tools); never tune on it",
    )
    p.add_argument(
        "--sequence",
        action="store_true",
        help="tracking sequence: instruments move --motion-mm and turn --motion-deg per frame",
    )
    p.add_argument("--motion-mm", type=float_range, default=(5.0, 20.0), metavar="MIN,MAX")
    p.add_argument("--motion-deg", type=float_range, default=(2.0, 10.0), metavar="MIN,MAX")
    _add_real_rig_options(p)


def _add_real_rig_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--real-rig",
        action="store_true",
        help="a real rig's errors: wrong written extrinsics, a registered model unlike the "
        "imaged one, per-camera capture offsets (GT in the true camera frames; real_rig.json)",
    )
    _add_real_rig_pair(p, "--rig-error", (0.15, 1.5), "DEG,MM", "extrinsic error per camera")
    _add_real_rig_pair(
        p,
        "--model-error",
        (0.5, 0.4),
        "SCALE_PCT,SURFACE_MM",
        "registered model scale error (%%), surface deviation",
    )
    p.add_argument("--missing-tip-mm", type=float, default=0.0, help="--real-rig: shorter tip")
    p.add_argument(
        "--sync-offset-us",
        type=int,
        default=5000,
        help="--real-rig: per-camera capture offsets in [0, N) us (default 5000)",
    )
    p.add_argument(
        "--exposure-us", type=int, default=0, help="--real-rig: motion-blur exposure (0 = none)"
    )


def _add_real_rig_pair(
    p: argparse.ArgumentParser, flag: str, default: tuple[float, float], metavar: str, what: str
) -> None:
    """A `--real-rig` option of two numbers (`float_range`), its default named in its help."""
    p.add_argument(
        flag,
        type=float_range,
        default=default,
        metavar=metavar,
        help=f"--real-rig: {what} (default {default[0]},{default[1]})",
    )


def _real_rig_of(args: argparse.Namespace) -> Any:
    """`synth --real-rig` settings (a `RealRig`), or None without the flag."""
    if not args.real_rig:
        return None
    from toolsight.data.synth.config import RealRig

    deg, mm = args.rig_error
    scale_pct, surface_mm = args.model_error
    return RealRig(
        extrinsic_deg=deg,
        extrinsic_mm=mm,
        model_scale=scale_pct / 100.0,
        surface_mm=surface_mm,
        missing_tip_mm=args.missing_tip_mm,
        sync_offset_us=args.sync_offset_us,
        exposure_us=args.exposure_us,
    )


def run(args: argparse.Namespace) -> int:
    from toolsight.data.synth import SynthConfig, generate_dataset
    from toolsight.data.synth.sequence import SequenceMotion, generate_sequence

    instruments: tuple[str | int, ...] | None = None
    if args.instruments:
        instruments = tuple(int(v) if v.isdigit() else v for v in args.instruments)
    with user_errors(ValueError):
        config = SynthConfig(
            recordings=args.recordings,
            frames=args.frames,
            width=args.width,
            height=args.height,
            seed=args.seed,
            instruments=instruments,
            hard=args.hard,
            domain=args.domain,
            split=args.split,
            image_ext=args.image_ext,
            models_eval=True,
            real_rig=_real_rig_of(args),
        )
        motion = SequenceMotion(args.motion_mm, args.motion_deg) if args.sequence else None
    with bar_progress("synth images", args.quiet) as progress, user_errors(ValueError):
        if motion is not None:
            summary = generate_sequence(Path(args.out), config, motion, progress)
        else:
            summary = generate_dataset(Path(args.out), config, progress=progress)
    print(
        f"wrote {summary.n_images} images with {summary.n_instances} instrument instances to "
        f"{summary.out_dir} in {summary.seconds:.1f} s"
    )
    return 0
