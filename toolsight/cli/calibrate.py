"""`toolsight calibrate`: per recording, extrinsic corrections from the instruments seen."""

from __future__ import annotations

import argparse
from pathlib import Path

from toolsight.cli.common import egl_renderer, open_dataset, sample_options, user_errors
from toolsight.cli.options import add_sample_options, command_parser


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = command_parser(
        sub,
        common,
        "calibrate",
        run,
        help="per recording: extrinsic corrections of every camera from the instruments seen",
    )
    add_sample_options(p, limit_help="use at most N samples")
    p.add_argument("--json", default=None, help="write the corrections as JSON")


def run(args: argparse.Namespace) -> int:
    import json

    from toolsight.calibration.report import calibrations_to_dict, format_calibrations
    from toolsight.estimator import EstimatorConfig
    from toolsight.predict import predict_dataset

    dataset = open_dataset(args.dataset, args.split)
    with egl_renderer() as renderer, user_errors(ValueError):
        result = predict_dataset(
            dataset,
            renderer,
            **sample_options(args),
            estimator_config=EstimatorConfig(),
            self_calibrate=True,
            calibrate_only=True,
        )
    print(format_calibrations(result.calibrations, dataset_dir=Path(args.dataset)))
    if args.json:
        data = calibrations_to_dict(result.calibrations, dataset_dir=Path(args.dataset))
        Path(args.json).write_text(json.dumps(data, indent=1))
        print(f"wrote {args.json}")
    return 0
