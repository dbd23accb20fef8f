"""`toolsight predict`: poses for every multi-view sample of a dataset."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from toolsight.cli.common import CliError, predict_with_bar, sample_options, sample_session
from toolsight.cli.options import (
    add_dataset_options,
    add_limit_option,
    add_masks_option,
    add_no_depth_option,
    add_results_out_option,
    add_template_cache_option,
    command_parser,
)
from toolsight.cli.outputs import OverlayWriter, each, rerun_recording

if TYPE_CHECKING:
    from toolsight.predict import PredictionRun

#: `--view-processes` default. It changes only the wall time, never the results (the same code
#: runs per view: tests/detection/test_pipeline.py). `DetectionConfig.view_processes` stays 1
#: because detectors are built all over the library, the services and the tests, where worker
#: processes per detector would be unwanted and ONNX-backed (SAM2, DINOv2) ones cannot be sent
#: to them; a command-line run uses two cores.
VIEW_PROCESSES = 2


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = command_parser(
        sub, common, "predict", run, help="estimate poses for every multi-view sample of a dataset"
    )
    add_dataset_options(p, rig=True)
    add_masks_option(p)
    add_results_out_option(p)
    p.add_argument("--detections-out", default=None, help="BOP22 COCO detections JSON")
    add_no_depth_option(p)
    add_limit_option(p, "process at most N samples")
    p.add_argument("--no-refine", action="store_true", help="coarse pose only (ablation)")
    _add_output_options(p)
    add_template_cache_option(p, "template cache directory (reused across runs)")
    p.add_argument(
        "--view-processes",
        type=int,
        default=VIEW_PROCESSES,
        metavar="N",
        help="--masks pipeline: detect the views in N processes (this one + N-1 workers; "
        "1 = one process)",
    )
    p.add_argument(
        "--no-verify",
        action="store_true",
        help="report the contour fit's own status instead of verifying each final pose "
        "against the images (no per-instrument answers, proposals' masks as detections)",
    )
    p.add_argument(
        "--self-calibrate",
        action="store_true",
        help="per recording: correct the cameras' extrinsics from the instruments seen, then "
        "estimate again in the corrected cameras (prints the corrections)",
    )


def _add_output_options(p: argparse.ArgumentParser) -> None:
    """--viz, --viz-coarse, --rerun, --poses-json."""
    p.add_argument(
        "--viz",
        default=None,
        metavar="DIR",
        help="write overlays: DIR/sample_RRR_III.png (mosaic) + DIR/sample_RRR_III_camC.png",
    )
    p.add_argument(
        "--viz-coarse", action="store_true", help="overlays also show the coarse pose outline"
    )
    p.add_argument(
        "--rerun",
        metavar="FILE.rrd",
        help="write a 3D view (camera frusta with images and masks, meshes at the final and "
        "coarse poses, per-camera residuals) for the rerun viewer; needs toolsight[rerun]",
    )
    p.add_argument(
        "--poses-json",
        default=None,
        metavar="FILE",
        help="write every pose as 4x4 (mm), R|t and quaternion x,y,z,w + metres (ROS)",
    )


def run(args: argparse.Namespace) -> int:
    from toolsight.detection.pipeline import DetectionConfig
    from toolsight.estimator import EstimatorConfig
    from toolsight.pose.pipeline import PipelineConfig

    if args.detections_out and args.masks != "pipeline":
        raise CliError("--detections-out needs --masks pipeline")
    if args.view_processes < 1:
        raise CliError(f"--view-processes must be >= 1, got {args.view_processes}")
    config = PipelineConfig(refine=not args.no_refine)
    writer = None
    with sample_session(args) as (dataset, renderer):
        if args.viz:
            writer = OverlayWriter(
                dataset, renderer, Path(args.viz), config, coarse=args.viz_coarse
            )
        wrote = "wrote the 3D view of {frames} frame sets to {path}"
        with rerun_recording(dataset, args.rerun, wrote) as recorder:
            result = predict_with_bar(
                dataset,
                renderer,
                args.quiet,
                **sample_options(args),
                config=config,
                on_sample=each(writer, recorder),
                detection_config=DetectionConfig(view_processes=args.view_processes),
                estimator_config=EstimatorConfig(verify=not args.no_verify),
                self_calibrate=args.self_calibrate,
            )
    _write_outputs(args, result)
    if writer is not None:
        print(f"wrote {len(writer.written)} overlay images to {args.viz}")
    _print_summary(args, result)
    return 0


def _write_outputs(args: argparse.Namespace, result: PredictionRun) -> None:
    """The self-calibration, the results CSV, --detections-out and --poses-json."""
    from toolsight.eval.bop_results import write_bop_csv

    if result.calibrations:
        from toolsight.calibration.report import format_calibrations

        print(format_calibrations(result.calibrations))
    write_bop_csv(Path(args.out), result.estimates)
    if args.detections_out:
        from toolsight.eval.coco_results import write_coco_json

        write_coco_json(Path(args.detections_out), result.detections)
        print(f"wrote {len(result.detections)} detections to {args.detections_out}")
    if args.poses_json:
        from toolsight.export import write_poses_json

        write_poses_json(Path(args.poses_json), result)
        print(f"wrote poses (4x4, R|t, quaternion xyzw + m) to {args.poses_json}")


def _print_summary(args: argparse.Namespace, result: PredictionRun) -> None:
    """Samples, instances per status, the median time per instance, the answers."""
    times = [p.timings_s.get("total", float("nan")) for s in result.samples for p in s.poses]
    counts = ", ".join(f"{k} {v}" for k, v in result.status_counts().items())
    med = f"{sorted(times)[len(times) // 2]:.2f}" if times else "n/a"
    print(
        f"{len(result.samples)} multi-view samples, {len(times)} instances ({counts}); "
        f"median {med} s per instance; wrote {len(result.estimates)} rows to {args.out}"
    )
    if not args.no_verify:
        answers = ", ".join(f"{k} {v}" for k, v in result.answer_counts().items())
        print(f"answers (one per registered instrument and frame set): {answers}")
