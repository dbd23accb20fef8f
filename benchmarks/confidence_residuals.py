"""Does the reported confidence follow the pose error? (issue 15 item 4, docs/calibration.md)

    python benchmarks/confidence_residuals.py --run DATASET,RESULTS.csv,POSES.json [--run ...] \
        [--tune] [--free 0.3] [--scale 0.5]

Per run (a `toolsight predict --masks gt --out RESULTS.csv --poses-json POSES.json` of
DATASET) and over the evaluated targets with an estimate (`toolsight eval`'s targets): the
Spearman correlation between a confidence and the target's ADD(-S) error, the mean confidence
of targets with ADD(-S) below / above each `--bins LO,HI` pair (default 0.5,1.5 mm), the mean
confidence overall, and the instrument-level `ok` answers'
precision / recall / F1 (`toolsight eval`). Confidences: the
reported one (`confidence`), the image verification's alone (`image_confidence`) and
`reported_confidence(image_confidence, expected_error_mm)` with --free / --scale as
`VerifiedAcceptance.residual = ResidualDiscount(free, scale)` (offline, from the poses JSON).
`--tune` searches (free, scale) over a grid for the best Spearman over the pooled targets of
all runs (clean and real-rig together): give it tuning seeds (< 100) only.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from toolsight.data.bop import BopMultiViewDataset
from toolsight.eval.answers import evaluate_answers
from toolsight.eval.bop_results import PoseEstimate, read_bop_csv
from toolsight.eval.evaluate import evaluate_poses
from toolsight.pose.acceptance import VerifiedAcceptance, reported_confidence
from toolsight.pose.residual_error import ResidualDiscount


@dataclass(frozen=True)
class Row:
    """One evaluated target with an estimate."""

    add_mm: float
    confidence: float
    image_confidence: float
    expected_error_mm: float


@dataclass
class Run:
    name: str
    dataset: BopMultiViewDataset
    estimates: list[PoseEstimate]
    rows: list[Row]
    # (scene_id, im_id, obj_id, rounded reported confidence) -> (image confidence, error)
    by_key: dict[tuple[int, int, int, float], tuple[float, float]]


def _key(scene_id: int, im_id: int, obj_id: int, conf: float) -> tuple[int, int, int, float]:
    return (scene_id, im_id, obj_id, round(conf, 5))


def load_run(spec: str) -> Run:
    ds_path, csv_path, json_path = spec.split(",")
    ds = BopMultiViewDataset(Path(ds_path), "test")
    ests = read_bop_csv(csv_path)
    doc = json.loads(Path(json_path).read_text())
    by_key: dict[tuple[int, int, int, float], tuple[float, float]] = {}
    for s in doc["samples"]:
        for inst in s["instances"]:
            if inst["confidence"] is None or inst["status"] == "rejected":
                continue
            ic = inst.get("image_confidence")
            ic = inst["confidence"] if ic is None else ic
            err = inst.get("expected_error_mm")
            err = math.nan if err is None else err
            for scene_id, im_id in s["images"].values():
                by_key[_key(scene_id, im_id, inst["obj_id"], inst["confidence"])] = (ic, err)
    rep = evaluate_poses(ds, ests)
    rows = []
    for t in rep.targets:
        if t.score is None or not math.isfinite(t.add_s_mm):
            continue
        ic, err = by_key[_key(t.scene_id, t.im_id, t.obj_id, t.score)]
        rows.append(Row(t.add_s_mm, t.score, ic, err))
    return Run(Path(json_path).stem, ds, ests, rows, by_key)


BINS: list[tuple[float, float]] = [(0.5, 1.5)]


def _mean(x: np.ndarray) -> str:
    return f"{float(x.mean()):.3f} (n {x.size})" if x.size else "- (n 0)"


def figures(add: np.ndarray, conf: np.ndarray) -> tuple[float, str]:
    """(Spearman(conf, ADD(-S)), a line: mean conf overall and below / above each of `BINS`)."""
    rho = float(spearmanr(conf, add).statistic) if len(add) > 2 else math.nan
    parts = [f"mean conf {_mean(conf)}"]
    for lo, hi in BINS:
        parts.append(f"<{lo} mm {_mean(conf[add < lo])} >{hi} mm {_mean(conf[add > hi])}")
    return rho, "  ".join(parts)


def rescored(run: Run, free: float, scale: float) -> np.ndarray:
    """The targets' `reported_confidence` with `ResidualDiscount(free, scale)`, from their image
    confidence and expected error."""
    acc = VerifiedAcceptance(residual=ResidualDiscount(free, scale))
    return np.array(
        [reported_confidence(r.image_confidence, r.expected_error_mm, acc) for r in run.rows]
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", action="append", required=True, help="DATASET,RESULTS.csv,POSES.json")
    ap.add_argument("--tune", action="store_true")
    ap.add_argument("--free", type=float, default=0.0)
    ap.add_argument("--scale", type=float, default=math.inf)
    ap.add_argument("--bins", action="append", help="LO,HI mm (repeat; default 0.5,1.5)")
    args = ap.parse_args()
    if args.bins:
        BINS[:] = [(float(a), float(b)) for a, b in (x.split(",") for x in args.bins)]
    runs = [load_run(s) for s in args.run]
    add_all = np.concatenate([[r.add_mm for r in u.rows] for u in runs])
    if args.tune:
        best = (math.inf, 0.0, math.inf)
        for free in (0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.4, 1.6):
            for scale in (0.25, 0.5, 1.0, 2.0, 4.0, math.inf):
                conf = np.concatenate([rescored(u, free, scale) for u in runs])
                rho = figures(add_all, conf)[0]
                print(f"free {free:.1f} scale {scale:.2f}: pooled Spearman {rho:+.3f}")
                if rho < best[0] - 1e-9:
                    best = (rho, free, scale)
        print(f"best: free {best[1]} scale {best[2]} (pooled Spearman {best[0]:+.3f})")
        args.free, args.scale = best[1], best[2]
    if len(runs) > 1:
        for label, conf in (
            (
                "image_confidence",
                np.concatenate([[r.image_confidence for r in u.rows] for u in runs]),
            ),
            ("confidence", np.concatenate([[r.confidence for r in u.rows] for u in runs])),
            (
                f"rescored({args.free}, {args.scale})",
                np.concatenate([rescored(u, args.free, args.scale) for u in runs]),
            ),
        ):
            rho, line = figures(add_all, conf)
            print(f"pooled {label:24s} Spearman {rho:+.3f}  {line}")
    for u in runs:
        add = np.array([r.add_mm for r in u.rows])
        print(
            f"{u.name}: {len(add)} targets, median ADD(-S) {np.median(add):.2f} mm, "
            f"range {add.min():.2f}-{add.max():.2f} mm"
        )
        for label, conf in (
            ("confidence", np.array([r.confidence for r in u.rows])),
            ("image_confidence", np.array([r.image_confidence for r in u.rows])),
            (f"rescored({args.free}, {args.scale})", rescored(u, args.free, args.scale)),
        ):
            rho, line = figures(add, conf)
            print(f"  {label:24s} Spearman {rho:+.3f}  {line}")
        ee = np.array([r.expected_error_mm for r in u.rows])
        fin = np.isfinite(ee)
        print(
            f"  expected_error_mm: median {np.median(ee[fin]):.2f}, Spearman with ADD(-S) "
            f"{float(spearmanr(ee[fin], add[fin]).statistic):+.3f}"
        )
        a = evaluate_answers(u.dataset, u.estimates).overall
        print(
            f"  answers: precision {a.precision:.3f} recall {a.recall:.3f} F1 {a.f1:.3f} "
            f"({a.n_reported} ok, {a.n_tp} right)"
        )


if __name__ == "__main__":
    main()
