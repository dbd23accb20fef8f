"""`toolsight` command line: synth, predict, track, eval, demo, models check, serve."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from toolsight.data.bop import BopMultiViewDataset
    from toolsight.predict import SampleResult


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


def _progress(desc: str, total: int | None = None, quiet: bool = False) -> Any:
    """A tqdm bar on stderr (returned as Any: tqdm's stubs are optional); disabled with
    `--quiet` and when stderr is not a terminal (logs, pipes, tests)."""
    from tqdm import tqdm

    disable = quiet or not (hasattr(sys.stderr, "isatty") and sys.stderr.isatty())
    return tqdm(
        total=total,
        desc=desc,
        unit="it",
        dynamic_ncols=True,
        file=sys.stderr,
        disable=disable,
        leave=False,
    )


def _bar_callback(bar: Any) -> Callable[[int, int], None]:
    """A `progress(done, total)` callback that drives `bar`."""

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    return progress


def _float_range(text: str) -> tuple[float, float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX, got {text!r}") from None
    if len(values) != 2:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX, got {text!r}")
    return values[0], values[1]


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


def cmd_synth(args: argparse.Namespace) -> int:
    from toolsight.data.synth import SynthConfig, generate_dataset
    from toolsight.data.synth.sequence import SequenceMotion, generate_sequence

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
            domain=args.domain,
            split=args.split,
            image_ext=args.image_ext,
            models_eval=True,
            real_rig=_real_rig_of(args),
        )
        motion = SequenceMotion(args.motion_mm, args.motion_deg) if args.sequence else None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    bar = _progress("synth images", quiet=args.quiet)
    try:
        if motion is not None:
            summary = generate_sequence(Path(args.out), config, motion, _bar_callback(bar))
        else:
            summary = generate_dataset(Path(args.out), config, progress=_bar_callback(bar))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
    print(
        f"wrote {summary.n_images} images with {summary.n_instances} instrument instances to "
        f"{summary.out_dir} in {summary.seconds:.1f} s"
    )
    return 0


def _prebuild_templates(
    dataset: BopMultiViewDataset, renderer: Any, cache_dir: str | None, quiet: bool
) -> None:
    """Build (or load) every instrument's detection templates into the on-disk cache with a
    progress bar, so that the detector then only loads them. No-op without a cache."""
    if cache_dir is None:
        return
    from toolsight.detection.descriptors import create_descriptor
    from toolsight.detection.pipeline import DetectionConfig
    from toolsight.detection.templates import TemplateCache
    from toolsight.predict import load_dataset_instruments

    cfg = DetectionConfig()
    descriptor = create_descriptor(cfg.descriptor, **cfg.backend_kwargs.get(cfg.descriptor, {}))
    cache = TemplateCache(cache_dir)
    instruments = load_dataset_instruments(dataset)
    bar = _progress("templates", total=len(instruments), quiet=quiet)
    try:
        for ins in instruments:
            cache.get_or_build(ins, renderer, cfg.templates, descriptor)
            bar.update(1)
    finally:
        bar.close()


class _OverlayWriter:
    """`predict_dataset` `on_sample` callback: overlays of each sample into a directory
    (`sample_RRR_III.png` mosaic + `sample_RRR_III_camC.png` per view)."""

    def __init__(
        self,
        dataset: BopMultiViewDataset,
        renderer: Any,
        out_dir: Path,
        contour_config: Any,
        names: dict[int, str] | None = None,
        coarse: bool = False,
        min_mask_px: int = 20,
    ) -> None:
        from toolsight.predict import load_dataset_instruments

        instruments = load_dataset_instruments(dataset)
        self.keys = {ins.obj_id: ins.render_key for ins in instruments}
        self.infos = {ins.obj_id: ins.info for ins in instruments}
        self.renderer = renderer
        self.out_dir = out_dir
        self.contour_config = contour_config
        self.names = names
        self.coarse = coarse
        self.min_mask_px = min_mask_px
        self.written: list[Path] = []

    def __call__(self, result: Any, frameset: Any, instances: Any) -> None:
        from toolsight.viz import draw_calibration_warning, sample_overlays, write_sample_overlays

        overlays = sample_overlays(
            frameset,
            self.renderer,
            result.poses,
            instances,
            self.keys,
            self.infos,
            self.names,
            self.contour_config,
            coarse=self.coarse,
            min_mask_px=self.min_mask_px,
        )
        for c, check in getattr(result, "calibration_check", {}).items():
            if check.flagged and c in overlays:
                draw_calibration_warning(overlays[c], check.residual_px, check.others_px)
        stem = f"sample_{result.sample.recording:03d}_{result.sample.index:03d}"
        self.written += write_sample_overlays(self.out_dir, stem, overlays)


def _rerun_recorder(
    dataset: BopMultiViewDataset, path: Path, names: dict[int, str] | None = None
) -> Any:
    """The `--rerun` recorder of a dataset's samples (`toolsight.rerun_view`)."""
    from toolsight.predict import load_dataset_instruments

    try:
        from toolsight.rerun_view import PredictRecorder

        return PredictRecorder(path, load_dataset_instruments(dataset), names)
    except ImportError as exc:
        raise CliError(f"--rerun: {exc}") from None


def _each(*callbacks: Any) -> Any:
    """One `on_sample` callback calling every given one (None: none given)."""
    given = [c for c in callbacks if c is not None]
    if not given:
        return None

    def call(*a: Any) -> None:
        for c in given:
            c(*a)

    return call


def cmd_predict(args: argparse.Namespace) -> int:
    from toolsight.detection.pipeline import DetectionConfig
    from toolsight.estimator import EstimatorConfig
    from toolsight.eval.bop_results import write_bop_csv
    from toolsight.pose.pipeline import PipelineConfig
    from toolsight.predict import predict_dataset
    from toolsight.render import create_renderer

    if args.detections_out and args.masks != "pipeline":
        raise CliError("--detections-out needs --masks pipeline")
    if args.view_processes < 1:
        raise CliError(f"--view-processes must be >= 1, got {args.view_processes}")
    dataset = _open_dataset(args.dataset, args.split, args.rig)
    print(_grouping_line(dataset, args))
    renderer = create_renderer("egl")
    config = PipelineConfig(refine=not args.no_refine)
    writer = None
    recorder = None
    try:
        if args.masks == "pipeline":
            _prebuild_templates(dataset, renderer, args.template_cache, args.quiet)
        if args.viz:
            writer = _OverlayWriter(
                dataset,
                renderer,
                Path(args.viz),
                config.contour,
                coarse=args.viz_coarse,
                min_mask_px=config.min_mask_px,
            )
        if args.rerun:
            recorder = _rerun_recorder(dataset, Path(args.rerun))
        bar = _progress("predict samples", quiet=args.quiet)
        try:
            run = predict_dataset(
                dataset,
                renderer,
                cams=args.cams,
                min_views=args.min_views,
                masks=args.masks,
                use_depth=not args.no_depth,
                progress=_bar_callback(bar),
                limit=args.limit,
                cache_dir=args.template_cache,
                config=config,
                on_sample=_each(writer, recorder),
                detection_config=DetectionConfig(view_processes=args.view_processes),
                estimator_config=EstimatorConfig(verify=not args.no_verify),
                self_calibrate=args.self_calibrate,
            )
        finally:
            bar.close()
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        renderer.release()
        if recorder is not None:
            recorder.close()
    if recorder is not None:
        print(f"wrote the 3D view of {recorder.recording.frames} frame sets to {args.rerun}")
    if run.calibrations:
        from toolsight.calibration.report import format_calibrations

        print(format_calibrations(run.calibrations))
    write_bop_csv(Path(args.out), run.estimates)
    if args.detections_out:
        from toolsight.eval.coco_results import write_coco_json

        write_coco_json(Path(args.detections_out), run.detections)
        print(f"wrote {len(run.detections)} detections to {args.detections_out}")
    if args.poses_json:
        from toolsight.export import write_poses_json

        write_poses_json(Path(args.poses_json), run)
        print(f"wrote poses (4x4, R|t, quaternion xyzw + m) to {args.poses_json}")
    if writer is not None:
        print(f"wrote {len(writer.written)} overlay images to {args.viz}")
    times = [p.timings_s.get("total", float("nan")) for s in run.samples for p in s.poses]
    counts = ", ".join(f"{k} {v}" for k, v in run.status_counts().items())
    med = f"{sorted(times)[len(times) // 2]:.2f}" if times else "n/a"
    print(
        f"{len(run.samples)} multi-view samples, {len(times)} instances ({counts}); "
        f"median {med} s per instance; wrote {len(run.estimates)} rows to {args.out}"
    )
    if not args.no_verify:
        answers = ", ".join(f"{k} {v}" for k, v in run.answer_counts().items())
        print(f"answers (one per registered instrument and frame set): {answers}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    import json

    from toolsight.calibration.report import calibrations_to_dict, format_calibrations
    from toolsight.estimator import EstimatorConfig
    from toolsight.predict import predict_dataset
    from toolsight.render import create_renderer

    dataset = _open_dataset(args.dataset, args.split)
    renderer = create_renderer("egl")
    try:
        run = predict_dataset(
            dataset,
            renderer,
            cams=args.cams,
            min_views=args.min_views,
            masks=args.masks,
            use_depth=not args.no_depth,
            limit=args.limit,
            cache_dir=args.template_cache,
            estimator_config=EstimatorConfig(),
            self_calibrate=True,
            calibrate_only=True,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        renderer.release()
    print(format_calibrations(run.calibrations, dataset_dir=Path(args.dataset)))
    if args.json:
        data = calibrations_to_dict(run.calibrations, dataset_dir=Path(args.dataset))
        Path(args.json).write_text(json.dumps(data, indent=1))
        print(f"wrote {args.json}")
    return 0


def cmd_track(args: argparse.Namespace) -> int:
    from toolsight.eval.bop_results import write_bop_csv
    from toolsight.render import create_renderer
    from toolsight.tracking.dataset import TrackedSample, track_dataset

    dataset = _open_dataset(args.dataset, args.split, args.rig)
    print(_grouping_line(dataset, args))
    renderer = create_renderer("egl")

    def show(ts: TrackedSample) -> None:
        if args.quiet:
            return
        parts = [
            f"obj {u.obj_id} {u.path.value} conf {u.confidence:.2f}"
            + (f" ({u.message})" if u.message and u.path.value != "tracked" else "")
            for u in ts.updates
        ]
        print(
            f"rec {ts.sample.recording} sample {ts.sample.index}: {'; '.join(parts) or '-'} "
            f"[{ts.seconds * 1000:.0f} ms]"
        )

    try:
        if args.masks == "pipeline":
            _prebuild_templates(dataset, renderer, args.template_cache, args.quiet)
        run = track_dataset(
            dataset,
            renderer,
            cams=args.cams,
            min_views=args.min_views,
            masks=args.masks,
            use_depth=not args.no_depth,
            cache_dir=args.template_cache,
            limit=args.limit,
            on_sample=show,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        renderer.release()
    write_bop_csv(Path(args.out), run.estimates)
    counts = ", ".join(f"{k} {v}" for k, v in run.path_counts().items())
    print(
        f"{len(run.samples)} multi-view samples; tracking updates: {counts}; "
        f"wrote {len(run.estimates)} rows to {args.out}"
    )
    return 0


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


def _evaluate_with_bar(
    desc: str, quiet: bool, evaluate: Callable[..., Any], dataset: Any, items: Any, cams: Any
) -> Any:
    """`evaluate(dataset, items, cams=..., progress=...)` with a progress bar on stderr."""
    bar = _progress(desc, quiet=quiet)
    try:
        return evaluate(dataset, items, cams=cams, progress=_bar_callback(bar))
    finally:
        bar.close()


def cmd_eval(args: argparse.Namespace) -> int:
    import json

    from toolsight.eval.answers import AnswerReport, evaluate_answers
    from toolsight.eval.evaluate import (
        DetectionReport,
        PoseReport,
        evaluate_detections,
        evaluate_poses,
        format_report,
        report_to_dict,
    )

    args.results = args.results or []
    args.detections = args.detections or []
    if not args.results and not args.detections:
        raise CliError("eval: give --results CSV and/or --detections JSON")
    labels = _config_labels(args)
    from toolsight.eval.targets import EvalSelection

    ds = _open_dataset(args.dataset, args.split)
    try:
        targets_path = Path(args.targets) if args.targets else ds.targets_path()
        if args.no_targets:
            targets_path = None
        targets = ds.targets(targets_path) if targets_path is not None else None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    dataset = EvalSelection(ds, targets, args.obj_ids, args.min_views)
    print(_grouping_line(ds, args))
    print(dataset.describe(targets_path))
    pose_reports: dict[str, PoseReport] = {}
    det_reports: dict[str, DetectionReport] = {}
    answer_reports: dict[str, AnswerReport] = {}
    many = len(labels) > 1
    try:
        for i, label in enumerate(labels):
            if many:
                print(f"== {label} ==")
            if args.results:
                from toolsight.eval.bop_results import read_bop_csv

                results = dataset.keep_obj_ids(read_bop_csv(Path(args.results[i])))
                pose_reports[label] = _evaluate_with_bar(
                    f"eval poses {label}", args.quiet, evaluate_poses, dataset, results, args.cams
                )
                print(format_report(pose_reports[label]))
                answer_reports[label] = _evaluate_with_bar(
                    f"eval answers {label}",
                    args.quiet,
                    evaluate_answers,
                    dataset,
                    results,
                    args.cams,
                )
                print(format_report(answer_reports[label]))
            if args.detections:
                from toolsight.eval.coco_results import read_coco_json

                dets = dataset.keep_obj_ids(read_coco_json(Path(args.detections[i])))
                det_reports[label] = _evaluate_with_bar(
                    f"eval detections {label}",
                    args.quiet,
                    evaluate_detections,
                    dataset,
                    dets,
                    args.cams,
                )
                print(format_report(det_reports[label]))
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    if args.json:
        per: dict[str, dict[str, object]] = {}
        for label in labels:
            d: dict[str, object] = {}
            if label in pose_reports:
                d["poses"] = report_to_dict(pose_reports[label])
            if label in answer_reports:
                d["answers"] = report_to_dict(answer_reports[label])
            if label in det_reports:
                d["detections"] = report_to_dict(det_reports[label])
            per[label] = d
        out: dict[str, object] = per[labels[0]] if not many else {"configurations": per}
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")
    if args.plots:
        from toolsight.eval.plots import write_eval_plots

        try:
            paths = write_eval_plots(Path(args.plots), pose_reports, det_reports)
        except ImportError as exc:
            raise CliError(str(exc)) from None
        print(f"wrote {len(paths)} plots to {args.plots}: " + ", ".join(p.name for p in paths))
    return 0


def _open_dataset(root: str, split: str, rig: str | None = None) -> BopMultiViewDataset:
    """The dataset's split; with `rig` (a rig.json), its cameras replace scene_camera.json's."""
    from toolsight.data.bop import BopMultiViewDataset

    try:
        cameras = None
        if rig is not None:
            from toolsight.rig import read_rig

            cameras = read_rig(rig).cameras
        return BopMultiViewDataset(Path(root), split, rig=cameras)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None


def cmd_demo(args: argparse.Namespace) -> int:
    """Synthesise a small scene with the bundled instruments, estimate poses, print them, write
    overlays, poses JSON, evaluate against the scene's ground truth and plot the evaluation."""
    import shutil

    from toolsight.data.synth import SynthConfig, generate_dataset
    from toolsight.eval.bop_results import write_bop_csv
    from toolsight.eval.evaluate import evaluate_detections, evaluate_poses, format_report
    from toolsight.export import write_poses_json
    from toolsight.pose.pipeline import PipelineConfig
    from toolsight.predict import predict_dataset
    from toolsight.render import create_renderer

    if args.via_services:
        return _demo_via_services(args)
    out = Path(args.out)
    data_dir = out / "dataset"
    overlay_dir = out / "overlays"
    for d in (data_dir, overlay_dir):
        if d.exists():
            shutil.rmtree(d)
    out.mkdir(parents=True, exist_ok=True)
    config = SynthConfig(
        recordings=1,
        frames=args.frames,
        width=args.width,
        height=args.height,
        seed=args.seed,
        hard=args.hard,
    )
    print(f"[demo] synthesising {args.frames} frame(s) x 5 cameras into {data_dir}")
    bar = _progress("synth images", quiet=args.quiet)
    try:
        summary = generate_dataset(data_dir, config, progress=_bar_callback(bar))
    finally:
        bar.close()
    print(
        f"[demo] {summary.n_images} images, instruments: "
        + ", ".join(f"{i}={n}" for i, n in summary.instruments)
    )
    names = dict(summary.instruments)
    dataset = _open_dataset(str(data_dir), "test")
    renderer = create_renderer("egl")
    pipe_cfg = PipelineConfig()
    recorder = _rerun_recorder(dataset, Path(args.rerun), names) if args.rerun else None
    try:
        what = "GT modal masks as detections" if args.masks == "gt" else "detection pipeline"
        print(f"[demo] estimating poses ({what})")
        if args.masks == "pipeline":
            _prebuild_templates(dataset, renderer, args.template_cache, args.quiet)
        writer = _OverlayWriter(
            dataset,
            renderer,
            overlay_dir,
            pipe_cfg.contour,
            names=names,
            coarse=True,
            min_mask_px=pipe_cfg.min_mask_px,
        )
        bar = _progress("predict samples", quiet=args.quiet)
        try:
            run = predict_dataset(
                dataset,
                renderer,
                masks=args.masks,
                use_depth=not args.no_depth,
                cache_dir=args.template_cache,
                config=pipe_cfg,
                progress=_bar_callback(bar),
                on_sample=_each(writer, recorder),
            )
        finally:
            bar.close()
    finally:
        renderer.release()
        if recorder is not None:
            recorder.close()
    if recorder is not None:
        print(f"[demo] 3D view of {recorder.recording.frames} frame sets: {args.rerun}")
    write_bop_csv(out / "results.csv", run.estimates)
    write_poses_json(out / "poses.json", run, names)
    if args.masks == "pipeline":
        from toolsight.eval.coco_results import write_coco_json

        write_coco_json(out / "detections.json", run.detections)
    for s in run.samples:
        print(f"\nsample {s.sample.recording}/{s.sample.index} ({s.seconds:.2f} s)")
        _print_answers(s, names)
    print()
    pose_report = evaluate_poses(dataset, run.estimates)
    print(format_report(pose_report))
    det_reports = {}
    if args.masks == "pipeline":
        det_reports["demo"] = evaluate_detections(dataset, run.detections)
        print(format_report(det_reports["demo"]))
    plots_txt = ""
    try:
        from toolsight.eval.plots import write_eval_plots

        paths = write_eval_plots(out / "plots", {"demo": pose_report}, det_reports, names)
        plots_txt = f"; plots: {out / 'plots'} ({', '.join(p.name for p in paths)})"
    except ImportError as exc:
        plots_txt = f"; no plots ({exc})"
    print(
        f"\n[demo] poses: {out / 'results.csv'}, {out / 'poses.json'}; "
        f"overlays: {overlay_dir} ({len(writer.written)} images){plots_txt}"
    )
    return 0


def _print_answers(s: SampleResult, names: Mapping[int, str]) -> None:
    """The demo's table for one frame set (`toolsight.answer_table`)."""
    import numpy as np

    from toolsight.answer_table import AnswerRow, answer_table_lines
    from toolsight.pose.acceptance import AnswerStatus

    rows: list[AnswerRow] = []
    not_ok: dict[str, list[str]] = {}
    for a in s.answers:
        name = str(names.get(a.obj_id, a.obj_id))
        if a.status != AnswerStatus.OK or a.pose is None:
            not_ok.setdefault(a.status.value, []).append(name)
            continue
        p = s.poses[a.pose]
        res = [v for v in p.contour_residual_px.values() if np.isfinite(v)]
        rows.append(
            AnswerRow(
                name,
                p.T_world_from_obj,
                p.n_views,
                a.confidence,
                float(np.median(res)) if res else None,
            )
        )
    print("\n".join(answer_table_lines(rows, not_ok)))


def cmd_models_check(args: argparse.Namespace) -> int:
    """Load every foundation-model file in --models-dir with the toolsight adapters and print
    the tensors found (or each adapter's error). Exit 1 when a file does not load, a backend
    named in --backends has no file, or no backend has one."""
    from toolsight.models import OnnxRuntimeUnavailableError
    from toolsight.models.check import BACKENDS, check_models, format_checks

    backends = args.backends or list(BACKENDS)
    try:
        checks = check_models(args.models_dir, backends, args.providers, args.family)
    except (ValueError, OnnxRuntimeUnavailableError) as exc:
        raise CliError(str(exc)) from None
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


def _demo_via_services(args: argparse.Namespace) -> int:
    """`toolsight demo --via-services`: `python -m services.demo` (starts the stack, registers
    the scene's instruments and posts the frame sets over HTTP) as a child process."""
    argv = ["--out", args.out, "--frames", str(args.frames), "--seed", str(args.seed)]
    argv += ["--width", str(args.width), "--height", str(args.height)]
    argv += ["--hard"] * args.hard + ["--no-depth"] * args.no_depth
    if args.gateway:
        argv += ["--gateway", args.gateway]
    if args.track_id:
        argv += ["--track-id", args.track_id]
    if args.rerun:
        argv += ["--rerun", args.rerun]
    return _run_child([sys.executable, "-m", "services.demo", *argv])


def _run_child(cmd: list[str]) -> int:
    """Run `cmd`, forwarding SIGINT/SIGTERM to it; its exit code."""
    import signal
    import subprocess

    try:
        proc = subprocess.Popen(cmd)
    except OSError as exc:
        raise CliError(f"cannot start {' '.join(cmd)}: {exc}") from None

    def forward(signum: int, frame: object) -> None:
        proc.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return proc.wait()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def cmd_serve(args: argparse.Namespace, launch_args: Sequence[str]) -> int:
    """Run the local service stack (`python -m services.launch`) as a child process, forwarding
    SIGINT/SIGTERM; the core never imports the services layer."""
    return _run_child([sys.executable, "-m", "services.launch", *launch_args])


def _add_view_options(p: argparse.ArgumentParser) -> None:
    """--cams and --min-views: which cameras, and which multi-view samples."""
    p.add_argument(
        "--cams",
        type=_int_list,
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


def _add_rig_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--rig",
        default=None,
        metavar="RIG.json",
        help="cameras of this rig file (toolsight rig import) instead of the K, distortion and "
        "extrinsics in scene_camera.json",
    )


def _grouping_line(dataset: BopMultiViewDataset, args: argparse.Namespace) -> str:
    """The dataset's multi-view grouping for --cams/--min-views as one line (CliError on a bad
    camera or --min-views)."""
    try:
        return dataset.multiview_grouping(args.cams, min_views=args.min_views).summary()
    except ValueError as exc:
        raise CliError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="toolsight",
        description="Training-free multi-view detection and 6D pose of surgical instruments.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bars (they are also off when stderr is not a terminal)",
    )

    p = sub.add_parser(
        "synth", parents=[common], help="generate a synthetic multi-view BOP dataset"
    )
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--recordings", type=int, default=4)
    p.add_argument("--frames", type=int, default=5, help="frames per recording")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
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
        type=_str_list,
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
    p.add_argument("--motion-mm", type=_float_range, default=(5.0, 20.0), metavar="MIN,MAX")
    p.add_argument("--motion-deg", type=_float_range, default=(2.0, 10.0), metavar="MIN,MAX")
    p.add_argument(
        "--real-rig",
        action="store_true",
        help="a real rig's errors: wrong written extrinsics, a registered model unlike the "
        "imaged one, per-camera capture offsets (GT in the true camera frames; real_rig.json)",
    )
    p.add_argument(
        "--rig-error",
        type=_float_range,
        default=(0.15, 1.5),
        metavar="DEG,MM",
        help="--real-rig: extrinsic error per camera (default 0.15,1.5)",
    )
    p.add_argument(
        "--model-error",
        type=_float_range,
        default=(0.5, 0.4),
        metavar="SCALE_PCT,SURFACE_MM",
        help="--real-rig: registered model scale error (%%), surface deviation (default 0.5,0.4)",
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
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser(
        "track",
        parents=[common],
        help="tracking mode over a sequence: first frame in full, then refine from the last pose",
    )
    p.add_argument("--dataset", required=True)
    p.add_argument("--split", default="test")
    _add_view_options(p)
    _add_rig_option(p)
    p.add_argument(
        "--masks",
        choices=["gt", "pipeline"],
        default="gt",
        help="detections of the full estimation (first frame, fallback); tracking never uses GT",
    )
    p.add_argument("--out", required=True, help="BOP19 results CSV")
    p.add_argument("--no-depth", action="store_true", help="ignore depth (RGB only)")
    p.add_argument("--limit", type=int, default=None, help="at most N samples per recording")
    p.add_argument("--template-cache", default=".cache/templates")
    p.set_defaults(func=cmd_track)

    p = sub.add_parser(
        "predict",
        parents=[common],
        help="estimate poses for every multi-view sample of a dataset",
    )
    p.add_argument("--dataset", required=True)
    p.add_argument("--split", default="test")
    _add_view_options(p)
    _add_rig_option(p)
    p.add_argument("--masks", choices=["gt", "pipeline"], default="gt")
    p.add_argument("--out", required=True, help="BOP19 results CSV")
    p.add_argument("--detections-out", default=None, help="BOP22 COCO detections JSON")
    p.add_argument("--no-depth", action="store_true", help="ignore depth (RGB only)")
    p.add_argument("--limit", type=int, default=None, help="process at most N samples")
    p.add_argument("--no-refine", action="store_true", help="coarse pose only (ablation)")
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
    p.add_argument(
        "--template-cache",
        default=".cache/templates",
        help="template cache directory (reused across runs)",
    )
    p.add_argument(
        "--view-processes",
        type=int,
        default=2,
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
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser(
        "calibrate",
        parents=[common],
        help="per recording: extrinsic corrections of every camera from the instruments seen",
    )
    p.add_argument("--dataset", required=True)
    p.add_argument("--split", default="test")
    _add_view_options(p)
    p.add_argument("--masks", choices=["gt", "pipeline"], default="gt")
    p.add_argument("--no-depth", action="store_true", help="ignore depth (RGB only)")
    p.add_argument("--limit", type=int, default=None, help="use at most N samples")
    p.add_argument("--template-cache", default=".cache/templates")
    p.add_argument("--json", default=None, help="write the corrections as JSON")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser(
        "eval",
        parents=[common],
        help="evaluate poses (BOP19 CSV), the answers per frame set, and detections (COCO JSON)",
    )
    p.add_argument("--dataset", required=True)
    p.add_argument("--split", default="test")
    _add_view_options(p)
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
        type=_int_list,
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
        type=_str_list,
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
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "demo",
        parents=[common],
        help="synthetic scene -> poses printed + overlays + evaluation + plots",
    )
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--frames", type=int, default=2)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--hard", action="store_true")
    p.add_argument("--no-depth", action="store_true")
    p.add_argument("--masks", choices=["gt", "pipeline"], default="gt")
    p.add_argument("--template-cache", default=".cache/templates")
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
    p.set_defaults(func=cmd_demo)

    from toolsight.cli_rig import add_rig_parser

    add_rig_parser(sub, common)

    p = sub.add_parser("models", help="foundation-model ONNX files: toolsight models check")
    msub = p.add_subparsers(dest="models_command", required=True)
    p = msub.add_parser(
        "check",
        parents=[common],
        help="load every SAM2 / DINOv2 / FoundationPose file in a models directory",
    )
    p.add_argument("--models-dir", required=True, help="directory of the ONNX files")
    p.add_argument(
        "--backends",
        type=_str_list,
        default=None,
        help="comma-separated subset of sam2,dinov2,foundationpose (named ones must be present)",
    )
    p.add_argument("--providers", default=None, help="ONNX Runtime providers: cpu, cuda, auto")
    p.add_argument("--family", choices=["auto", "isaac", "tao"], default="auto")
    p.set_defaults(func=cmd_models_check)

    sub.add_parser(
        "serve",
        add_help=False,  # every option (and --help) goes to `python -m services.launch`
        help="start Redis + every service + both workers on loopback (toolsight serve --help)",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command != "serve" and extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        if args.command == "serve":
            return cmd_serve(args, extra)
        return int(args.func(args))
    except CliError as exc:
        print(f"toolsight: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("toolsight: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
