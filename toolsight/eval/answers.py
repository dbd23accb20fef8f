"""Instrument-level answers: what a user is told per frame set, judged against the ground truth.

A results CSV (BOP19, one row per image of a multi-view sample per reported pose, see
`toolsight.predict.sample_pose_rows`) lists the instruments reported `ok` in each sample. The
rows are grouped by multi-view sample (`multiview_samples(cams, tol_us)`): the rows of one sample
and obj_id are one answer; when a sample has several rows of one obj_id in an image, each image's
rows are ranked by score (then file order) and the k-th of every image form the k-th answer.

- An instrument is **present** in a sample when some camera of it has a GT instance of it with
  visib_fract >= `visib_fract_min` (every instance when the dataset has no scene_gt_info).
- An answer is **right** when the median, over the sample's cameras where its instrument is
  visible (and the answer has a row), of its ADD(-S) against the best-matching visible GT
  instance of that obj_id in the camera is below `add_frac_diameter` x diameter. ADD-S is used
  for objects with symmetries, as in `evaluate_poses`.
- A present (sample, obj_id) pair counts at most one right answer as a true positive (the
  best-scored); further answers for it, and every answer for an instrument that is not present,
  are false.

Figures (per dataset and per obj_id): precision = TP / reported, recall = TP / present (pairs),
F1 = 2 TP / (reported + present), false `ok` per frame set = (reported - TP) / frame sets.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from toolsight.data.bop_types import GtInstance, MultiViewSample
from toolsight.eval.bop_results import PoseEstimate
from toolsight.eval.common import (
    EvalDataset,
    PoseEvalConfig,
    _cams_tuple,
    _Model,
    _model_loader,
    _num,
    _read_estimates,
    _visible_gt,
)
from toolsight.eval.pose_errors import add_or_adds


@dataclass(frozen=True)
class AnswerResult:
    """One reported answer.

    recording, index: its multi-view sample. rank: 0 for the best-scored answer of this obj_id
    in the sample, 1 for the next, ... score: the highest score of its rows.
    n_views: cameras whose ADD(-S) went into the median (the instrument visible, a row given).
    add_s_mm: that median, inf when n_views = 0. present: the instrument is present in the
    sample. right: add_s_mm < add_frac_diameter x diameter. counted: the true positive of its
    (sample, obj_id) pair.
    """

    recording: int
    index: int
    obj_id: int
    rank: int
    score: float
    n_views: int
    add_s_mm: float
    present: bool
    right: bool
    counted: bool


@dataclass(frozen=True)
class AnswerStats:
    """Figures over a set of answers (one object, or all).

    n_sets: frame sets evaluated. n_present: present (frame set, obj_id) pairs. n_reported:
    answers. n_right: right answers. n_tp: right answers counted (at most one per present pair).
    precision = n_tp / n_reported, recall = n_tp / n_present, f1 = 2 n_tp / (n_reported +
    n_present), false_ok_per_set = (n_reported - n_tp) / n_sets; NaN where the divisor is 0.
    """

    n_sets: int
    n_present: int
    n_reported: int
    n_right: int
    n_tp: int
    precision: float
    recall: float
    f1: float
    false_ok_per_set: float

    @classmethod
    def of(cls, n_sets: int, n_present: int, answers: Sequence[AnswerResult]) -> AnswerStats:
        n_rep = len(answers)
        tp = sum(a.counted for a in answers)

        def ratio(num: int, den: int) -> float:
            return num / den if den else math.nan

        return cls(
            n_sets=n_sets,
            n_present=n_present,
            n_reported=n_rep,
            n_right=sum(a.right for a in answers),
            n_tp=tp,
            precision=ratio(tp, n_rep),
            recall=ratio(tp, n_present),
            f1=ratio(2 * tp, n_rep + n_present),
            false_ok_per_set=ratio(n_rep - tp, n_sets),
        )


@dataclass(frozen=True)
class AnswerReport:
    """Result of `evaluate_answers`.

    config: the settings used (its tol_us groups the frame sets). per_object: obj_id ->
    figures (objects present somewhere or reported). answers: every
    answer. missed: (recording, index, obj_id) of the present pairs without a right answer.
    n_rows_outside: CSV rows on images outside the evaluated frame sets.
    """

    config: PoseEvalConfig
    cams: tuple[int, ...] | None
    n_sets: int
    overall: AnswerStats
    per_object: dict[int, AnswerStats]
    answers: tuple[AnswerResult, ...] = field(default_factory=tuple)
    missed: tuple[tuple[int, int, int], ...] = field(default_factory=tuple)
    n_rows_outside: int = 0


def evaluate_answers(
    dataset: EvalDataset,
    estimates: Sequence[PoseEstimate] | str | Path,
    cams: Sequence[int] | None = None,
    config: PoseEvalConfig | None = None,
    tol_us: int | None = None,
    model_points: Mapping[int, np.ndarray] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> AnswerReport:
    """Judge the instruments reported per multi-view sample (protocol: module docstring).

    Args:
        dataset: a `BopMultiViewDataset` (or anything with its `EvalDataset` methods).
        estimates: the reported poses, or the path of a BOP19 results CSV.
        cams: cameras whose multi-view samples are evaluated (None: all).
        config: settings (default `PoseEvalConfig()`): visib_fract_min, add_frac_diameter,
            max_model_points, max_sym_disc_step.
        tol_us: time tolerance of a multi-view sample, microseconds (None: `config.tol_us`;
            given, it replaces `config.tol_us` in the report's config).
        model_points: obj_id -> (N, 3) mm points to use instead of the dataset's PLY vertices.
        progress: called as progress(samples done, samples).
    """
    cfg = config if config is not None else PoseEvalConfig()
    if tol_us is not None:
        cfg = replace(cfg, tol_us=int(tol_us))
    ests = _read_estimates(estimates)
    samples = list(dataset.multiview_samples(cams, tol_us=cfg.tol_us))
    rows, n_outside = _rows_by_sample(ests, samples)
    reported_in: dict[int, set[int]] = {}
    for k, obj_id in rows:
        reported_in.setdefault(k, set()).add(obj_id)

    model = _model_loader(dataset, cfg, model_points)
    answers: list[AnswerResult] = []
    present_pairs: list[tuple[int, int, int]] = []
    missed: list[tuple[int, int, int]] = []
    for k, s in enumerate(samples):
        if progress is not None:
            progress(k, len(samples))
        visible: dict[int, dict[int, list[GtInstance]]] = {
            cam: _visible_gt(dataset, scene_id, im_id, cfg.visib_fract_min)
            for cam, (scene_id, im_id) in s.images.items()
        }
        present = {o for groups in visible.values() for o in groups}
        for obj_id in sorted(present | reported_in.get(k, set())):
            found = _judge_answers(
                s, obj_id, rows.get((k, obj_id), {}), visible, obj_id in present, model, cfg,
                answers,
            )  # fmt: skip
            if obj_id in present:
                present_pairs.append((s.recording, s.index, obj_id))
                if not found:
                    missed.append((s.recording, s.index, obj_id))
    if progress is not None:
        progress(len(samples), len(samples))

    n_sets = len(samples)
    obj_ids = sorted({a.obj_id for a in answers} | {o for _, _, o in present_pairs})
    per_object = {
        o: AnswerStats.of(
            n_sets,
            sum(p[2] == o for p in present_pairs),
            [a for a in answers if a.obj_id == o],
        )
        for o in obj_ids
    }
    return AnswerReport(
        config=cfg,
        cams=_cams_tuple(cams),
        n_sets=n_sets,
        overall=AnswerStats.of(n_sets, len(present_pairs), answers),
        per_object=per_object,
        answers=tuple(answers),
        missed=tuple(missed),
        n_rows_outside=n_outside,
    )


def _rows_by_sample(
    ests: Sequence[PoseEstimate], samples: Sequence[MultiViewSample]
) -> tuple[dict[tuple[int, int], dict[int, list[tuple[int, PoseEstimate]]]], int]:
    """(sample index, obj_id) -> cam_id -> [(file order, estimate)], and how many rows are
    on images outside the samples."""
    where = {ref: (k, cam) for k, s in enumerate(samples) for cam, ref in s.images.items()}
    rows: dict[tuple[int, int], dict[int, list[tuple[int, PoseEstimate]]]] = {}
    n_outside = 0
    for order, e in enumerate(ests):
        loc = where.get((e.scene_id, e.im_id))
        if loc is None:
            n_outside += 1
            continue
        k, cam = loc
        rows.setdefault((k, int(e.obj_id)), {}).setdefault(cam, []).append((order, e))
    return rows, n_outside


def _judge_answers(
    s: MultiViewSample,
    obj_id: int,
    rows: Mapping[int, list[tuple[int, PoseEstimate]]],
    visible: Mapping[int, Mapping[int, list[GtInstance]]],
    present: bool,
    model: Callable[[int], _Model],
    cfg: PoseEvalConfig,
    answers: list[AnswerResult],
) -> bool:
    """Append the answers for `obj_id` in sample `s` (rows: cam_id -> [(order, estimate)]),
    ranked by score; whether one of them is right."""
    per_cam = {
        cam: [e for _, e in sorted(lst, key=lambda oe: (-oe[1].score, oe[0]))]
        for cam, lst in rows.items()
    }
    n_answers = max((len(v) for v in per_cam.values()), default=0)
    found = False
    for rank in range(n_answers):
        mine = {cam: v[rank] for cam, v in per_cam.items() if rank < len(v)}
        errs = []
        for cam, e in sorted(mine.items()):
            gts = visible[cam].get(obj_id, [])
            if gts:
                m = model(obj_id)
                errs.append(
                    min(
                        add_or_adds(e.T_cam_from_obj, g.T_cam_from_obj, m.pts, m.symmetric)
                        for g in gts
                    )
                )
        med = float(np.median(errs)) if errs else math.inf
        right = bool(errs) and med < cfg.add_frac_diameter * model(obj_id).diameter
        counted = right and not found
        found |= right
        answers.append(
            AnswerResult(
                s.recording,
                s.index,
                obj_id,
                rank,
                max(float(e.score) for e in mine.values()),
                len(errs),
                med,
                present,
                right,
                counted,
            )
        )
    return found


# --- output ------------------------------------------------------------------------------------


def format_answers_line(s: AnswerStats) -> str:
    """`answers: precision P recall R F1 F, false ok per frame set X (N present in M frame sets,
    K reported)` ("-" for an undefined figure)."""
    return (
        f"answers: precision {_num(s.precision)} recall {_num(s.recall)} F1 {_num(s.f1)}, "
        f"false ok per frame set {_num(s.false_ok_per_set)} "
        f"({s.n_present} present in {s.n_sets} frame sets, {s.n_reported} reported)"
    )


def format_answers(r: AnswerReport) -> str:
    """The summary line (`format_answers_line`) and a per-object table."""
    cols = [
        ("obj", 7),
        ("present", 8),
        ("reported", 9),
        ("right", 6),
        ("TP", 5),
        ("precision", 10),
        ("recall", 7),
        ("F1", 6),
        ("false ok/set", 13),
    ]
    header = "  ".join(n.rjust(w) for n, w in cols)
    out = [format_answers_line(r.overall)]
    if r.per_object:
        out += [header]
        for o, s in r.per_object.items():
            vals = [
                str(o),
                str(s.n_present),
                str(s.n_reported),
                str(s.n_right),
                str(s.n_tp),
                _num(s.precision, ".3f"),
                _num(s.recall, ".3f"),
                _num(s.f1, ".3f"),
                _num(s.false_ok_per_set, ".3f"),
            ]
            out.append("  ".join(v.rjust(w) for v, (_, w) in zip(vals, cols, strict=True)))
    if r.n_rows_outside:
        out.append(f"note: {r.n_rows_outside} rows outside the evaluated frame sets")
    return "\n".join(out)


def answers_to_dict(r: AnswerReport, include_answers: bool = False) -> dict[str, Any]:
    """The figures of an `AnswerReport` as a dict (not yet JSON-cleaned: see
    `toolsight.eval.evaluate.report_to_dict`); `include_answers` adds every answer and the
    missed pairs."""
    out: dict[str, Any] = {
        "kind": "answers",
        "config": asdict(r.config),
        "cams": r.cams,
        "n_sets": r.n_sets,
        "n_rows_outside": r.n_rows_outside,
        "overall": asdict(r.overall),
        "per_object": {o: asdict(s) for o, s in r.per_object.items()},
    }
    if include_answers:
        out["answers"] = [asdict(a) for a in r.answers]
        out["missed"] = [{"recording": rec, "index": idx, "obj_id": o} for rec, idx, o in r.missed]
    return out


__all__ = [
    "AnswerReport",
    "AnswerResult",
    "AnswerStats",
    "answers_to_dict",
    "evaluate_answers",
    "format_answers",
    "format_answers_line",
]
