"""A stored rig's calibration state <-> `toolsight.calibration.online.RigCalibration`, and its
public summary (`calibration` of `/v1/rigs/{rig_id}` and of estimate results)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from services.common.codec import RLEPayload, decode_mask, encode_mask
from toolsight.calibration.check import CameraCheck
from toolsight.calibration.corrections import angle_deg, camera_frame_correction, translation_mm
from toolsight.calibration.online import RigCalibration, RigCalibrationConfig
from toolsight.calibration.self_calibration import CalibrationTarget
from toolsight.geometry.camera import Camera
from toolsight.instruments.instrument import Instrument
from toolsight.pose.types import PoseView
from toolsight.render.base import Renderer


def written_cameras(rec: Mapping[str, Any]) -> dict[int, Camera]:
    """cam_id -> the rig's written camera."""
    return {
        int(c["cam_id"]): Camera(
            np.asarray(c["K"], np.float64),
            int(c["width"]),
            int(c["height"]),
            np.asarray(c["T_cam_from_world"], np.float64),
            np.asarray(c.get("dist") or [], np.float64),
        )
        for c in rec["cameras"]
    }


def corrections(rec: Mapping[str, Any]) -> dict[int, np.ndarray]:
    """cam_id -> current world-frame correction E (4, 4)."""
    return {int(c): np.asarray(E, np.float64) for c, E in rec["calibration"]["E"].items()}


def corrected_cameras(rec: Mapping[str, Any]) -> dict[int, Camera]:
    """cam_id -> the written camera with the current correction (`T_written @ E`)."""
    E = corrections(rec)
    out = {}
    for c, cam in written_cameras(rec).items():
        T = cam.T_cam_from_world @ E.get(c, np.eye(4))
        out[c] = Camera(cam.K, cam.width, cam.height, T, cam.dist)
    return out


def _f(v: Any) -> float | None:
    return float(v) if v is not None and np.isfinite(float(v)) else None


def calibration_info(rec: Mapping[str, Any], **extra: Any) -> dict[str, Any]:
    """The public `RigCalibrationInfo` of a stored rig record."""
    cal = rec["calibration"]
    cams = written_cameras(rec)
    E = corrections(rec)
    out = []
    for c, cam in cams.items():
        T = camera_frame_correction(cam.T_cam_from_world, E.get(c, np.eye(4)))
        solved = cal["cameras"].get(str(c), {})
        check = cal["checks"].get(str(c), {})
        out.append(
            {
                "cam_id": c,
                "status": solved.get("status", "initial"),
                "correction_deg": angle_deg(T),
                "correction_mm": translation_mm(T),
                "residual_px": _f(solved.get("residual_px_after")),
                "check_residual_px": _f(check.get("residual_px")),
                "flagged": bool(check.get("flagged", False)),
                "T_true_from_written": T.tolist(),
            }
        )
    return {
        "rig_id": rec["id"],
        "revision": int(rec.get("revision", 0)),
        "frame_sets": int(cal.get("frame_sets", 0)),
        "window": len(cal.get("frames", [])),
        "solves": int(cal.get("solves", 0)),
        "cameras": out,
        "flagged": sorted(int(c) for c in cal.get("flagged", [])),
        "warnings": list(cal.get("warnings", [])),
        **extra,
    }


def _target_to_dict(t: CalibrationTarget, instrument_id: str) -> dict[str, Any]:
    return {
        "frame_set": int(t.frame_set),
        "obj_id": int(t.obj_id),
        "instrument_id": instrument_id,
        "T_world_from_obj": np.asarray(t.T_world_from_obj).tolist(),
        "masks": [{"cam_id": int(v.cam_id), **encode_mask(v.mask).model_dump()} for v in t.views],
    }


def _target_from_dict(
    d: Mapping[str, Any], cams: Mapping[int, Camera], instruments: Mapping[int, Instrument]
) -> CalibrationTarget | None:
    ins = instruments.get(int(d["obj_id"]))
    if ins is None:  # the instrument was deleted: its targets go
        return None
    views = [
        PoseView(
            int(m["cam_id"]),
            cams[int(m["cam_id"])],
            decode_mask(RLEPayload(size=m["size"], counts=m["counts"])),
        )
        for m in d["masks"]
        if int(m["cam_id"]) in cams
    ]
    return CalibrationTarget(
        int(d["frame_set"]),
        int(d["obj_id"]),
        ins.render_key,
        ins.info,
        np.asarray(d["T_world_from_obj"], np.float64),
        views,
    )


def stored_instrument_ids(rec: Mapping[str, Any]) -> list[str]:
    """The instruments the stored targets belong to."""
    return sorted({str(t["instrument_id"]) for f in rec["calibration"]["frames"] for t in f})


def add_frame_set(
    rec: dict[str, Any],
    renderer: Renderer,
    instruments: Mapping[int, Instrument],
    instrument_of: Mapping[int, str],
    targets: Callable[[int, Mapping[int, Camera]], Sequence[CalibrationTarget]],
    checks: Mapping[int, CameraCheck],
    config: RigCalibrationConfig | None = None,
) -> tuple[dict[str, Any], bool, str]:
    """`rec` with one frame set added to its calibration (`RigCalibration.add`): returns (the
    new record, whether the corrections changed, why not).

    Args:
        instruments: obj_id -> instrument (mesh uploaded to `renderer`), for the stored and
            the new targets; instrument_of: obj_id -> instrument id.
        targets: (frame set index, written cameras) -> the frame set's targets (views with the
            written cameras, poses in the corrected world).
        checks: the frame set's calibration check.
        config: window and solver settings (None: the defaults).
    """
    cal = rec["calibration"]
    cams = written_cameras(rec)
    rig = RigCalibration(sorted(cams), config)
    rig.E = {c: E for c, E in corrections(rec).items() if c in cams}
    for c in cams:
        rig.E.setdefault(c, np.eye(4))
    rig.frames = [
        [t for t in (_target_from_dict(d, cams, instruments) for d in f) if t is not None]
        for f in cal["frames"]
    ]
    rig.frames = [f for f in rig.frames if f]
    rig.flagged = {int(c) for c in cal.get("flagged", [])}
    rig.moved = {int(c) for c in cal.get("moved", [])}
    rig.resets = int(cal.get("resets", 0))
    k = int(cal.get("frame_sets", 0))
    new_targets = list(targets(k, cams))
    res = rig.add(renderer, new_targets, {c: v for c, v in checks.items() if c in cams})
    updated = res is not None and res.rounds > 0
    if not new_targets:
        why = "no instrument posed ok in two views: calibration unchanged"
    elif res is None:
        why = f"{len(rig.frames)} of {rig.config.min_frame_sets} frame sets before the first solve"
    elif not updated:
        why = "; ".join(res.warnings) or "input insufficient: calibration unchanged"
    else:
        why = ""
    cal = dict(cal)
    cal["E"] = {str(c): np.asarray(E).tolist() for c, E in rig.E.items()}
    cal["frames"] = [
        [_target_to_dict(t, instrument_of.get(t.obj_id, "")) for t in f] for f in rig.frames
    ]
    cal["flagged"] = sorted(rig.flagged)
    cal["moved"] = sorted(rig.moved)
    cal["resets"] = rig.resets
    cal["frame_sets"] = k + 1
    cal["checks"] = {str(c): v.as_dict() for c, v in checks.items() if c in cams}
    if res is not None:
        cal["warnings"] = list(res.warnings)
    if updated and res is not None:
        cal["solves"] = int(cal.get("solves", 0)) + 1
        cal["cameras"] = {
            str(c): {
                "status": cc.status,
                "residual_px_before": _f(cc.residual_px_before),
                "residual_px_after": _f(cc.residual_px_after),
            }
            for c, cc in res.cameras.items()
        }
    rec = dict(rec)
    rec["calibration"] = cal
    return rec, updated, why
