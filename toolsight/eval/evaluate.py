"""Dataset-level evaluation: poses (ADD(-S), Δt, ΔR, recalls) and detections (mask / bbox AP).

The images evaluated are those of the dataset's multi-view samples for the chosen cameras.

Pose protocol: every GT instance with `visib_fract >= visib_fract_min` (all instances when the
dataset has no `scene_gt_info`) is a target. Per (image, obj_id) with k targets, the k estimates
with the highest scores are matched to them greedily by ADD(-S) (k = 1 in MVPSP-style data: the
best-scored estimate). A target without an estimate counts as a failure in the recalls and as
"missing"; it is left out of the error statistics. Recalls are over all targets: ADD(-S) below
`add_frac_diameter` x diameter, and the symmetry-aware 5 mm / 5° test. ΔR is symmetry-aware, Δt is
the plain translation distance, ADD-S is used for objects with symmetries.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from toolsight.data.bop_reader import DEFAULT_TOL_US
from toolsight.data.bop_types import GtInstance
from toolsight.eval.bop_results import PoseEstimate
from toolsight.eval.coco_results import Detection, bbox_from_mask, read_coco_json
from toolsight.eval.common import (
    EvalDataset,
    PoseEvalConfig,
    _cams_tuple,
    _Model,
    _model_loader,
    _num,
    _read_estimates,
    _visible_gt,
    load_model_points,
)
from toolsight.eval.detection_ap import APResult, GtObject, detection_ap
from toolsight.eval.pose_errors import (
    add_or_adds,
    rotation_error_deg,
    translation_error,
    within_mm_deg,
)

if TYPE_CHECKING:
    from toolsight.eval.answers import AnswerReport


# --- model points ------------------------------------------------------------------------------


# --- records -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ErrorStats:
    """mean, std (population), median of n values; NaN when n = 0."""

    mean: float
    std: float
    median: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float]) -> ErrorStats:
        a = np.asarray(values, dtype=np.float64)
        if a.size == 0:
            return cls(math.nan, math.nan, math.nan, 0)
        return cls(float(a.mean()), float(a.std()), float(np.median(a)), int(a.size))


@dataclass(frozen=True)
class TargetResult:
    """One pose target and its matched estimate.

    add_s_mm, dt_mm, dr_deg: ADD(-S), Δt (mm), symmetry-aware ΔR (deg); inf when missing.
    score: the matched estimate's score, None when missing.
    """

    scene_id: int
    im_id: int
    obj_id: int
    gt_idx: int
    visib_fract: float | None
    score: float | None
    add_s_mm: float
    dt_mm: float
    dr_deg: float
    ok_add: bool
    ok_mm_deg: bool

    @property
    def missing(self) -> bool:
        return self.score is None


@dataclass(frozen=True)
class PoseStats:
    """Figures over a set of targets (one object, or all).

    n_targets: targets. n_estimates: estimates submitted on the evaluated images (for these
    objects). n_missing: targets without an estimate. add_s_mm / dt_mm / dr_deg: statistics over
    the matched targets. recall_add: fraction of targets with ADD(-S) < add_threshold_mm
    (per object: add_frac_diameter x diameter; overall: each target's own threshold, and
    add_threshold_mm is NaN). recall_mm_deg: fraction passing the n mm / n° test. Recalls are NaN
    without targets.
    """

    n_targets: int
    n_estimates: int
    n_missing: int
    add_s_mm: ErrorStats
    dt_mm: ErrorStats
    dr_deg: ErrorStats
    recall_add: float
    recall_mm_deg: float
    add_threshold_mm: float = math.nan


@dataclass(frozen=True)
class PoseReport:
    """Result of `evaluate_poses`. per_object: obj_id -> figures; targets: every target."""

    config: PoseEvalConfig
    cams: tuple[int, ...] | None
    n_images: int
    per_object: dict[int, PoseStats]
    overall: PoseStats
    targets: tuple[TargetResult, ...] = field(default_factory=tuple)
    n_estimates_outside: int = 0


@dataclass(frozen=True)
class DetectionReport:
    """Result of `evaluate_detections`.

    mask: mask AP (None when GT modal masks or detection masks are missing; `notes` says which).
    bbox: amodal bbox AP. n_detections_outside: detections on images not evaluated.
    """

    cams: tuple[int, ...] | None
    n_images: int
    visib_fract_min: float
    mask: APResult | None
    bbox: APResult
    n_detections_outside: int = 0
    notes: tuple[str, ...] = ()


# --- helpers -----------------------------------------------------------------------------------


def _eval_images(
    dataset: EvalDataset, cams: Sequence[int] | None, tol_us: int
) -> list[tuple[int, int]]:
    samples = dataset.multiview_samples(cams, tol_us=tol_us)
    return sorted({ref for s in samples for ref in s.images.values()})


def _pose_stats(
    rows: Sequence[TargetResult], n_estimates: int, add_threshold_mm: float
) -> PoseStats:
    found = [r for r in rows if not r.missing]
    n = len(rows)
    return PoseStats(
        n_targets=n,
        n_estimates=n_estimates,
        n_missing=n - len(found),
        add_s_mm=ErrorStats.of([r.add_s_mm for r in found]),
        dt_mm=ErrorStats.of([r.dt_mm for r in found]),
        dr_deg=ErrorStats.of([r.dr_deg for r in found]),
        recall_add=sum(r.ok_add for r in rows) / n if n else math.nan,
        recall_mm_deg=sum(r.ok_mm_deg for r in rows) / n if n else math.nan,
        add_threshold_mm=add_threshold_mm,
    )


# --- poses -------------------------------------------------------------------------------------


def evaluate_poses(
    dataset: EvalDataset,
    results: Sequence[PoseEstimate] | str | Path,
    cams: Sequence[int] | None = None,
    config: PoseEvalConfig | None = None,
    model_points: Mapping[int, np.ndarray] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> PoseReport:
    """Evaluate pose estimates against the dataset's ground truth (protocol: module docstring).

    Args:
        dataset: a `BopMultiViewDataset` (or anything with its `EvalDataset` methods).
        results: estimates, or the path of a BOP19 results CSV.
        cams: cameras whose multi-view samples are evaluated (None: all).
        config: settings (default `PoseEvalConfig()`).
        model_points: obj_id -> (N, 3) mm points to use instead of the dataset's PLY vertices.
        progress: called as progress(images done, images) as the images are evaluated.
    """
    cfg = config if config is not None else PoseEvalConfig()
    ests = _read_estimates(results)
    images = _eval_images(dataset, cams, cfg.tol_us)
    image_set = set(images)

    by_key, n_est_obj, n_outside = _estimates_by_image(ests, image_set)
    infos = dataset.models_info()
    model = _model_loader(dataset, cfg, model_points)

    rows: list[TargetResult] = []
    for n_done, (scene_id, im_id) in enumerate(images, start=1):
        if progress is not None:
            progress(n_done - 1, len(images))
        groups = _visible_gt(dataset, scene_id, im_id, cfg.visib_fract_min)
        for obj_id in sorted(groups):
            tgts = groups[obj_id]
            cands = sorted(by_key.get((scene_id, im_id, obj_id), []), key=lambda e: -e.score)
            cands = cands[: len(tgts)]
            match: dict[int, int] = {}  # target index -> estimate index
            err = np.zeros((0, len(tgts)))
            if cands:  # models are loaded only when something is matched
                err, match = _greedy_match(cands, tgts, model(obj_id))
            rows += _target_rows(scene_id, im_id, obj_id, tgts, cands, err, match, model, cfg)

    if progress is not None:
        progress(len(images), len(images))
    obj_ids = sorted({r.obj_id for r in rows} | set(n_est_obj))
    per_object = {}
    for o in obj_ids:
        thr = cfg.add_frac_diameter * float(infos[o].diameter) if o in infos else math.nan
        per_object[o] = _pose_stats([r for r in rows if r.obj_id == o], n_est_obj.get(o, 0), thr)
    return PoseReport(
        config=cfg,
        cams=_cams_tuple(cams),
        n_images=len(images),
        per_object=per_object,
        overall=_pose_stats(rows, sum(n_est_obj.values()), math.nan),
        targets=tuple(rows),
        n_estimates_outside=n_outside,
    )


def _estimates_by_image(
    ests: Sequence[PoseEstimate], image_set: set[tuple[int, int]]
) -> tuple[dict[tuple[int, int, int], list[PoseEstimate]], dict[int, int], int]:
    """(scene_id, im_id, obj_id) -> the estimates on the evaluated images, estimates per
    obj_id there, and how many estimates are on other images."""
    by_key: dict[tuple[int, int, int], list[PoseEstimate]] = {}
    n_est_obj: dict[int, int] = {}
    n_outside = 0
    for e in ests:
        if (e.scene_id, e.im_id) not in image_set:
            n_outside += 1
            continue
        by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
        n_est_obj[e.obj_id] = n_est_obj.get(e.obj_id, 0) + 1
    return by_key, n_est_obj, n_outside


def _greedy_match(
    cands: Sequence[PoseEstimate], tgts: Sequence[GtInstance], m: _Model
) -> tuple[np.ndarray, dict[int, int]]:
    """ADD(-S) (estimates x targets), mm, and the greedy one-to-one matching, smallest ADD(-S)
    first: target index -> estimate index."""
    err = np.array(
        [
            [add_or_adds(e.T_cam_from_obj, g.T_cam_from_obj, m.pts, m.symmetric) for g in tgts]
            for e in cands
        ]
    )
    match: dict[int, int] = {}
    free = np.ones_like(err, dtype=bool)
    for _ in range(min(len(cands), len(tgts))):  # greedy, smallest ADD(-S) first
        masked = np.where(free, err, np.inf)
        bi, bj = (int(v) for v in np.unravel_index(int(np.argmin(masked)), err.shape))
        match[bj] = bi
        free[bi, :] = False
        free[:, bj] = False
    return err, match


def _target_rows(
    scene_id: int,
    im_id: int,
    obj_id: int,
    tgts: Sequence[GtInstance],
    cands: Sequence[PoseEstimate],
    err: np.ndarray,
    match: Mapping[int, int],
    model: Callable[[int], _Model],
    cfg: PoseEvalConfig,
) -> list[TargetResult]:
    """One row per target of `obj_id` in the image: its matched estimate's errors, or missing."""
    rows = []
    for j, g in enumerate(tgts):
        vf = g.info.visib_fract if g.info is not None else None
        if j not in match:
            inf = math.inf
            rows.append(
                TargetResult(
                    scene_id, im_id, obj_id, g.gt_idx, vf, None, inf, inf, inf, False, False
                )
            )
            continue
        m = model(obj_id)
        e = cands[match[j]]
        a = float(err[match[j], j])
        rows.append(
            TargetResult(
                scene_id,
                im_id,
                obj_id,
                g.gt_idx,
                vf,
                float(e.score),
                a,
                translation_error(e.T_cam_from_obj, g.T_cam_from_obj),
                rotation_error_deg(e.T_cam_from_obj, g.T_cam_from_obj, m.syms),
                a < cfg.add_frac_diameter * m.diameter,
                within_mm_deg(e.T_cam_from_obj, g.T_cam_from_obj, m.syms, cfg.max_mm, cfg.max_deg),
            )
        )
    return rows


# --- detections --------------------------------------------------------------------------------


def _gt_box(
    dataset: EvalDataset, scene_id: int, im_id: int, g: GtInstance
) -> tuple[float, float, float, float]:
    """The GT's amodal box [x, y, w, h]: gt_info's `bbox_obj`, else the amodal mask's."""
    if g.info is not None:
        x, y, w, h = (float(v) for v in g.info.bbox_obj)
        return (x, y, max(w, 0.0), max(h, 0.0))
    amodal = dataset.load_mask(scene_id, im_id, g.gt_idx, visible=False)
    if amodal is None:
        raise ValueError(
            f"image ({scene_id}, {im_id}) gt {g.gt_idx}: no scene_gt_info entry and "
            "no amodal mask (mask/) to take the GT box from"
        )
    return bbox_from_mask(amodal)


def evaluate_detections(
    dataset: EvalDataset,
    detections: Sequence[Detection] | str | Path,
    cams: Sequence[int] | None = None,
    visib_fract_min: float = 0.1,
    tol_us: int = DEFAULT_TOL_US,
    progress: Callable[[int, int], None] | None = None,
) -> DetectionReport:
    """Mask and bbox AP (BOP22 conventions, `detection_ap`) on the images of the multi-view
    samples for `cams`.

    GT: modal masks from `mask_visib`, amodal boxes from `scene_gt_info` `bbox_obj` (computed
    from the amodal mask when the dataset has no gt_info), `visib_fract` from gt_info (no GT is
    ignored without it). `detections`: a list, or the path of a BOP22 COCO results JSON.
    `progress`: called as progress(images done, images) while the GT is read.
    """
    dets = read_coco_json(detections) if isinstance(detections, str | Path) else list(detections)
    images = _eval_images(dataset, cams, tol_us)
    image_set = set(images)
    n_outside = sum((d.scene_id, d.im_id) not in image_set for d in dets)
    notes: list[str] = []
    gts: dict[tuple[int, int], list[GtObject]] = {}
    masks_complete = True
    any_without_info = False
    for n_done, (scene_id, im_id) in enumerate(images, start=1):
        if progress is not None:
            progress(n_done - 1, len(images))
        objs: list[GtObject] = []
        for g in dataset.gt(scene_id, im_id):
            visib = dataset.load_mask(scene_id, im_id, g.gt_idx, visible=True)
            bbox = _gt_box(dataset, scene_id, im_id, g)
            if visib is None and masks_complete:
                masks_complete = False
                notes.append(
                    f"mask AP not computed: no modal mask (mask_visib/) for image "
                    f"({scene_id}, {im_id}) gt {g.gt_idx}"
                )
            vf = g.info.visib_fract if g.info is not None else None
            any_without_info |= vf is None
            objs.append(GtObject(int(g.obj_id), bbox, visib, vf))
        gts[(scene_id, im_id)] = objs
    if progress is not None:
        progress(len(images), len(images))
    if any_without_info:
        notes.append("no visib_fract for some GT (no scene_gt_info): those are never ignored")
    no_mask = [d for d in dets if d.rle is None and (d.scene_id, d.im_id) in image_set]
    if no_mask:
        masks_complete = False
        notes.append(f"mask AP not computed: {len(no_mask)} detections have no segmentation")
    mask_ap = detection_ap(gts, dets, "segm", visib_fract_min) if masks_complete else None
    bbox_ap = detection_ap(gts, dets, "bbox", visib_fract_min)
    return DetectionReport(
        cams=_cams_tuple(cams),
        n_images=len(images),
        visib_fract_min=visib_fract_min,
        mask=mask_ap,
        bbox=bbox_ap,
        n_detections_outside=n_outside,
        notes=tuple(notes),
    )


# --- output ------------------------------------------------------------------------------------


def _pm(s: ErrorStats) -> str:
    return f"{_num(s.mean)} +- {_num(s.std)}" if s.n else "-"


def _format_pose(r: PoseReport) -> str:
    c = r.config
    cams = "all" if r.cams is None else ",".join(str(x) for x in r.cams)
    head = (
        f"Pose evaluation: {r.n_images} images (cams {cams}), {r.overall.n_targets} targets "
        f"(visib_fract >= {c.visib_fract_min:g}), {r.overall.n_estimates} estimates"
        + (
            f", {r.n_estimates_outside} estimates outside the evaluated images"
            if r.n_estimates_outside
            else ""
        )
    )
    cols = [
        ("obj", 5),
        ("targets", 8),
        ("est", 6),
        ("missing", 8),
        ("ADD(-S) mm", 18),
        ("med", 8),
        ("dt mm", 18),
        ("med", 8),
        ("dR deg", 18),
        ("med", 8),
        (f"ADD<{c.add_frac_diameter:g}d", 9),
        (f"{c.max_mm:g}mm/{c.max_deg:g}deg", 10),
    ]

    def line(name: str, s: PoseStats) -> str:
        vals = [
            name,
            str(s.n_targets),
            str(s.n_estimates),
            str(s.n_missing),
            _pm(s.add_s_mm),
            _num(s.add_s_mm.median),
            _pm(s.dt_mm),
            _num(s.dt_mm.median),
            _pm(s.dr_deg),
            _num(s.dr_deg.median),
            _num(s.recall_add, ".3f"),
            _num(s.recall_mm_deg, ".3f"),
        ]
        return "  ".join(v.rjust(w) for v, (_, w) in zip(vals, cols, strict=True))

    header = "  ".join(n.rjust(w) for n, w in cols)
    out = [head, header, "-" * len(header)]
    out += [line(str(o), s) for o, s in r.per_object.items()]
    out += ["-" * len(header), line("all", r.overall)]
    return "\n".join(out)


def _format_detection(r: DetectionReport) -> str:
    cams = "all" if r.cams is None else ",".join(str(x) for x in r.cams)
    head = (
        f"Detection evaluation: {r.n_images} images (cams {cams}), {r.bbox.n_gt} GT "
        f"(+{r.bbox.n_ignored} ignored, visib_fract < {r.visib_fract_min:g}), "
        f"{r.bbox.n_detections} detections"
    )
    cols = [("", 6), ("AP", 7), ("AP50", 7), ("AP75", 7), ("AR", 7)]
    header = "  ".join(n.rjust(w) for n, w in cols)
    out = [head, header, "-" * len(header)]
    results = [("mask", r.mask), ("bbox", r.bbox)]
    for name, ap in results:
        if ap is None:
            out.append(f"{name.rjust(6)}  {'n/a'.rjust(7)}")
            continue
        vals = [name, _num(ap.ap, ".3f"), _num(ap.ap50, ".3f"), _num(ap.ap75, ".3f")]
        vals.append(_num(ap.ar, ".3f"))
        out.append("  ".join(v.rjust(w) for v, (_, w) in zip(vals, cols, strict=True)))
    obj_ids = sorted(r.bbox.per_class_ap)
    if obj_ids:
        out += ["", "per object AP:  obj    mask    bbox"]
        for o in obj_ids:
            m = r.mask.per_class_ap.get(o) if r.mask is not None else None
            out.append(
                f"{'':15} {str(o).rjust(4)}  {_num(m, '.3f').rjust(6)}  "
                f"{_num(r.bbox.per_class_ap[o], '.3f').rjust(6)}"
            )
    out += [f"note: {n}" for n in r.notes]
    return "\n".join(out)


_REPORT_TYPES = "a PoseReport, DetectionReport or AnswerReport"


def format_report(report: PoseReport | DetectionReport | AnswerReport) -> str:
    """A plain-text table of a pose, detection or answer (`toolsight.eval.answers`) report."""
    from toolsight.eval.answers import AnswerReport, format_answers

    if isinstance(report, PoseReport):
        return _format_pose(report)
    if isinstance(report, DetectionReport):
        return _format_detection(report)
    if isinstance(report, AnswerReport):
        return format_answers(report)
    raise ValueError(f"report must be {_REPORT_TYPES}, got {type(report).__name__}")


def _clean(v: Any) -> Any:
    """NaN / inf -> None, tuples -> lists, int dict keys -> str (JSON)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, np.generic):
        return _clean(v.item())
    return v


def report_to_dict(
    report: PoseReport | DetectionReport | AnswerReport, include_targets: bool = False
) -> dict[str, Any]:
    """JSON-ready dict with the figures of `format_report` (NaN / inf as null). For a pose
    report, `include_targets` adds the per-target list; for an answer report, the list of
    answers and of the missed (recording, index, obj_id) pairs."""
    from toolsight.eval.answers import AnswerReport, answers_to_dict

    if isinstance(report, PoseReport):
        out: dict[str, Any] = {
            "kind": "pose",
            "config": asdict(report.config),
            "cams": report.cams,
            "n_images": report.n_images,
            "n_estimates_outside": report.n_estimates_outside,
            "overall": asdict(report.overall),
            "per_object": {o: asdict(s) for o, s in report.per_object.items()},
        }
        if include_targets:
            out["targets"] = [asdict(t) | {"missing": t.missing} for t in report.targets]
    elif isinstance(report, DetectionReport):
        out = {
            "kind": "detection",
            "cams": report.cams,
            "n_images": report.n_images,
            "visib_fract_min": report.visib_fract_min,
            "n_detections_outside": report.n_detections_outside,
            "mask": None if report.mask is None else asdict(report.mask),
            "bbox": asdict(report.bbox),
            "notes": list(report.notes),
        }
    elif isinstance(report, AnswerReport):
        out = answers_to_dict(report, include_targets)
    else:
        raise ValueError(f"report must be {_REPORT_TYPES}, got {type(report).__name__}")
    cleaned: dict[str, Any] = _clean(out)
    return cleaned


def report_to_json(
    report: PoseReport | DetectionReport | AnswerReport,
    include_targets: bool = False,
    indent: int | None = 2,
) -> str:
    """`report_to_dict` as strict JSON text (no NaN)."""
    return json.dumps(report_to_dict(report, include_targets), indent=indent, allow_nan=False)


__all__ = [
    "DEFAULT_TOL_US",
    "DetectionReport",
    "ErrorStats",
    "EvalDataset",
    "PoseEvalConfig",
    "PoseReport",
    "PoseStats",
    "TargetResult",
    "evaluate_detections",
    "evaluate_poses",
    "format_report",
    "load_model_points",
    "report_to_dict",
    "report_to_json",
]
