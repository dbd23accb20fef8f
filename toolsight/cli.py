"""`toolsight` command line: synth, predict, eval, demo."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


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


def _progress(desc: str, total: int | None = None):  # type: ignore[no-untyped-def]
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
    from toolsight.predict import predict_dataset
    from toolsight.render import create_renderer

    dataset = _open_dataset(args.dataset, args.split)
    if args.masks == "pipeline":
        raise CliError(
            "predict --masks pipeline: the detection stage is not wired into predict yet; "
            "use --masks gt (GT modal masks as detections)"
        )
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
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
        renderer.release()
    write_bop_csv(Path(args.out), run.estimates)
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
        report_to_json,
    )

    dataset = _open_dataset(args.dataset, args.split)
    out: dict[str, object] = {}
    if args.results:
        from toolsight.eval.bop_results import read_bop_csv

        results = read_bop_csv(Path(args.results))
        pose_report = evaluate_poses(dataset, results, cams=args.cams)
        print(format_report(pose_report))
        out["poses"] = report_to_json(pose_report)
    if args.detections:
        from toolsight.eval.coco_results import read_coco_json

        dets = read_coco_json(Path(args.detections))
        det_report = evaluate_detections(dataset, dets, cams=args.cams)
        print(format_report(det_report))
        out["detections"] = report_to_json(det_report)
    if not out:
        raise CliError("eval: give --results CSV and/or --detections JSON")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")
    return 0


def _open_dataset(root: str, split: str):  # type: ignore[no-untyped-def]
    from toolsight.data.bop import BopMultiViewDataset

    try:
        return BopMultiViewDataset(Path(root), split)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None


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
    p.add_argument("--masks", choices=["gt", "pipeline"], default="pipeline")
    p.add_argument("--out", required=True, help="BOP19 results CSV")
    p.add_argument("--detections-out", default=None, help="BOP22 COCO detections JSON")
    p.add_argument("--no-depth", action="store_true", help="ignore depth (RGB only)")
    p.add_argument("--limit", type=int, default=None, help="process at most N samples")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("eval", help="evaluate poses (BOP19 CSV) and detections (COCO JSON)")
    p.add_argument("--dataset", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--cams", type=_int_list, default=[0, 1, 2, 3, 4])
    p.add_argument("--results", default=None, help="BOP19 results CSV")
    p.add_argument("--detections", default=None, help="BOP22 COCO detections JSON")
    p.add_argument("--json", default=None, help="write the report as JSON")
    p.set_defaults(func=cmd_eval)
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
