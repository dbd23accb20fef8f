"""What the user gets, per dataset and configuration: instrument-level precision / recall / F1
of the `ok` answers, false `ok` per frame set, mask / bbox AP of the detections, and the time
per frame set (issue 14).

Each (dataset, configuration) runs `toolsight.predict.predict_dataset` with the detection
pipeline (`--masks pipeline`), then `toolsight.eval.answers.evaluate_answers` and
`evaluate_detections` on its output. Configurations:

- `pipeline`: the contour fit's own status, proposals' masks (`EstimatorConfig(verify=False)`);
- `verified`: the default `Estimator` (verification, coarse gate, rendered detections);
- `verified_nogate`: the same without the coarse gate;
- `verified_top2`: two instances posed per class (`max_instances_per_class=2`);
- `verified_place1` / `verified_place3` / `verified_noplace`: 1 / 3 / any number of classes
  posed per place instead of the default 2 (`max_classes_per_place`);
- `verified_rel05` / `_rel06` / `_rel07`: a relative score floor of 0.5 (the default) / 0.6 / 0.7;
- `verified_cand1`: only the best coarse candidate refined (no second candidate, no flip).

    nice -n 5 .venv/bin/python benchmarks/answers_table.py --datasets DIR[,DIR...] \
        [--configs pipeline,verified] [--no-depth] [--out benchmarks/results/answers.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from _procs import machine_info

from toolsight.data.bop import BopMultiViewDataset
from toolsight.detection.pipeline import DetectionConfig
from toolsight.estimator import EstimatorConfig
from toolsight.eval.answers import evaluate_answers
from toolsight.eval.evaluate import evaluate_detections
from toolsight.pose.pipeline import CandidateSelection, PipelineConfig
from toolsight.predict import predict_dataset
from toolsight.render import create_renderer

CONFIGS: dict[str, EstimatorConfig] = {
    "pipeline": EstimatorConfig(verify=False),
    "verified": EstimatorConfig(),
    "verified_nogate": EstimatorConfig(coarse_gate=0.0),
    "verified_top2": EstimatorConfig(pipeline=PipelineConfig(max_instances_per_class=2)),
    # classes posed per place (`PipelineConfig.max_classes_per_place`; default 2)
    "verified_place1": EstimatorConfig(pipeline=PipelineConfig(max_classes_per_place=1)),
    "verified_place3": EstimatorConfig(pipeline=PipelineConfig(max_classes_per_place=3)),
    "verified_noplace": EstimatorConfig(pipeline=PipelineConfig(max_classes_per_place=None)),
    # ... and only instances scoring >= this fraction of the frame set's best
    "verified_rel05": EstimatorConfig(pipeline=PipelineConfig(min_relative_score=0.5)),
    "verified_rel06": EstimatorConfig(pipeline=PipelineConfig(min_relative_score=0.6)),
    "verified_rel07": EstimatorConfig(pipeline=PipelineConfig(min_relative_score=0.7)),
    # only the best coarse candidate refined (no second/third candidate, no end-for-end flip)
    "verified_cand1": EstimatorConfig(
        pipeline=PipelineConfig(candidates=CandidateSelection(max_candidates=1, flip_max_views=0))
    ),
}


def run_one(
    root: str, name: str, cfg: EstimatorConfig, renderer: Any, args: argparse.Namespace
) -> dict[str, Any]:
    ds = BopMultiViewDataset(root, "test")
    t0 = time.perf_counter()
    run = predict_dataset(
        ds,
        renderer,
        masks="pipeline",
        use_depth=not args.no_depth,
        config=cfg.pipeline,
        estimator_config=cfg,
        detection_config=DetectionConfig(view_processes=args.view_processes),
        cache_dir=args.cache_dir,
        limit=args.limit,
    )
    wall = time.perf_counter() - t0
    ans = evaluate_answers(ds, run.estimates).overall
    det = evaluate_detections(ds, run.detections)
    return {
        "dataset": root,
        "config": name,
        "frame_sets": len(run.samples),
        "answers": {
            "precision": ans.precision,
            "recall": ans.recall,
            "f1": ans.f1,
            "false_ok_per_set": ans.false_ok_per_set,
            "n_present": ans.n_present,
            "n_reported": ans.n_reported,
            "n_tp": ans.n_tp,
        },
        "mask_ap": det.mask.ap if det.mask is not None else None,
        "mask_ap75": det.mask.ap75 if det.mask is not None else None,
        "bbox_ap": det.bbox.ap,
        "seconds_per_set_median": float(np.median([s.seconds for s in run.samples])),
        "wall_s": wall,
        "poses_per_set": float(np.mean([len(s.poses) for s in run.samples])),
        "refined_per_set": float(
            np.mean([sum(p.n_refined > 0 for p in s.poses) for s in run.samples])
        ),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", required=True)
    ap.add_argument("--configs", default="pipeline,verified")
    ap.add_argument("--no-depth", action="store_true")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--view-processes", type=int, default=1)
    ap.add_argument("--cache-dir", default=".cache/templates")
    ap.add_argument("--out", default="benchmarks/results/answers.json")
    args = ap.parse_args()
    renderer = create_renderer("egl")
    rows = []
    for root in args.datasets.split(","):
        for name in args.configs.split(","):
            row = run_one(root, name, CONFIGS[name], renderer, args)
            a = row["answers"]
            print(
                f"{Path(root).name:<12} {name:<16} F1 {a['f1']:.2f} (P {a['precision']:.2f} "
                f"R {a['recall']:.2f}) false ok/set {a['false_ok_per_set']:.2f}  mask AP "
                f"{row['mask_ap']:.3f} (AP75 {row['mask_ap75']:.3f})  "
                f"{row['seconds_per_set_median']:.2f} s/set  refined/set "
                f"{row['refined_per_set']:.1f}",
                flush=True,
            )
            rows.append(row)
    out = {"machine": machine_info(renderer), "args": vars(args), "rows": rows}
    renderer.release()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
