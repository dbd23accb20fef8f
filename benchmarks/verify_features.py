"""Verification evidence of every posed instance of a dataset, labelled right / wrong by GT.

Runs the detection + pose pipeline (`toolsight predict --masks pipeline` path) and, for each
multi-view sample, `toolsight.estimator.verify_instance_poses` on all its finite poses and
the coarse gate's `coarse_confidence` on their coarse poses; writes one JSON line per pose:
obj_id, the pipeline's status and scores, the evidence summary, `gate_confidence` and
`right` (ADD(-S) < 0.1 d against a GT instance of that object in the sample, world frame) and
`present` (the object has a GT instance with visib >= 0.1 in some view). Used to choose the
acceptance rule on tuning seeds (< 100) only.

    python benchmarks/verify_features.py --dataset DIR --out features.jsonl [--no-depth]
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from toolsight.data.bop import BopMultiViewDataset
from toolsight.detection.pipeline import DetectionConfig
from toolsight.estimator import (
    EstimatorConfig,
    coarse_confidence,
    verify_instance_poses,
)
from toolsight.eval.evaluate import load_model_points
from toolsight.eval.pose_errors import add_or_adds
from toolsight.pose.pipeline import PipelineConfig
from toolsight.pose.types import CoarseEstimate, PoseResult
from toolsight.predict import load_dataset_instruments, predict_dataset
from toolsight.render import create_renderer


def _coarse_of(p: PoseResult) -> CoarseEstimate:
    """The coarse estimate a cached (unverified) pose was refined from, as far as it is
    kept: its coarse pose and scores (the gate needs no candidates)."""
    T = p.T_world_from_obj_coarse if p.T_world_from_obj_coarse is not None else np.eye(4)
    return CoarseEstimate(
        obj_id=p.obj_id,
        T_world_from_obj=T,
        score=p.coarse_score,
        runner_up_margin=p.score_margin,
        candidates_T_world_from_obj=T[None],
        candidate_scores=np.array([p.coarse_score]),
        cam_ids=np.arange(p.n_views),
        n_views=p.n_views,
        seconds=0.0,
    )


def _posed_samples(args: argparse.Namespace, ds: BopMultiViewDataset, renderer) -> list:  # type: ignore[no-untyped-def]
    """[(sample, [(instance, unverified pose)])], from `--poses-cache` when it exists."""
    cache = Path(args.poses_cache) if args.poses_cache else None
    if cache is not None and cache.exists():
        with open(cache, "rb") as f:
            return pickle.load(f)  # a local benchmark cache this script wrote
    out = []

    def on_sample(result, frameset, used) -> None:  # type: ignore[no-untyped-def]
        out.append((result.sample, list(zip(used, result.poses, strict=True))))

    predict_dataset(
        ds,
        renderer,
        masks="pipeline",
        use_depth=not args.no_depth,
        config=PipelineConfig(max_instances_per_class=args.max_per_class),
        detection_config=DetectionConfig(),
        estimator_config=EstimatorConfig(verify=False),
        cache_dir=args.cache_dir,
        on_sample=on_sample,
        limit=args.limit,
    )
    if cache is not None:
        with open(cache, "wb") as f:
            pickle.dump(out, f)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--no-depth", action="store_true")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--cache-dir", default=".cache/templates")
    ap.add_argument("--poses-cache", default=None, help="pickle of the unverified poses")
    ap.add_argument("--max-per-class", type=int, default=1, help="instances posed per class")
    args = ap.parse_args()
    ds = BopMultiViewDataset(args.dataset, "test")
    instruments = {i.obj_id: i for i in load_dataset_instruments(ds)}
    pts = {o: load_model_points(ds.model_path(o), 500) for o in instruments}
    infos = ds.models_info()
    renderer = create_renderer("egl")
    rows: list[dict] = []
    est_cfg = EstimatorConfig()
    use_depth = not args.no_depth and ds.has_depth()
    posed_samples = _posed_samples(args, ds, renderer)
    for ins in instruments.values():  # the pipeline uploads them, a cached run does not
        if not renderer.has_mesh(ins.render_key):
            renderer.add_mesh(ins.render_key, ins.render_mesh)
    for sample, pairs in posed_samples:
        frameset = ds.load_frameset(sample, depth=use_depth)
        gts: dict[int, list[np.ndarray]] = {}
        present: set[int] = set()
        for cam_id, (scene_id, im_id) in sample.images.items():
            cam = next(v.camera for v in frameset.views if v.cam_id == cam_id)
            for g in ds.gt(scene_id, im_id):
                T_w = np.linalg.inv(cam.T_cam_from_world) @ g.T_cam_from_obj
                gts.setdefault(g.obj_id, []).append(T_w)
                vis = g.info.visib_fract if g.info is not None else 1.0
                if vis >= 0.1:
                    present.add(g.obj_id)
        posed = [(inst, p) for inst, p in pairs if np.all(np.isfinite(p.T_world_from_obj))]
        t0 = time.perf_counter()
        ev = verify_instance_poses(
            renderer, frameset, instruments, [(i, p.T_world_from_obj) for i, p in posed], est_cfg
        )
        dt = time.perf_counter() - t0
        # the coarse gate's figure, as `Estimator.estimate` computes it before refinement
        gate = coarse_confidence(
            renderer,
            frameset,
            instruments,
            [i for i, _ in posed],
            [_coarse_of(p) for _, p in posed],
            est_cfg,
        )
        for k, ((inst, p), e) in enumerate(zip(posed, ev.evidence, strict=True)):
            info = infos[p.obj_id]
            sym = bool(info.symmetries_discrete or info.symmetries_continuous)
            errs = [
                add_or_adds(p.T_world_from_obj, T, pts[p.obj_id], sym)
                for T in gts.get(p.obj_id, [])
            ]
            err = min(errs) if errs else float("inf")
            rows.append(
                {
                    "sample": [sample.recording, sample.index],
                    "obj_id": p.obj_id,
                    "status": p.status.value,
                    "det_score": inst.score,
                    "coarse_score": p.coarse_score,
                    "final_score": p.final_score,
                    "n_views": p.n_views,
                    "add_mm": err,
                    "diameter": info.diameter,
                    "right": bool(err < 0.1 * info.diameter),
                    "present": p.obj_id in present,
                    "verify_s": dt,
                    "gate_confidence": gate[k],
                    "n_frameset_views": len(frameset.views),
                    "overlap": {
                        str(posed[j][1].obj_id): float(ev.overlap[k, j])
                        for j in range(len(posed))
                        if j != k
                    },
                    **e.as_dict(),
                    "views": {
                        str(c): [
                            v.visible_px,
                            v.edge_support,
                            v.edge_peak,
                            v.depth_agree,
                            v.depth_valid,
                            v.see_through,
                            v.mask_iou,
                            v.appearance,
                        ]
                        for c, v in e.views.items()
                    },
                }
            )
        rows.append({"sample": [sample.recording, sample.index], "present_objs": sorted(present)})
    renderer.release()
    with open(args.out, "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    print(f"wrote {len(rows)} rows to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
