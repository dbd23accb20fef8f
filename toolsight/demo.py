"""The bundled demo's scene and evaluation, one implementation for both demos: `toolsight demo`
(in process) and `python -m services.demo` (`toolsight demo --via-services`, over HTTP).

The demo synthesises one recording of the 5-camera scene with the bundled instruments, answers
its frame sets (in process or through the services), then evaluates the poses (and detections)
against the scene's ground truth and plots the evaluation.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from toolsight.data.synth import SynthConfig
from toolsight.eval.bop_results import PoseEstimate
from toolsight.eval.coco_results import Detection
from toolsight.eval.evaluate import (
    DetectionReport,
    EvalDataset,
    PoseReport,
    evaluate_detections,
    evaluate_poses,
    format_report,
)


def reset_dirs(out: Path, dirs: Sequence[Path]) -> None:
    """Delete `dirs` (what an earlier run wrote) where they exist, and create `out`."""
    for d in dirs:
        if d.exists():
            shutil.rmtree(d)
    out.mkdir(parents=True, exist_ok=True)


def demo_synth_config(frames: int, width: int, height: int, seed: int, hard: bool) -> SynthConfig:
    """The demo's scene: one recording of `frames` frame sets of the bundled 5-camera scene
    (`SynthConfig` defaults otherwise; `hard`: the hard mode)."""
    return SynthConfig(
        recordings=1,
        frames=frames,
        width=width,
        height=height,
        seed=seed,
        hard=hard,
    )


@dataclass(frozen=True)
class DemoEvaluation:
    """The demo's evaluation against the scene's ground truth.

    Attributes:
        poses: the pose report.
        detections: the detection report (None: detections not evaluated).
        plots_note: "; plots: DIR (file names)", or "; no plots (why)" without matplotlib.
    """

    poses: PoseReport
    detections: DetectionReport | None
    plots_note: str

    def report_lines(self) -> list[str]:
        """The printed reports: poses, then detections."""
        reports: list[PoseReport | DetectionReport] = [self.poses]
        if self.detections is not None:
            reports.append(self.detections)
        return [format_report(r) for r in reports]


def evaluate_demo(
    dataset: EvalDataset,
    estimates: Sequence[PoseEstimate],
    detections: Sequence[Detection] | None,
    label: str,
    names: Mapping[int, str],
    plots_dir: Path,
) -> DemoEvaluation:
    """Evaluate the poses (and with `detections`, the detections) of every multi-view sample,
    and plot them into `plots_dir` under `label` (skipped, and said, without matplotlib)."""
    pose_report = evaluate_poses(dataset, estimates)
    det_reports = {}
    if detections is not None:
        det_reports[label] = evaluate_detections(dataset, detections)
    try:
        from toolsight.eval.plots import write_eval_plots

        paths = write_eval_plots(plots_dir, {label: pose_report}, det_reports, names)
        plots_note = f"; plots: {plots_dir} ({', '.join(p.name for p in paths)})"
    except ImportError as exc:
        plots_note = f"; no plots ({exc})"
    return DemoEvaluation(pose_report, det_reports.get(label), plots_note)
