"""`toolsight` command line: synth, predict, eval, demo."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from toolsight.data.bop import BopMultiViewDataset


class CliError(Exception):
    """A user-facing error: printed as `toolsight: error: ...`, exit code 2."""


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one value")
    return values


def _str_list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def _progress(desc: str, total: int | None = None) -> Any:
    """A tqdm bar on stderr (returned as Any: tqdm's stubs are optional)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="it", dynamic_ncols=True, file=sys.stderr)


def cmd_synth(args: argparse.Namespace) -> int:
    from toolsight.data.synth import SynthConfig, generate_dataset

    instruments: tuple[str | int, ...] | None = None
    if args.instruments:
        instruments = tuple(int(v) if v.isdigit() else v for v in args.instruments)
    try:
        config = SynthConfig(
            recordings=args.recordings,
            frames=args.frames,
            width=args.width,
            height=args.height,
            seed=args.seed,
            instruments=instruments,
            hard=args.hard,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    bar = _progress("synth images")

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        summary = generate_dataset(Path(args.out), config, progress=progress)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
    print(
        f"wrote {summary.n_images} images with {summary.n_instances} instrument instances to "
        f"{summary.out_dir} in {summary.seconds:.1f} s"
    )
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    from toolsight.eval.bop_results import write_bop_csv
    from toolsight.pipeline import PipelineConfig
    from toolsight.predict import predict_dataset
    from toolsight.render import create_renderer

    if args.detections_out and args.masks != "pipeline":
        raise CliError("--detections-out needs --masks pipeline")
    dataset = _open_dataset(args.dataset, args.split)
    renderer = create_renderer("egl")
    bar = _progress("predict samples")

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        run = predict_dataset(
            dataset,
            renderer,
            cams=args.cams,
            masks=args.masks,
            use_depth=not args.no_depth,
            progress=progress,
            limit=args.limit,
            cache_dir=args.template_cache,
            config=PipelineConfig(refine=not args.no_refine),
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
        renderer.release()
    write_bop_csv(Path(args.out), run.estimates)
    if args.detections_out:
        from toolsight.eval.coco_results import write_coco_json

        write_coco_json(Path(args.detections_out), run.detections)
        print(f"wrote {len(run.detections)} detections to {args.detections_out}")
    times = [p.timings_s.get("total", float("nan")) for s in run.samples for p in s.poses]
    counts = ", ".join(f"{k} {v}" for k, v in run.status_counts().items())
    med = f"{sorted(times)[len(times) // 2]:.2f}" if times else "n/a"
    print(
        f"{len(run.samples)} multi-view samples, {len(times)} instances ({counts}); "
        f"median {med} s per instance; wrote {len(run.estimates)} rows to {args.out}"
    )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    import json

    from toolsight.eval.evaluate import (
        evaluate_detections,
        evaluate_poses,
        format_report,
        report_to_dict,
    )

    dataset = _open_dataset(args.dataset, args.split)
    out: dict[str, object] = {}
    if args.results:
        from toolsight.eval.bop_results import read_bop_csv

        results = read_bop_csv(Path(args.results))
        pose_report = evaluate_poses(dataset, results, cams=args.cams)
        print(format_report(pose_report))
        out["poses"] = report_to_dict(pose_report)
    if args.detections:
        from toolsight.eval.coco_results import read_coco_json

        dets = read_coco_json(Path(args.detections))
        det_report = evaluate_detections(dataset, dets, cams=args.cams)
        print(format_report(det_report))
        out["detections"] = report_to_dict(det_report)
    if not out:
        raise CliError("eval: give --results CSV and/or --detections JSON")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")
    return 0


def _open_dataset(root: str, split: str) -> BopMultiViewDataset:
    from toolsight.data.bop import BopMultiViewDataset

    try:
        return BopMultiViewDataset(Path(root), split)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None


def cmd_demo(args: argparse.Namespace) -> int:
    """Synthesise a small scene with the bundled instruments, estimate poses, print them, write
    overlays, and evaluate against the scene's ground truth."""
    import shutil

    import cv2
    import numpy as np

    from toolsight.data.synth import SynthConfig, generate_dataset
    from toolsight.eval.bop_results import write_bop_csv
    from toolsight.eval.evaluate import evaluate_poses, format_report
    from toolsight.geometry.se3 import rotation_log
    from toolsight.pipeline import _mesh_key
    from toolsight.predict import load_dataset_instruments, predict_dataset
    from toolsight.render import create_renderer
    from toolsight.viz import draw_pose_overlay, tile_images

    out = Path(args.out)
    data_dir = out / "dataset"
    if data_dir.exists():
        shutil.rmtree(data_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = SynthConfig(
        recordings=1, frames=args.frames, width=640, height=480, seed=args.seed, hard=args.hard
    )
    print(f"[demo] synthesising {args.frames} frame(s) x 5 cameras into {data_dir}")
    summary = generate_dataset(data_dir, config)
    print(
        f"[demo] {summary.n_images} images, instruments: "
        + ", ".join(f"{i}={n}" for i, n in summary.instruments)
    )
    dataset = _open_dataset(str(data_dir), "test")
    renderer = create_renderer("egl")
    try:
        what = "GT modal masks as detections" if args.masks == "gt" else "detection pipeline"
        print(f"[demo] estimating poses ({what})")
        run = predict_dataset(
            dataset,
            renderer,
            masks=args.masks,
            use_depth=not args.no_depth,
            cache_dir=args.template_cache,
        )
        write_bop_csv(out / "results.csv", run.estimates)
        names = dict(summary.instruments)
        overlay_dir = out / "overlays"
        overlay_dir.mkdir(exist_ok=True)
        keys = {ins.obj_id: _mesh_key(ins) for ins in load_dataset_instruments(dataset)}
        for s in run.samples:
            print(f"\nsample {s.sample.recording}/{s.sample.index} ({s.seconds:.2f} s)")
            print(
                f"  {'instrument':<14} {'status':<14} {'t_world (mm)':<28} {'rot (deg)':>9}"
                f"  {'views':>5}  {'residual px':>11}"
            )
            for p in s.poses:
                t = p.T_world_from_obj[:3, 3]
                ang = float(np.degrees(np.linalg.norm(rotation_log(p.T_world_from_obj[:3, :3]))))
                res = [v for v in p.contour_residual_px.values() if np.isfinite(v)]
                res_txt = f"{np.median(res):.2f}" if res else "n/a"
                print(
                    f"  {names.get(p.obj_id, p.obj_id)!s:<14} {p.status.value:<14} "
                    f"{t[0]:8.1f} {t[1]:8.1f} {t[2]:8.1f}    {ang:9.1f}  {p.n_views:>5}  "
                    f"{res_txt:>11}"
                )
            frameset = dataset.load_frameset(s.sample, depth=False)
            tiles = []
            for v in frameset.views:
                poses = [
                    (
                        keys[p.obj_id],
                        p.T_cam_from_obj[v.cam_id],
                        f"{names.get(p.obj_id, p.obj_id)} {p.status.value}",
                    )
                    for p in s.poses
                    if p.status.value == "ok"
                ]
                tiles.append(draw_pose_overlay(v, renderer, poses))
            path = overlay_dir / f"sample_{s.sample.recording:03d}_{s.sample.index:03d}.png"
            cv2.imwrite(str(path), cv2.cvtColor(tile_images(tiles), cv2.COLOR_RGB2BGR))
    finally:
        renderer.release()
    print()
    print(format_report(evaluate_poses(dataset, run.estimates)))
    print(f"\n[demo] poses: {out / 'results.csv'}; overlays: {out / 'overlays'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="toolsight",
        description="Training-free multi-view detection and 6D pose of surgical instruments.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("synth", help="generate a synthetic multi-view BOP dataset")
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--recordings", type=int, default=4)
    p.add_argument("--frames", type=int, default=5, help="frames per recording")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument(
        "--instruments",
        type=_str_list,
        default=None,
        help="comma-separated bundled instrument names or ids (default: all)",
    )
    p.add_argument(
        "--hard",
        action="store_true",
        help="hard mode: grey steel, shared grip palette, bad depth, dark/over-exposed",
    )
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("predict", help="estimate poses for every multi-view sample of a dataset")
    p.add_argument("--dataset", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--cams", type=_int_list, default=[0, 1, 2, 3, 4])
    p.add_argument("--masks", choices=["gt", "pipeline"], default="gt")
    p.add_argument("--out", required=True, help="BOP19 results CSV")
    p.add_argument("--detections-out", default=None, help="BOP22 COCO detections JSON")
    p.add_argument("--no-depth", action="store_true", help="ignore depth (RGB only)")
    p.add_argument("--limit", type=int, default=None, help="process at most N samples")
    p.add_argument("--no-refine", action="store_true", help="coarse pose only (ablation)")
    p.add_argument(
        "--template-cache",
        default=".cache/templates",
        help="template cache directory (reused across runs)",
    )
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("eval", help="evaluate poses (BOP19 CSV) and detections (COCO JSON)")
    p.add_argument("--dataset", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--cams", type=_int_list, default=[0, 1, 2, 3, 4])
    p.add_argument("--results", default=None, help="BOP19 results CSV")
    p.add_argument("--detections", default=None, help="BOP22 COCO detections JSON")
    p.add_argument("--json", default=None, help="write the report as JSON")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("demo", help="synthetic scene -> poses printed + overlays + evaluation")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--frames", type=int, default=2)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--hard", action="store_true")
    p.add_argument("--no-depth", action="store_true")
    p.add_argument("--masks", choices=["gt", "pipeline"], default="gt")
    p.add_argument("--template-cache", default=".cache/templates")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except CliError as exc:
        print(f"toolsight: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("toolsight: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
