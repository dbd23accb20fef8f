"""The public result of an estimate job, built from the stages' answers: one `InstanceResult`
per full-path instance (its verified pose) and per tracked instrument, one `InstrumentAnswer`
per requested instrument, and in tracking mode the instruments lost."""

from __future__ import annotations

import math
from typing import Any

from services.common.codec import (
    InstancePayload,
    RLEPayload,
    decode_array,
    decode_mask,
)
from services.common.stage_api import CoarseResponse, RefineResponse, VerifyResponse
from services.common.tracks import TrackUpdatePayload
from services.gateway.schemas import (
    RLE,
    InstanceResult,
    InstanceView,
    InstrumentAnswer,
    LostInstrument,
    pose_model,
)
from toolsight.detection.types import Instance3D, Masklet
from toolsight.pose.acceptance import answers as acceptance_answers
from toolsight.pose.types import PoseResult


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None


def _matrix(T: Any) -> list[list[float]] | None:
    """A (4, 4) transform as nested lists; None when absent or not finite."""
    p = pose_model(T) if T is not None else None
    return p.matrix if p is not None else None


def full_result(
    k: int,
    inst: Instance3D,
    p: InstancePayload,
    c: CoarseResponse,
    r: RefineResponse,
    verified: VerifyResponse,
    pose: PoseResult,
    by_obj: dict[int, tuple[str, str]],
    cam_ids: list[int],
) -> InstanceResult:
    """The public result of the full path's instance `k`: the refined pose with its verified
    status and confidence (`pose`, of `verified.poses[k]`); the detection of an `ok` pose in
    each view is its rendered visible mask (`verified.masks[k]`), else the proposals'
    masklet."""
    rendered = {m.cam_id: m.mask for m in verified.masks[k]}
    iid, name = by_obj[inst.obj_id]
    return InstanceResult(
        instance_id=k,
        instrument_id=iid,
        obj_id=inst.obj_id,
        name=name,
        detection_score=float(inst.score),
        score=_num(pose.final_score),
        status=pose.status.value,
        message=pose.message,
        T_world_from_obj=pose_model(pose.T_world_from_obj),
        views=[_full_view(cam, inst, p, pose, rendered) for cam in cam_ids],
        diagnostics=_full_diagnostics(inst, pose, c, r, verified),
        timings_s={k2: float(v) for k2, v in pose.timings_s.items()},
        path="full",
        confidence=_num(pose.confidence),
        expected_error_mm=_num(pose.expected_error_mm),
    )


def _full_view(
    cam: int,
    inst: Instance3D,
    p: InstancePayload,
    pose: PoseResult,
    rendered: dict[int, RLEPayload],
) -> InstanceView:
    """View `cam` of a full-path instance: with `rendered` masks (an ok pose) the detection
    is the pose's rendered mask, else the proposals' masklet."""
    T = pose.T_cam_from_obj.get(cam)
    res = pose.contour_residual_px.get(cam)
    bbox: list[int] | None = None
    rle: RLE | None = None
    if rendered:  # an ok pose: the detection from the pose
        rm = rendered.get(cam)
        if rm is not None:
            bbox = list(Masklet.from_mask(cam, decode_mask(rm)).bbox_xywh)
            rle = RLE(size=rm.size, counts=rm.counts)
    else:
        m = inst.masklets.get(cam)
        mp = next((x for x in p.masklets if x.cam_id == cam), None)
        if m is not None and mp is not None:
            bbox = [int(v) for v in m.bbox_xywh]
            rle = RLE(size=mp.mask.size, counts=mp.mask.counts)
    return InstanceView(
        cam_id=cam,
        T_cam_from_obj=pose_model(T) if T is not None else None,
        bbox_xywh=bbox,
        mask_rle=rle,
        detection_score=float(inst.detection_score(cam)) if rle is not None else None,
        contour_residual_px=_num(res) if res is not None else None,
    )


def _full_diagnostics(
    inst: Instance3D,
    pose: PoseResult,
    c: CoarseResponse,
    r: RefineResponse,
    verified: VerifyResponse,
) -> dict[str, Any]:
    return {
        "coarse_score": _num(pose.coarse_score),
        "score_margin": _num(pose.score_margin),
        "n_views": pose.n_views,
        "center_world_mm": [float(v) for v in inst.center_world],
        "miss_distances_mm": [float(d) for d in inst.miss_distances],
        "coarse_n_views": c.coarse.n_views,
        # the coarse stage's best pose (overlays draw it; mm, 4x4 or None)
        "T_world_from_obj_coarse": _matrix(
            decode_array(c.coarse.T_world_from_obj, "T_world_from_obj")
        ),
        "coarse_candidates": int(len(decode_array(c.coarse.candidate_scores, "candidate_scores"))),
        # the image evidence behind `confidence` (toolsight.pose.verify.PoseEvidence)
        "verification": {k2: _num(v) for k2, v in pose.verification.items()},
        "served_by": {
            "coarse_pose": c.replica,
            "refinement": r.replica,
            "verification": verified.replica,
        },
    }


def tracked_result(
    k: int,
    u: TrackUpdatePayload,
    by_obj: dict[int, tuple[str, str]],
    cam_ids: list[int],
    replica: str,
) -> InstanceResult:
    """The public result of one tracked instrument (no detection: no masks, boxes)."""
    iid, name = by_obj[u.obj_id]
    T = decode_array(u.T_world_from_obj, "T_world_from_obj")
    per_cam = {c.cam_id: decode_array(c.T, "T_cam_from_obj") for c in u.T_cam_from_obj}
    views = []
    for cam in cam_ids:
        T_co = per_cam.get(cam)
        views.append(
            InstanceView(cam_id=cam, T_cam_from_obj=pose_model(T_co) if T_co is not None else None)
        )
    return InstanceResult(
        instance_id=k,
        instrument_id=iid,
        obj_id=u.obj_id,
        name=name,
        detection_score=float(u.confidence),
        score=_num(u.confidence),
        status=u.status,
        message=u.message,
        T_world_from_obj=pose_model(T),
        views=views,
        diagnostics={
            "coverage": _num(u.coverage),
            "matched_fraction": _num(u.matched_fraction),
            "residual_px": _num(u.residual_px),
            "n_views": u.n_views,
            "track_id": u.track_id,
            "served_by": {"refinement": replica},
        },
        timings_s={k2: float(v) for k2, v in u.timings_s.items()},
        path="tracked",
        confidence=float(u.confidence),
    )


def answers(
    obj_ids: list[int],
    poses: list[PoseResult],
    by_obj: dict[int, tuple[str, str]],
    tracked: dict[int, InstanceResult],
) -> list[InstrumentAnswer]:
    """One answer per requested instrument, in `obj_ids` order: `toolsight.pose.acceptance.
    answers` of the verified full-path poses (pose k is `instances[k]`); an instrument the
    tracker kept (tracking mode) is `ok` with the tracker's confidence and its tracked result."""
    out = []
    for a in acceptance_answers(obj_ids, poses):
        iid, name = by_obj[a.obj_id]
        t = tracked.get(a.obj_id)
        if t is not None:
            conf = t.confidence if t.confidence is not None else float("nan")
            out.append(
                InstrumentAnswer(
                    instrument_id=iid,
                    obj_id=a.obj_id,
                    name=name,
                    status="ok",
                    instance_id=t.instance_id,
                    confidence=conf,
                )
            )
            continue
        out.append(
            InstrumentAnswer(
                instrument_id=iid,
                obj_id=a.obj_id,
                name=name,
                status=a.status.value,
                instance_id=a.pose,
                confidence=float(a.confidence),
                reason=a.reason,
            )
        )
    return out


def lost_instruments(
    by_obj: dict[int, tuple[str, str]],
    results: list[InstanceResult],
    lost_updates: dict[int, TrackUpdatePayload],
) -> list[LostInstrument]:
    """Tracking mode: the instruments with no accepted pose in `results`, and why (the
    tracker's reason, then the full path's)."""
    posed = {r.obj_id for r in results if r.status != "rejected" and r.T_world_from_obj}
    lost = []
    for obj_id in sorted(set(by_obj) - posed):
        iid, name = by_obj[obj_id]
        u = lost_updates.get(obj_id)
        why = [f"tracker: {u.message}"] if u is not None else []
        found = next((r for r in results if r.obj_id == obj_id), None)
        why.append(
            "full path: not found"
            if found is None
            else f"full path: {found.status}" + (f" ({found.message})" if found.message else "")
        )
        lost.append(
            LostInstrument(instrument_id=iid, obj_id=obj_id, name=name, message="; ".join(why))
        )
    return lost
