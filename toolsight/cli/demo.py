"""`toolsight demo`: a synthetic scene -> poses printed + overlays + evaluation + plots, in
process or (--via-services) through the service stack (`python -m services.demo`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from toolsight.cli import child
from toolsight.cli.common import (
    bar_progress,
    egl_renderer,
    open_dataset,
    prebuild_templates,
    predict_with_bar,
)
from toolsight.cli.options import (
    add_demo_scene_options,
    add_masks_option,
    add_template_cache_option,
    command_parser,
    demo_scene_argv,
)
from toolsight.cli.outputs import OverlayWriter, each, rerun_recording

if TYPE_CHECKING:
    from toolsight.data.bop import BopMultiViewDataset
    from toolsight.predict import PredictionRun


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = command_parser(
        sub,
        common,
        "demo",
        run,
        help="synthetic scene -> poses printed + overlays + evaluation + plots",
    )
    add_demo_scene_options(p)
    add_masks_option(p)
    add_template_cache_option(p)
    p.add_argument(
        "--via-services",
        action="store_true",
        help="run it through the services: start the stack (toolsight serve), register the "
        "instruments and post the frame sets over HTTP (detection pipeline; --masks ignored)",
    )
    p.add_argument("--gateway", default=None, help="with --via-services: use this running stack")
    p.add_argument(
        "--track-id",
        default=None,
        help="with --via-services: post the frame sets in tracking mode with this track id",
    )
    p.add_argument(
        "--rerun",
        metavar="FILE.rrd",
        help="also write a 3D view for the rerun viewer (see predict --rerun)",
    )


def run(args: argparse.Namespace) -> int:
    """Synthesise a small scene with the bundled instruments, estimate poses, print them, write
    overlays, poses JSON, evaluate against the scene's ground truth and plot the evaluation."""
    from toolsight.answer_table import sample_answer_lines
    from toolsight.demo import evaluate_demo
    from toolsight.eval.bop_results import write_bop_csv
    from toolsight.export import write_poses_json

    if args.via_services:
        return _via_services(args)
    out = Path(args.out)
    names = _synthesise(args, out)
    dataset = open_dataset(str(out / "dataset"), "test")
    result, writer = _estimate(args, dataset, names, out / "overlays")
    write_bop_csv(out / "results.csv", result.estimates)
    write_poses_json(out / "poses.json", result, names)
    if args.masks == "pipeline":
        from toolsight.eval.coco_results import write_coco_json

        write_coco_json(out / "detections.json", result.detections)
    for s in result.samples:
        print(f"\nsample {s.sample.recording}/{s.sample.index} ({s.seconds:.2f} s)")
        print("\n".join(sample_answer_lines(s, names)))
    print()
    detections = result.detections if args.masks == "pipeline" else None
    evaluation = evaluate_demo(dataset, result.estimates, detections, "demo", names, out / "plots")
    for text in evaluation.report_lines():
        print(text)
    print(
        f"\n[demo] poses: {out / 'results.csv'}, {out / 'poses.json'}; "
        f"overlays: {out / 'overlays'} ({len(writer.written)} images){evaluation.plots_note}"
    )
    return 0


def _synthesise(args: argparse.Namespace, out: Path) -> dict[int, str]:
    """The demo's scene in OUT/dataset (OUT/dataset and OUT/overlays of an earlier run
    deleted); its instruments' names by id."""
    from toolsight.data.synth import generate_dataset
    from toolsight.demo import demo_synth_config, reset_dirs

    data_dir = out / "dataset"
    reset_dirs(out, [data_dir, out / "overlays"])
    config = demo_synth_config(args.frames, args.width, args.height, args.seed, args.hard)
    print(f"[demo] synthesising {args.frames} frame(s) x 5 cameras into {data_dir}")
    with bar_progress("synth images", args.quiet) as progress:
        summary = generate_dataset(data_dir, config, progress=progress)
    print(
        f"[demo] {summary.n_images} images, instruments: "
        + ", ".join(f"{i}={n}" for i, n in summary.instruments)
    )
    return dict(summary.instruments)


def _estimate(
    args: argparse.Namespace, dataset: BopMultiViewDataset, names: dict[int, str], overlay_dir: Path
) -> tuple[PredictionRun, OverlayWriter]:
    """Poses of every sample (GT masks or the detection pipeline), their overlays written
    into `overlay_dir` and, with --rerun, the 3D view."""
    from toolsight.pose.pipeline import PipelineConfig

    pipe_cfg = PipelineConfig()
    wrote = "[demo] 3D view of {frames} frame sets: {path}"
    with egl_renderer() as renderer, rerun_recording(dataset, args.rerun, wrote, names) as recorder:
        what = "GT modal masks as detections" if args.masks == "gt" else "detection pipeline"
        print(f"[demo] estimating poses ({what})")
        prebuild_templates(dataset, renderer, args)
        writer = OverlayWriter(dataset, renderer, overlay_dir, pipe_cfg, names=names, coarse=True)
        result = predict_with_bar(
            dataset,
            renderer,
            args.quiet,
            masks=args.masks,
            use_depth=not args.no_depth,
            cache_dir=args.template_cache,
            config=pipe_cfg,
            on_sample=each(writer, recorder),
        )
    return result, writer


def _via_services(args: argparse.Namespace) -> int:
    """`toolsight demo --via-services`: `python -m services.demo` (starts the stack, registers
    the scene's instruments and posts the frame sets over HTTP) as a child process."""
    argv = demo_scene_argv(args)
    if args.gateway:
        argv += ["--gateway", args.gateway]
    if args.track_id:
        argv += ["--track-id", args.track_id]
    if args.rerun:
        argv += ["--rerun", args.rerun]
    return child.run_services_module("toolsight demo --via-services", "services.demo", argv)
