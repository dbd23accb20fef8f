"""`toolsight eval`: poses (BOP19 CSV), the answers per frame set, detections (COCO JSON)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from toolsight.cli.common import CliError, bar_progress, grouping_line, open_dataset, user_errors
from toolsight.cli.options import add_dataset_options, command_parser, int_list, str_list

if TYPE_CHECKING:
    from toolsight.eval.targets import EvalSelection


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = command_parser(
        sub,
        common,
        "eval",
        run,
        help="evaluate poses (BOP19 CSV), the answers per frame set, and detections (COCO JSON)",
    )
    add_dataset_options(p)
    p.add_argument(
        "--targets",
        default=None,
        metavar="FILE",
        help="BOP targets JSON [{scene_id, im_id, obj_id, inst_count}] (default: the split's "
        "test_targets*.json, else the root's test_targets_bop19.json; without one: every GT "
        "instance with visib_fract >= 0.1)",
    )
    p.add_argument("--no-targets", action="store_true", help="ignore the targets file")
    p.add_argument(
        "--obj-ids",
        type=int_list,
        default=None,
        help="comma-separated object ids to evaluate (GT, estimates and detections of the "
        "others are left out)",
    )
    p.add_argument(
        "--results",
        action="append",
        default=None,
        help="BOP19 results CSV (repeat for several configurations)",
    )
    p.add_argument(
        "--detections",
        action="append",
        default=None,
        help="BOP22 COCO detections JSON (repeat; the i-th goes with the i-th --results)",
    )
    p.add_argument(
        "--labels",
        type=str_list,
        default=None,
        help="comma-separated configuration names (default: the file names)",
    )
    p.add_argument("--json", default=None, help="write the report as JSON")
    p.add_argument(
        "--plots",
        default=None,
        metavar="DIR",
        help="write add_cdf.png, per_instrument.png, ap_vs_iou.png (needs matplotlib)",
    )


def _config_labels(args: argparse.Namespace) -> list[str]:
    """Labels of the evaluated configurations: --labels, else the result files' stems."""
    n = max(len(args.results), len(args.detections))
    if args.results and args.detections and len(args.results) != len(args.detections):
        raise CliError(
            f"eval: {len(args.results)} --results but {len(args.detections)} --detections; "
            "give one of each per configuration, or only one kind"
        )
    if args.labels is not None:
        labels = list(args.labels)
        if len(labels) != n:
            raise CliError(f"--labels: {len(labels)} labels for {n} configuration(s)")
    else:
        files = args.results or args.detections
        labels = [Path(f).stem for f in files]
        if len(set(labels)) != len(labels):
            labels = [f"{i + 1}:{lab}" for i, lab in enumerate(labels)]
    if len(set(labels)) != len(labels):
        raise CliError(f"--labels must be unique, got {labels}")
    return labels


def _selection(args: argparse.Namespace) -> EvalSelection:
    """The evaluated targets and objects of the dataset (both printed)."""
    from toolsight.eval.targets import EvalSelection

    ds = open_dataset(args.dataset, args.split)
    with user_errors(ValueError):
        targets_path = Path(args.targets) if args.targets else ds.targets_path()
        if args.no_targets:
            targets_path = None
        targets = ds.targets(targets_path) if targets_path is not None else None
    dataset = EvalSelection(ds, targets, args.obj_ids, args.min_views)
    print(grouping_line(ds, args))
    print(dataset.describe(targets_path))
    return dataset


def run(args: argparse.Namespace) -> int:
    args.results = args.results or []
    args.detections = args.detections or []
    if not args.results and not args.detections:
        raise CliError("eval: give --results CSV and/or --detections JSON")
    labels = _config_labels(args)
    dataset = _selection(args)
    reports: dict[str, dict[str, Any]] = {}
    with user_errors(FileNotFoundError, ValueError):
        for i, label in enumerate(labels):
            if len(labels) > 1:
                print(f"== {label} ==")
            reports[label] = _evaluate_config(args, dataset, label, i)
    if args.json:
        _write_json(args.json, reports)
    if args.plots:
        _write_plots(args.plots, reports)
    return 0


def _evaluate_config(
    args: argparse.Namespace, dataset: EvalSelection, label: str, i: int
) -> dict[str, Any]:
    """The i-th configuration's reports, printed: "poses" and "answers" of its --results,
    "detections" of its --detections."""
    from toolsight.eval.answers import evaluate_answers
    from toolsight.eval.evaluate import evaluate_detections, evaluate_poses, format_report

    reports: dict[str, Any] = {}
    if args.results:
        from toolsight.eval.bop_results import read_bop_csv

        results = dataset.keep_obj_ids(read_bop_csv(Path(args.results[i])))
        for key, evaluate in (("poses", evaluate_poses), ("answers", evaluate_answers)):
            with bar_progress(f"eval {key} {label}", args.quiet) as progress:
                reports[key] = evaluate(dataset, results, cams=args.cams, progress=progress)
            print(format_report(reports[key]))
    if args.detections:
        from toolsight.eval.coco_results import read_coco_json

        dets = dataset.keep_obj_ids(read_coco_json(Path(args.detections[i])))
        with bar_progress(f"eval detections {label}", args.quiet) as progress:
            reports["detections"] = evaluate_detections(
                dataset, dets, cams=args.cams, progress=progress
            )
        print(format_report(reports["detections"]))
    return reports


def _write_json(path: str, reports: dict[str, dict[str, Any]]) -> None:
    """The reports as JSON: one configuration's as they are, several under "configurations"."""
    import json

    from toolsight.eval.evaluate import report_to_dict

    per: dict[str, dict[str, object]] = {
        label: {key: report_to_dict(r) for key, r in by_kind.items()}
        for label, by_kind in reports.items()
    }
    out: dict[str, object] = next(iter(per.values())) if len(per) == 1 else {"configurations": per}
    Path(path).write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")


def _write_plots(path: str, reports: dict[str, dict[str, Any]]) -> None:
    """The --plots figures of the pose and detection reports."""
    from toolsight.eval.plots import write_eval_plots

    poses = {label: r["poses"] for label, r in reports.items() if "poses" in r}
    dets = {label: r["detections"] for label, r in reports.items() if "detections" in r}
    with user_errors(ImportError):
        paths = write_eval_plots(Path(path), poses, dets)
    print(f"wrote {len(paths)} plots to {path}: " + ", ".join(p.name for p in paths))
