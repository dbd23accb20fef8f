"""Detection table (issue 3, after the paper's detection table) on synthetic BOP datasets.

For every multi-view sample of a dataset the `Detector` (toolsight.detection.pipeline) runs the
classical proposals once per view; the same proposals are then scored two ways:

- "classical": CNOS scoring against the rendered templates (`Detector.detect_view` minus the
  proposal call, i.e. `score_view` with the detector's descriptor, bank and scoring config);
- "oracle": each masklet's score is its IoU with the best GT modal mask of its image and its
  class that GT's obj_id (`toolsight.detection.oracle`), followed by the same per-class NMS.

and turned into detections two ways, for the views {0..4} ("5 views") and {1, 2} ("2 views"):

- "single-view": every kept per-view masklet is a detection of its best class with its score;
- "multi-view": the 3D instances of `Detector.associate_views` on those views, each supporting
  masklet a detection of the instance's class scored by `Instance3D.detection_score` (as
  `toolsight.estimator.proposal_masks`: under `ROBUST` its own S_c times the pooled
  class evidence of its co-members relative to its own (`AssociationConfig.member_blend` /
  `member_promote`; oracle masklets carry no class evidence and are not pooled) times
  support(k)).
  `--ab-own-score` adds rows "multi:own" with members scored by their own S_c only, on the same
  proposals and scores. Masklets that join no multi-view cluster are
  kept as single-view instances with a down-weighted score (the association's monocular
  fallback, `AssociationConfig.monocular` with `rescore="support"`: S_c^2 * monocular_factor);
  a masklet whose best class differs from the class of the cluster it joined is also kept as a
  detection of its own best class with that down-weighted score (`--keep-own-class`).

Mask AP and bbox AP come from `toolsight.eval.evaluate.evaluate_detections` on the images of the
views used (BOP22: GTs with visib_fract < 0.1 ignored).

Usage:

    .venv/bin/python benchmarks/detection_table.py --dataset normal=/tmp/det/ho_n \
        --dataset hard=/tmp/det/ho_h --out benchmarks/results/detection_heldout.json

Speed (`--speed N`): `Detector.detect` (proposals + scoring + association) on the first N
5-view frame sets with only 3 instruments registered (the dataset's first three obj_ids), wall
and process CPU time per frame set.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from _procs import machine_info, proc_cpu_s

from toolsight.data.bop import BopMultiViewDataset, MultiViewSample
from toolsight.data.frameset import FrameSet
from toolsight.detection.association import AssociationConfig, associate
from toolsight.detection.oracle import oracle_scores
from toolsight.detection.pipeline import DetectionConfig, Detector
from toolsight.detection.scoring import nms, score_view
from toolsight.detection.types import Instance3D, Masklet
from toolsight.eval.coco_results import Detection, bbox_from_mask
from toolsight.eval.evaluate import evaluate_detections
from toolsight.predict import gt_masks_of_sample, load_dataset_instruments
from toolsight.render import create_renderer

VIEW_SETS: dict[str, tuple[int, ...]] = {"5": (0, 1, 2, 3, 4), "2": (1, 2)}
SCORINGS = ("classical", "oracle")


def _copy_masklets(ms: Sequence[Masklet]) -> list[Masklet]:
    return [Masklet(m.cam_id, m.mask, m.bbox_xywh, m.score, {}) for m in ms]


def _oracle_view(
    proposals: Sequence[Masklet], gts: dict[int, np.ndarray], nms_iou: float | None
) -> list[Masklet]:
    """Oracle-scored masklets of one view after per-class mask NMS, best first."""
    ids = sorted(gts)
    scored = oracle_scores(_copy_masklets(proposals), [gts[o] for o in ids], ids)
    if nms_iou is None:
        return scored
    out: list[Masklet] = []
    for o in ids:
        ms = [m for m in scored if o in m.class_scores]
        if ms:
            sc = np.array([m.class_scores[o] for m in ms])
            out.extend(ms[k] for k in nms(ms, sc, nms_iou, "mask"))
    out.sort(key=lambda m: -max(m.class_scores.values()))
    return out


def _det(sample: MultiViewSample, m: Masklet, obj_id: int, score: float) -> Detection:
    scene_id, im_id = sample.images[m.cam_id]
    return Detection(scene_id, im_id, obj_id, float(score), bbox_from_mask(m.mask), m.mask)


def single_view_detections(
    sample: MultiViewSample, scored: dict[int, list[Masklet]], cams: Sequence[int]
) -> list[Detection]:
    out = []
    for c in cams:
        for m in scored.get(c, []):
            best = m.best_class
            if best is not None:
                out.append(_det(sample, m, best[0], best[1]))
    return out


def multi_view_detections(
    sample: MultiViewSample,
    instances: Sequence[Instance3D],
    factor: float,
    keep_own_class: bool,
) -> list[Detection]:
    out = []
    for inst in instances:
        for cam, m in inst.masklets.items():
            sc = inst.detection_score(cam)
            out.append(_det(sample, m, inst.obj_id, sc))
            best = m.best_class
            if keep_own_class and best is not None and best[0] != inst.obj_id:
                out.append(_det(sample, m, best[0], best[1] * factor))
    return out


def run_dataset(
    root: Path,
    use_depth: bool,
    config: DetectionConfig,
    cache_dir: Path | None,
    limit: int | None,
    keep_own_class: bool,
    alternatives: dict[str, AssociationConfig] | None = None,
) -> dict[str, object]:
    """Rows "{views}/{scoring}/single", ".../multi" and, for each named alternative association
    config, ".../multi:{name}" (same proposals and scores, A/B within one run)."""
    ds = BopMultiViewDataset(root)
    renderer = create_renderer("egl")
    try:
        t0 = time.perf_counter()
        det = Detector(
            load_dataset_instruments(ds),
            renderer,
            replace(config, use_depth=use_depth),
            cache_dir=cache_dir,
        )
        t_reg = time.perf_counter() - t0
    finally:
        renderer.release()
    samples = ds.multiview_samples(list(VIEW_SETS["5"]))
    if limit is not None:
        samples = samples[:limit]
    dets: dict[str, list[Detection]] = {}
    misses: dict[str, list[float]] = {}
    n_inst: dict[str, int] = {}
    t_prop: list[float] = []
    t_score: list[float] = []
    t_assoc: list[float] = []
    factor = config.association.member_factor or config.association.monocular_factor
    for sample in samples:
        fs = ds.load_frameset(sample, depth=use_depth)
        gts = gt_masks_of_sample(ds, sample)
        scored: dict[str, dict[int, list[Masklet]]] = {s: {} for s in SCORINGS}
        for view in fs.views:
            ta = time.perf_counter()
            proposals = det.proposer.propose(view)
            tb = time.perf_counter()
            scored["classical"][view.cam_id] = score_view(
                _copy_masklets(proposals), view, det.descriptor, det.bank, config.scoring
            )
            t_prop.append(tb - ta)
            t_score.append(time.perf_counter() - tb)
            view_gts = {o: cams[view.cam_id] for o, cams in gts.items() if view.cam_id in cams}
            scored["oracle"][view.cam_id] = _oracle_view(
                proposals, view_gts, config.scoring.nms_iou
            )
        for vname, cams in VIEW_SETS.items():
            sub = FrameSet([v for v in fs.views if v.cam_id in cams])
            for s in SCORINGS:
                per_view = {c: scored[s][c] for c in cams if c in scored[s]}
                key = f"{vname}/{s}"
                dets.setdefault(f"{key}/single", []).extend(
                    single_view_detections(sample, per_view, cams)
                )
                ta = time.perf_counter()
                instances = det.associate_views(per_view, sub)
                if vname == "5" and s == "classical":
                    t_assoc.append(time.perf_counter() - ta)
                dets.setdefault(f"{key}/multi", []).extend(
                    multi_view_detections(sample, instances, factor, keep_own_class)
                )
                for alt, acfg in (alternatives or {}).items():
                    alt_inst = associate(
                        [m for ms in per_view.values() for m in ms],
                        {v.cam_id: v.camera for v in sub.views},
                        det.diameters,
                        acfg,
                        depths={v.cam_id: v.depth if use_depth else None for v in sub.views},
                        lengths_mm=det.lengths,
                    )
                    dets.setdefault(f"{key}/multi:{alt}", []).extend(
                        multi_view_detections(sample, alt_inst, factor, keep_own_class)
                    )
                misses.setdefault(key, []).extend(
                    x for inst in instances for x in inst.miss_distances
                )
                n_inst[key] = n_inst.get(key, 0) + len(instances)
    rows: dict[str, dict[str, float]] = {}
    for key, d in dets.items():
        vname = key.split("/")[0]
        rep = evaluate_detections(ds, d, cams=list(VIEW_SETS[vname]))
        rows[key] = {
            "mask_ap": float(rep.mask.ap) if rep.mask is not None else float("nan"),
            "bbox_ap": float(rep.bbox.ap),
            "mask_ap50": float(rep.mask.ap50) if rep.mask is not None else float("nan"),
            "n_detections": float(len(d)),
        }
    for key, ms in misses.items():
        for mv in ("multi",):
            rows[f"{key}/{mv}"]["median_miss_mm"] = float(np.median(ms)) if ms else float("nan")
            rows[f"{key}/{mv}"]["instances_per_sample"] = n_inst[key] / max(len(samples), 1)
    return {
        "samples": len(samples),
        "registration_s": t_reg,
        "proposals_ms_median": float(np.median(t_prop) * 1000) if t_prop else float("nan"),
        "scoring_ms_median": float(np.median(t_score) * 1000) if t_score else float("nan"),
        "association_ms_median": float(np.median(t_assoc) * 1000) if t_assoc else float("nan"),
        "rows": rows,
    }


def speed(
    root: Path, config: DetectionConfig, cache_dir: Path | None, n: int, use_depth: bool
) -> dict[str, float]:
    """Wall / CPU seconds of `Detector.detect` per 5-view frame set, 3 instruments registered
    (CPU: this process and the detector's view worker processes; one untimed call first)."""
    ds = BopMultiViewDataset(root)
    renderer = create_renderer("egl")
    try:
        ins = load_dataset_instruments(ds)[:3]
        det = Detector(ins, renderer, replace(config, use_depth=use_depth), cache_dir=cache_dir)
    finally:
        renderer.release()
    wall, cpu = [], []
    parts: dict[str, list[float]] = {}
    samples = ds.multiview_samples(list(VIEW_SETS["5"]))[:n]
    det.detect(ds.load_frameset(samples[0], depth=use_depth))  # untimed: worker start-up

    def cpu_now() -> float:  # this process + the detector's view worker processes, if any
        return time.process_time() + proc_cpu_s(det.worker_pids(), children=False)

    for sample in samples:
        fs = ds.load_frameset(sample, depth=use_depth)
        t0, c0 = time.perf_counter(), cpu_now()
        out = det.detect(fs)
        wall.append(time.perf_counter() - t0)
        cpu.append(cpu_now() - c0)
        for k, v in out.timings_s.items():
            parts.setdefault(k, []).append(v)
    det.close()
    return {
        "frame_sets": float(len(wall)),
        "wall_s_median": float(np.median(wall)),
        "wall_s_min": float(np.min(wall)),
        "cpu_s_median": float(np.median(cpu)),
        **{f"{k}_wall_s_median": float(np.median(v)) for k, v in parts.items()},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--dataset", action="append", required=True, help="NAME=DIR (repeatable)")
    p.add_argument("--template-cache", type=Path, default=Path("/tmp/det/templates"))
    p.add_argument("--limit", type=int, default=None, help="samples per dataset")
    p.add_argument("--inputs", default="rgbd,rgb", help="comma list of rgbd, rgb")
    p.add_argument("--no-keep-own-class", action="store_true")
    p.add_argument("--speed", type=int, default=0, help="frame sets for the speed benchmark")
    p.add_argument(
        "--view-processes", type=int, default=None, help="DetectionConfig.view_processes"
    )
    p.add_argument(
        "--ab-own-score",
        action="store_true",
        help="also rows 'multi:own' with the association's members scored by their own S_c "
        "(member_blend = member_promote = 0), for an A/B on the same proposals",
    )
    p.add_argument(
        "--ab-two-camera-rescore",
        action="store_true",
        help="also rows 'multi:rescore2' with members re-scored (support, pooling) in 2-camera "
        "frame sets too (member_rescore_min_views = 2)",
    )
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--markdown", action="store_true", help="print the table as markdown")
    args = p.parse_args(argv)
    config = DetectionConfig()
    if args.view_processes is not None:
        config = replace(config, view_processes=args.view_processes)
    alternatives = {}
    if args.ab_own_score:
        alternatives["own"] = replace(config.association, member_blend=0.0, member_promote=0.0)
    if args.ab_two_camera_rescore:
        alternatives["rescore2"] = replace(config.association, member_rescore_min_views=2)
    result: dict[str, object] = {
        "machine": machine_info(),
        "args": {k: str(v) for k, v in vars(args).items()},
    }
    tables: dict[str, object] = {}
    for spec in args.dataset:
        name, _, d = spec.partition("=")
        for inp in args.inputs.split(","):
            t0, c0 = time.perf_counter(), time.process_time()
            r = run_dataset(
                Path(d),
                inp == "rgbd",
                config,
                args.template_cache,
                args.limit,
                not args.no_keep_own_class,
                alternatives,
            )
            r["wall_s"] = time.perf_counter() - t0
            r["cpu_s"] = time.process_time() - c0
            tables[f"{name} {inp}"] = r
            print(f"== {name} {inp} ({r['samples']} samples, {r['wall_s']:.0f} s)", flush=True)
            rows = r["rows"]
            assert isinstance(rows, dict)
            for key in sorted(rows):
                v = rows[key]
                extra = (
                    f" miss {v['median_miss_mm']:.1f} mm"
                    f" inst/sample {v['instances_per_sample']:.1f}"
                    if "median_miss_mm" in v
                    else ""
                )
                print(
                    f"  {key:22s} mask {v['mask_ap']:.3f} bbox {v['bbox_ap']:.3f} "
                    f"dets {v['n_detections']:.0f}{extra}",
                    flush=True,
                )
    result["tables"] = tables
    if args.speed:
        name, _, d = args.dataset[0].partition("=")
        result["speed"] = {
            inp: speed(Path(d), config, args.template_cache, args.speed, inp == "rgbd")
            for inp in ("rgbd", "rgb")
        }
        print(json.dumps(result["speed"], indent=1))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    if args.markdown:
        print(markdown_table(tables))
    return 0


def markdown_table(tables: dict[str, object]) -> str:
    """The detection table: one row per (data, views, input, scoring), mask / bbox AP of the
    single-view and multi-view detections."""
    lines = [
        "| data | views | input | scoring | single-view mask AP | bbox AP "
        "| + multi-view mask AP | bbox AP |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, t in tables.items():
        assert isinstance(t, dict)
        data, inp = name.split(" ")
        rows = t["rows"]
        for vname in ("5", "2"):
            for s in SCORINGS:
                a, b = rows[f"{vname}/{s}/single"], rows[f"{vname}/{s}/multi"]
                lines.append(
                    f"| {data} | {vname} | {'RGB-D' if inp == 'rgbd' else 'RGB'} | {s} "
                    f"| {a['mask_ap']:.3f} | {a['bbox_ap']:.3f} "
                    f"| {b['mask_ap']:.3f} | {b['bbox_ap']:.3f} |"
                )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
