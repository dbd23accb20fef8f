"""Argument types, the parsers of the commands and the option blocks several commands share,
each written once (the same flags, defaults and help texts wherever they appear)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

DEFAULT_TEMPLATE_CACHE = ".cache/templates"


def int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one value")
    return values


def str_list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def float_range(text: str) -> tuple[float, float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX, got {text!r}") from None
    if len(values) != 2:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX, got {text!r}")
    return values[0], values[1]


def quiet_parent() -> argparse.ArgumentParser:
    """The parent parser of every command that shows progress bars: --quiet."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bars (they are also off when stderr is not a terminal)",
    )
    return common


def command_parser(
    sub: argparse._SubParsersAction,
    common: argparse.ArgumentParser,
    name: str,
    run: Callable[[argparse.Namespace], int],
    help: str,
) -> argparse.ArgumentParser:
    """The parser of command `name` on the subparsers `sub`: with the options of `common`
    (--quiet), running `run(args)`."""
    p: argparse.ArgumentParser = sub.add_parser(name, parents=[common], help=help)
    p.set_defaults(func=run)
    return p


def command_group(
    sub: argparse._SubParsersAction, name: str, help: str
) -> argparse._SubParsersAction:
    """The subparsers of command group `name` (`toolsight NAME COMMAND`; the command in
    `args.NAME_command`)."""
    p = sub.add_parser(name, help=help)
    return p.add_subparsers(dest=f"{name}_command", required=True)


def add_dataset_options(p: argparse.ArgumentParser, rig: bool = False) -> None:
    """--dataset, --split, --cams, --min-views and (with `rig`) --rig: which dataset, cameras
    and multi-view samples."""
    p.add_argument("--dataset", required=True)
    p.add_argument("--split", default="test")
    p.add_argument(
        "--cams",
        type=int_list,
        default=None,
        help="comma-separated camera ids (default: every camera of the dataset's split)",
    )
    p.add_argument(
        "--min-views",
        type=int,
        default=None,
        metavar="N",
        help="also use partial multi-view samples with at least N views (default: complete "
        "samples only, one image of every camera within 8 ms; the images left out are counted)",
    )
    if rig:
        p.add_argument(
            "--rig",
            default=None,
            metavar="RIG.json",
            help="cameras of this rig file (toolsight rig import) instead of the K, distortion "
            "and extrinsics in scene_camera.json",
        )


def add_masks_option(p: argparse.ArgumentParser, help: str | None = None) -> None:
    """--masks gt|pipeline: the detections the poses are estimated from."""
    p.add_argument("--masks", choices=["gt", "pipeline"], default="gt", help=help)


def add_results_out_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="BOP19 results CSV")


def add_no_depth_option(
    p: argparse.ArgumentParser, help: str | None = "ignore depth (RGB only)"
) -> None:
    p.add_argument("--no-depth", action="store_true", help=help)


def add_limit_option(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--limit", type=int, default=None, help=help)


def add_template_cache_option(p: argparse.ArgumentParser, help: str | None = None) -> None:
    p.add_argument("--template-cache", default=DEFAULT_TEMPLATE_CACHE, help=help)


def add_sample_options(
    p: argparse.ArgumentParser,
    *,
    limit_help: str,
    rig: bool = False,
    masks_help: str | None = None,
    results_out: bool = False,
) -> None:
    """The options `common.sample_options` reads, in this order: `add_dataset_options` (with
    `rig`), --masks, (with `results_out`) --out, --no-depth, --limit, --template-cache."""
    add_dataset_options(p, rig=rig)
    add_masks_option(p, masks_help)
    if results_out:
        add_results_out_option(p)
    add_no_depth_option(p)
    add_limit_option(p, limit_help)
    add_template_cache_option(p)


def add_image_size_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)


def add_demo_scene_options(p: argparse.ArgumentParser) -> None:
    """The demo's scene: --out, --frames, --width, --height, --seed, --hard, --no-depth (the
    in-process `toolsight demo` and `python -m services.demo` alike)."""
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--frames", type=int, default=2)
    add_image_size_options(p)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--hard", action="store_true")
    add_no_depth_option(p, help=None)


def demo_scene_argv(args: argparse.Namespace) -> list[str]:
    """The options of `add_demo_scene_options` as given, as command-line words."""
    argv = ["--out", args.out, "--frames", str(args.frames), "--seed", str(args.seed)]
    argv += ["--width", str(args.width), "--height", str(args.height)]
    return argv + ["--hard"] * args.hard + ["--no-depth"] * args.no_depth
