"""Evaluation plots (PNG, headless): ADD(-S) error distributions, AP vs IoU, per-instrument bars.

matplotlib is optional (`pip install 'toolsight[viz]'`) and imported only when a plot is made;
figures are drawn with the Agg canvas directly, so the global pyplot backend is never touched.

- `plot_add_cdf`: per configuration (label -> `PoseReport`), the fraction of all targets whose
  ADD(-S) is below x mm (missing estimates never count as below: the curve ends at the
  configuration's found fraction), as in the error-distribution figures of Hein et al.
- `plot_ap_vs_iou`: per configuration (label -> `DetectionReport`), COCO AP at each IoU
  threshold 0.50:0.05:0.95, mask (solid) and bbox (dashed).
- `plot_per_instrument`: per object and configuration, median ADD(-S) (mm) and
  recall of ADD(-S) < 0.1 d and of 5 mm / 5 deg.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from toolsight.eval.evaluate import DetectionReport, PoseReport

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "add_cdf_curve",
    "plot_add_cdf",
    "plot_ap_vs_iou",
    "plot_per_instrument",
    "write_eval_plots",
]

_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2")


def _figure(width_in: float, height_in: float) -> Figure:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError(
            "plots need matplotlib: pip install 'toolsight[viz]' (or matplotlib)"
        ) from None
    fig = Figure(figsize=(width_in, height_in), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(str(p), format="png")
    return p


def _check(reports: Mapping[str, Any], kind: type, name: str) -> None:
    if not reports:
        raise ValueError(f"{name}: need at least one configuration")
    for label, r in reports.items():
        if not isinstance(r, kind):
            raise ValueError(f"{name}[{label!r}] must be a {kind.__name__}, got {type(r).__name__}")


def _errors(report: PoseReport) -> np.ndarray:
    e = np.array([t.add_s_mm for t in report.targets], dtype=np.float64)
    return np.sort(e[np.isfinite(e)])


def add_cdf_curve(report: PoseReport, max_mm: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """The step curve of `plot_add_cdf`: x (K,) mm and y (K,) fraction of all targets with
    ADD(-S) <= x (right-continuous steps: y[i] holds from x[i] to x[i + 1]). Starts at (0, 0)
    and ends at max(max_mm, largest error) with the found fraction (missing targets never
    count)."""
    e = _errors(report)
    n = max(report.overall.n_targets, 1)
    end = max(max_mm, float(e[-1]) if e.size else 0.0)
    x = np.concatenate([[0.0], e, [end]]) if math.isfinite(end) else np.concatenate([[0.0], e])
    y = np.concatenate([[0.0], np.arange(1, e.size + 1) / n])
    if x.size > y.size:
        y = np.concatenate([y, [e.size / n]])
    return x, y


def plot_add_cdf(
    reports: Mapping[str, PoseReport],
    path: str | Path,
    max_mm: float | None = None,
    title: str = "ADD(-S) error distribution",
) -> Path:
    """Cumulative ADD(-S) distribution of each configuration on one plot.

    Args:
        reports: label -> pose report (its `targets` are used).
        path: PNG to write.
        max_mm: x-axis limit, mm (default: 1.2 x the largest 95th percentile, at least 1 mm).
    Returns:
        The path written.
    """
    _check(reports, PoseReport, "reports")
    errs = {label: _errors(r) for label, r in reports.items()}
    if max_mm is None:
        p95 = [float(np.percentile(e, 95)) for e in errs.values() if e.size]
        max_mm = max(1.0, 1.2 * max(p95)) if p95 else 1.0
    if not (math.isfinite(max_mm) and max_mm > 0):
        raise ValueError(f"max_mm must be a finite number > 0, got {max_mm}")
    fig = _figure(6.4, 4.4)
    ax = fig.add_subplot(1, 1, 1)
    for k, (label, r) in enumerate(reports.items()):
        x, y = add_cdf_curve(r, max_mm)
        med = r.overall.add_s_mm.median
        med_txt = f"{med:.2f} mm" if math.isfinite(med) else "n/a"
        ax.step(
            x,
            100.0 * y,
            where="post",
            color=_COLOURS[k % len(_COLOURS)],
            lw=1.8,
            label=f"{label} (n={r.overall.n_targets}, median {med_txt})",
        )
    _finish(ax, (0.0, max_mm), "ADD(-S) error [mm]", "targets with error below x [%]", title)
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def _finish(ax: Axes, xlim: tuple[float, float], xlabel: str, ylabel: str, title: str) -> None:
    """Limits (y: 0..101 %), labels, title and grid of a percentage curve plot."""
    ax.set_xlim(*xlim)
    ax.set_ylim(0.0, 101.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)


def plot_ap_vs_iou(
    reports: Mapping[str, DetectionReport],
    path: str | Path,
    title: str = "Detection AP vs IoU threshold",
) -> Path:
    """AP at each COCO IoU threshold: mask AP solid, bbox AP dashed, one colour per
    configuration. Raises ValueError when no report has per-IoU figures (no GT)."""
    _check(reports, DetectionReport, "reports")
    fig = _figure(6.4, 4.4)
    ax = fig.add_subplot(1, 1, 1)
    drawn = 0
    for k, (label, r) in enumerate(reports.items()):
        colour = _COLOURS[k % len(_COLOURS)]
        for kind, ap, style in (("mask", r.mask, "-"), ("bbox", r.bbox, "--")):
            if ap is None or not ap.ap_per_iou:
                continue
            t = np.array([a for a, _ in ap.ap_per_iou])
            v = np.array([b for _, b in ap.ap_per_iou])
            ax.plot(
                t,
                100.0 * v,
                style,
                marker="o",
                ms=3,
                color=colour,
                label=f"{label} {kind} (AP {100 * ap.ap:.1f})",
            )
            drawn += 1
    if drawn == 0:
        raise ValueError("reports: no per-IoU AP to plot (no ground truth evaluated)")
    _finish(ax, (0.48, 0.97), "IoU threshold", "AP [%]", title)
    ax.legend(loc="lower left", fontsize=8)
    return _save(fig, path)


def plot_per_instrument(
    reports: Mapping[str, PoseReport],
    path: str | Path,
    names: Mapping[int, str] | None = None,
    title: str = "Per instrument",
) -> Path:
    """Grouped bars per object: median ADD(-S) (mm; no bar when nothing was matched) and the
    two recalls (%), one colour per configuration."""
    _check(reports, PoseReport, "reports")
    names = names or {}
    obj_ids = sorted({o for r in reports.values() for o in r.per_object})
    if not obj_ids:
        raise ValueError("reports: no object has targets or estimates")
    fig = _figure(max(6.4, 0.9 * len(obj_ids) + 2.0), 7.2)
    axes = [fig.add_subplot(3, 1, i + 1) for i in range(3)]
    x = np.arange(len(obj_ids), dtype=np.float64)
    width = 0.8 / len(reports)
    for k, (label, r) in enumerate(reports.items()):
        colour = _COLOURS[k % len(_COLOURS)]
        off = x - 0.4 + width * (k + 0.5)
        med = [r.per_object[o].add_s_mm.median if o in r.per_object else math.nan for o in obj_ids]
        rec = [r.per_object[o].recall_add if o in r.per_object else math.nan for o in obj_ids]
        rmd = [r.per_object[o].recall_mm_deg if o in r.per_object else math.nan for o in obj_ids]
        axes[0].bar(off, np.nan_to_num(med, nan=0.0), width, color=colour, label=label)
        axes[1].bar(off, 100.0 * np.nan_to_num(rec, nan=0.0), width, color=colour, label=label)
        axes[2].bar(off, 100.0 * np.nan_to_num(rmd, nan=0.0), width, color=colour, label=label)
    thr = {o: r.per_object[o].add_threshold_mm for r in reports.values() for o in r.per_object}
    axes[0].set_ylabel("median ADD(-S) [mm]")
    axes[0].set_title(title)
    axes[1].set_ylabel("ADD(-S) < 0.1 d [%]")
    axes[2].set_ylabel("5 mm / 5 deg [%]")
    for ax in axes[1:]:
        ax.set_ylim(0.0, 105.0)
    labels = [
        f"{names.get(o, str(o))}\n(0.1d={thr[o]:.1f})"
        if math.isfinite(thr.get(o, math.nan))
        else names.get(o, str(o))
        for o in obj_ids
    ]
    for ax in axes:
        ax.set_xticks(x)
        ax.set_xticklabels(labels if ax is axes[2] else [""] * len(obj_ids), fontsize=7)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    return _save(fig, path)


def write_eval_plots(
    out_dir: str | Path,
    pose_reports: Mapping[str, PoseReport] | None = None,
    detection_reports: Mapping[str, DetectionReport] | None = None,
    names: Mapping[int, str] | None = None,
) -> list[Path]:
    """Write every plot the reports allow into `out_dir`: `add_cdf.png` and
    `per_instrument.png` (pose reports), `ap_vs_iou.png` (detection reports with GT).
    Returns the paths written."""
    out = Path(out_dir)
    paths: list[Path] = []
    if pose_reports:
        paths.append(plot_add_cdf(pose_reports, out / "add_cdf.png"))
        paths.append(plot_per_instrument(pose_reports, out / "per_instrument.png", names))
    if detection_reports and any(
        ap is not None and ap.ap_per_iou
        for r in detection_reports.values()
        for ap in (r.mask, r.bbox)
    ):
        paths.append(plot_ap_vs_iou(detection_reports, out / "ap_vs_iou.png"))
    return paths
