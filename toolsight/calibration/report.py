"""Text and JSON reports of self-calibration results (and, for synthetic real-rig datasets,
the error of each correction against the injected one)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from toolsight.calibration.corrections import correction_errors
from toolsight.calibration.self_calibration import SelfCalibrationResult
from toolsight.geometry.se3 import inverse


def injected_errors(
    calibration: SelfCalibrationResult, injected: Mapping[int, np.ndarray]
) -> dict[int, tuple[float, float]]:
    """Per camera (deg, mm) error of the corrected extrinsics against the true ones, up to the
    common world motion (gauge); `injected`: cam_id -> `T_written_from_true`."""
    T_true: dict[int, np.ndarray] = {}
    T_corr: dict[int, np.ndarray] = {}
    pivots = []
    for T in calibration.T_world_from_obj:
        pivots.append(T[:3, 3])
    for c, cal in calibration.cameras.items():
        if c not in injected or cal.T_written is None:
            continue
        T_true[c] = inverse(injected[c]) @ cal.T_written
        T_corr[c] = cal.T_written @ cal.E
    pivot = np.mean(pivots, axis=0) if pivots else np.zeros(3)
    return correction_errors(T_true, T_corr, pivot) if T_true else {}


def _injected(dataset_dir: Path | None) -> dict[int, dict[int, np.ndarray]] | None:
    if dataset_dir is None:
        return None
    from toolsight.data.synth.real_rig import read_real_rig

    return read_real_rig(dataset_dir)


def calibrations_to_dict(
    calibrations: Mapping[int, SelfCalibrationResult], dataset_dir: Path | None = None
) -> dict[str, object]:
    """{"recordings": {rec: {"cameras": [...], "warnings": [...], ...}}}; with a real-rig
    dataset (`real_rig.json`) each camera also gets `error_deg` / `error_mm` vs the injected
    error."""
    injected = _injected(dataset_dir)
    recs: dict[str, object] = {}
    for rec, cal in sorted(calibrations.items()):
        errs = injected_errors(cal, injected[rec]) if injected and rec in injected else {}
        cams = []
        for c, cc in sorted(cal.cameras.items()):
            d = cc.as_dict()
            if c in errs:
                d["error_deg"], d["error_mm"] = errs[c]
            cams.append(d)
        recs[str(rec)] = {
            "cameras": cams,
            "rounds": cal.rounds,
            "converged": cal.converged,
            "n_targets": len(cal.T_world_from_obj),
            "warnings": list(cal.warnings),
        }
    return {"recordings": recs}


def format_calibrations(
    calibrations: Mapping[int, SelfCalibrationResult], dataset_dir: Path | None = None
) -> str:
    """One line per recording and camera: correction (deg, mm), residuals before -> after (px),
    and the error vs the injected correction where the dataset records it."""
    data = calibrations_to_dict(calibrations, dataset_dir)
    lines = []
    for rec, r in data["recordings"].items():  # type: ignore[attr-defined]
        lines.append(
            f"recording {rec}: {r['n_targets']} targets, {r['rounds']} rounds"
            + ("" if r["converged"] else " (not converged)")
        )
        for c in r["cameras"]:
            before, after = (
                "n/a" if v is None else f"{v:.2f}"
                for v in (c["residual_px_before"], c["residual_px_after"])
            )
            line = (
                f"  cam {c['cam_id']}: {c['status']:<12} correction {c['angle_deg']:.3f} deg "
                f"{c['translation_mm']:.2f} mm; residual {before} -> {after} px "
                f"({c['n_points']} points, {c['n_targets']} targets)"
            )
            if "error_deg" in c:
                line += f"; vs injected {c['error_deg']:.3f} deg {c['error_mm']:.2f} mm"
            lines.append(line)
        lines += [f"  warning: {w}" for w in r["warnings"]]
    return "\n".join(lines)
