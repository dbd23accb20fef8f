"""The printed table of one frame set's answers, shared by `toolsight demo`/`predict` and the
services demo: one line per instrument found (`ok`), then one line naming those that are not
there (absent: not detected; rejected: posed, not verified)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from toolsight.geometry.se3 import rotation_log

if TYPE_CHECKING:
    from toolsight.predict import SampleResult


@dataclass(frozen=True)
class AnswerRow:
    """One `ok` answer as printed.

    Attributes:
        name: the instrument's name.
        T_world_from_obj: (4, 4) mm.
        views: cameras the pose was fitted in.
        confidence: the verified confidence.
        residual_px: median contour residual over the views (None: not known).
        note: appended to the line (e.g. the tracking path).
    """

    name: str
    T_world_from_obj: np.ndarray
    views: int
    confidence: float
    residual_px: float | None = None
    note: str = ""


def rotation_angle_deg(T: np.ndarray) -> float:
    """Angle of the rotation part of a (4, 4) or (3, 3) transform, degrees (nan if not finite)."""
    R = np.asarray(T, dtype=np.float64)[:3, :3]
    if not np.all(np.isfinite(R)):
        return float("nan")
    return float(np.degrees(np.linalg.norm(rotation_log(R))))


def answer_table_lines(rows: Sequence[AnswerRow], not_ok: Mapping[str, Sequence[str]]) -> list[str]:
    """The table's lines: a header, one line per row, and (when `not_ok`, status -> names, has
    any name) "not in view: N (absent 2: a, b; rejected 1: c)"."""
    lines = [
        f"  {'instrument':<14} {'status':<8} {'t_world (mm)':<28} {'rot (deg)':>9}"
        f"  {'views':>5}  {'residual px':>11}  {'confidence':>10}"
    ]
    for r in rows:
        t = np.asarray(r.T_world_from_obj, dtype=np.float64)[:3, 3]
        res = (
            "n/a"
            if r.residual_px is None or not np.isfinite(r.residual_px)
            else f"{r.residual_px:.2f}"
        )
        lines.append(
            f"  {r.name:<14} {'ok':<8} {t[0]:8.1f} {t[1]:8.1f} {t[2]:8.1f}    "
            f"{rotation_angle_deg(r.T_world_from_obj):9.1f}  {r.views:>5}  {res:>11}  "
            f"{r.confidence:>10.2f}" + (f"  {r.note}" if r.note else "")
        )
    groups = {k: list(v) for k, v in sorted(not_ok.items()) if v}
    if groups:
        n = sum(len(v) for v in groups.values())
        parts = "; ".join(f"{k} {len(v)}: {', '.join(v)}" for k, v in groups.items())
        lines.append(f"  not in view: {n} ({parts})")
    return lines


def sample_answer_lines(s: SampleResult, names: Mapping[int, str]) -> list[str]:
    """The table of one in-process frame set (`toolsight.predict.SampleResult`): its `ok`
    answers with the pose's views and median finite contour residual, the others by status."""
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
    return answer_table_lines(rows, not_ok)
