"""`toolsight models check`: load every foundation-model ONNX file in a directory."""

from __future__ import annotations

import argparse
import sys

from toolsight.cli.common import user_errors
from toolsight.cli.options import command_group, command_parser, str_list


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    msub = command_group(sub, "models", help="foundation-model ONNX files: toolsight models check")
    p = command_parser(
        msub,
        common,
        "check",
        run,
        help="load every SAM2 / DINOv2 / FoundationPose file in a models directory",
    )
    p.add_argument("--models-dir", required=True, help="directory of the ONNX files")
    p.add_argument(
        "--backends",
        type=str_list,
        default=None,
        help="comma-separated subset of sam2,dinov2,foundationpose (named ones must be present)",
    )
    p.add_argument("--providers", default=None, help="ONNX Runtime providers: cpu, cuda, auto")
    p.add_argument("--family", choices=["auto", "isaac", "tao"], default="auto")


def run(args: argparse.Namespace) -> int:
    """Load every foundation-model file in --models-dir with the toolsight adapters and print
    the tensors found (or each adapter's error). Exit 1 when a file does not load, a backend
    named in --backends has no file, or no backend has one."""
    from toolsight.models import OnnxRuntimeUnavailableError
    from toolsight.models.check import BACKENDS, check_models, format_checks

    backends = args.backends or list(BACKENDS)
    with user_errors(ValueError, OnnxRuntimeUnavailableError):
        checks = check_models(args.models_dir, backends, args.providers, args.family)
    print(format_checks(checks))
    bad = [c.backend for c in checks if c.status == "error"]
    if args.backends:
        bad += [c.backend for c in checks if c.status == "missing"]
    if not any(c.status == "ok" for c in checks):
        bad.append("(no backend has its files)")
    if bad:
        print(f"toolsight models check: FAILED: {', '.join(bad)}", file=sys.stderr)
        return 1
    print("toolsight models check: OK")
    return 0
