"""Time per instance of the whole pose stage: `PosePipeline.coarse_instance` +
`refine_instance` (coarse pose + contour refinement, incl. the extra candidates of
`CandidateSelection`), GT modal masks as the 3D instances, on a synthetic tuning dataset.

Reports wall and CPU (process time: this process and its llvmpipe render threads) medians, p90
and means per instance, split into coarse / refine, with the load average before and after;
on a shared machine the CPU time is the figure to compare with the budget (0.5 s with 5 views).
Writes benchmarks/results/pose_instance.json.

    .venv/bin/python benchmarks/bench_pose_instance.py [--dataset DIR | --seed 5] [--cams 0,1,2,3,4]
        [--no-depth] [--limit 10]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from _procs import machine_info, summary_stats

from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import SynthConfig, generate_dataset
from toolsight.pose.pipeline import PipelineConfig, PosePipeline, instances_from_labelled_masks
from toolsight.predict import gt_masks_of_sample, load_dataset_instruments
from toolsight.render import create_renderer

RESULTS = Path(__file__).parent / "results" / "pose_instance.json"


def run(dataset: Path, cams: list[int], use_depth: bool, limit: int | None) -> dict[str, object]:
    ds = BopMultiViewDataset(dataset)
    instruments = load_dataset_instruments(ds)
    diameters = {i.obj_id: i.diameter for i in instruments}
    renderer = create_renderer("egl")
    cfg = PipelineConfig(use_depth=use_depth and ds.has_depth())
    pipe = PosePipeline(instruments, renderer, cfg)
    pipe.prepare()  # per-instrument caches: once at service start, not per instance
    samples = ds.multiview_samples(cams)[:limit]
    rows: list[dict[str, float]] = []
    load_before = os.getloadavg()
    for sample in samples:
        fs = ds.load_frameset(sample, depth=cfg.use_depth)
        masks = gt_masks_of_sample(ds, sample)
        for inst in pipe.select(
            instances_from_labelled_masks(fs, masks, diameters, min_mask_px=cfg.min_mask_px)
        ):
            w0, c0 = time.perf_counter(), time.process_time()
            coarse = pipe.coarse_instance(fs, inst)
            w1, c1 = time.perf_counter(), time.process_time()
            res = pipe.refine_instance(fs, inst, coarse)
            w2, c2 = time.perf_counter(), time.process_time()
            rows.append(
                {
                    "wall_coarse": w1 - w0,
                    "wall_refine": w2 - w1,
                    "wall_total": w2 - w0,
                    "cpu_coarse": c1 - c0,
                    "cpu_refine": c2 - c1,
                    "cpu_total": c2 - c0,
                    "n_refined": float(res.n_refined),
                    "n_views": float(res.n_views),
                }
            )
    machine = machine_info(renderer)
    renderer.release()
    report: dict[str, object] = {
        "dataset": str(dataset),
        "cams": cams,
        "depth": cfg.use_depth,
        "instances": len(rows),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "machine": machine,
        "mean_refinements_per_instance": float(np.mean([r["n_refined"] for r in rows])),
    }
    for k in ("wall_coarse", "wall_refine", "wall_total", "cpu_coarse", "cpu_refine", "cpu_total"):
        report[k + "_s"] = summary_stats([r[k] for r in rows], "median", "p90", "mean", "max")
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", type=Path, help="BOP dataset (default: synthesise one)")
    ap.add_argument("--seed", type=int, default=5, help="tuning seed when synthesising")
    ap.add_argument("--cams", default="0,1,2,3,4")
    ap.add_argument("--no-depth", action="store_true")
    ap.add_argument("--limit", type=int, default=None, help="multi-view samples")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    cams = [int(c) for c in args.cams.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset
        if dataset is None:
            dataset = Path(tmp) / "synth"
            generate_dataset(dataset, SynthConfig(seed=args.seed))  # tuning instruments
        report = run(dataset, cams, not args.no_depth, args.limit)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    w, c = report["wall_total_s"], report["cpu_total_s"]
    assert isinstance(w, dict) and isinstance(c, dict)
    print(
        f"{report['instances']} instances, {len(cams)} views, depth {report['depth']}: "
        f"wall median {w['median']:.3f} s (p90 {w['p90']:.3f}), CPU median {c['median']:.3f} s "
        f"(p90 {c['p90']:.3f}, mean {c['mean']:.3f}); coarse CPU median "
        f"{report['cpu_coarse_s']['median']:.3f} s, refine CPU median "  # type: ignore[index]
        f"{report['cpu_refine_s']['median']:.3f} s; "  # type: ignore[index]
        f"{report['mean_refinements_per_instance']:.2f} refinements/instance; load "
        f"{report['load_average_before'][0]:.1f} -> {report['load_average_after'][0]:.1f}"  # type: ignore[index]
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
