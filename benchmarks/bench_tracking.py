"""Tracking mode (issue 7, item 3): latency per 5-view update and accuracy / drift against
per-frame full estimation with GT masks, on a synthetic sequence with realistic motion.

The sequence (`toolsight.data.synth.sequence`): `--recordings` recordings x `--frames` frames,
5 cameras, 640x480, instruments moving 5-20 mm and turning 2-10 deg between frames. Held-out by
default (`--seed 1000`, all 12 instruments); tune only with `--seed` < 100 (the 8 tuning
instruments). Both runs use the same frames:

* tracking (`toolsight.tracking.dataset.track_dataset`, masks="gt"): the first frame of each
  recording by full estimation with GT masks, then tracking (masks segmented from the images,
  never GT), with full estimation as the fallback for lost instruments;
* per-frame full estimation with GT modal masks (`predict_dataset`, masks="gt").

Reports the latency of the tracked frames (wall median / p95 and CPU, per frame = one 5-view
update of all its instruments, and per instrument), path counts, ADD(-S) of both runs (median,
mean, p90, recall < 0.1 d, and the paired difference tracking - full) and the drift (median
ADD(-S) by frame index). With `--drift-frames N` (default 300; 0 skips it) a second, long
sequence (`--drift-seed`, one recording of N frames, same motion) is tracked the same way and
its ADD(-S) against the ground truth is reported per block of 50 frames (`drift_sequence`):
drift is what the tracked error does over the sequence (re-detections through the fallback
included and counted). Sparse viewpoint models are cached in `--model-cache` (default
.cache/sparse-models). With `--profile` the tracked updates (`Tracker.update`) run under
cProfile and the top functions by cumulative and own time are stored (timings then include the
profiler's overhead). Writes benchmarks/results/tracking.json.

    nice -n 5 .venv/bin/python benchmarks/bench_tracking.py [--seed 1000] [--recordings 3] \
        [--frames 12] [--dataset DIR] [--no-depth] [--profile] [--out FILE] \
        [--drift-frames 300] [--drift-seed 1002] [--drift-dataset DIR] [--model-cache DIR]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import tempfile
import time
from collections import defaultdict
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from _procs import machine_info

from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.frameset import FrameSet
from toolsight.data.synth import SynthConfig
from toolsight.data.synth.sequence import SequenceMotion, generate_sequence
from toolsight.eval.bop_results import PoseEstimate
from toolsight.eval.evaluate import load_model_points
from toolsight.eval.pose_errors import add_or_adds
from toolsight.predict import predict_dataset
from toolsight.render import create_renderer
from toolsight.render.base import Renderer
from toolsight.tracking import Tracker, TrackingConfig, TrackUpdate
from toolsight.tracking.dataset import track_dataset
from toolsight.tracking.sparse_model import SparseModelStore

RESULTS = Path(__file__).parent / "results" / "tracking.json"


def errors(
    ds: BopMultiViewDataset, rows: list[PoseEstimate], index_of: dict[tuple[int, int], int]
) -> dict[tuple[int, int, int], float]:
    """(recording, sample index, obj_id) -> ADD(-S) mm of the row of the sample's first image."""
    infos = ds.models_info()
    pts = {o: load_model_points(ds.model_path(o)) for o in infos}
    out: dict[tuple[int, int, int], float] = {}
    for r in rows:
        key = index_of.get((r.scene_id, r.im_id))
        if key is None:
            continue
        k = (key[0], key[1], r.obj_id)
        if k in out:
            continue
        for g in ds.gt(r.scene_id, r.im_id):
            if g.obj_id == r.obj_id:
                sym = infos[r.obj_id].is_symmetric
                out[k] = add_or_adds(r.T_cam_from_obj, g.T_cam_from_obj, pts[r.obj_id], sym)
    return out


def stats(x: list[float]) -> dict[str, float | int]:
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "mean": float(a.mean()),
        "p90": float(np.percentile(a, 90)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
    }


def with_overrides(cfg: TrackingConfig, items: list[str]) -> TrackingConfig:
    """`cfg` with KEY=VALUE overrides (values parsed as JSON, else kept as strings)."""
    for item in items:
        key, _, text = item.partition("=")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        if isinstance(value, list):
            value = tuple(value)
        head, _, sub = key.partition(".")
        if sub:
            cfg = replace(cfg, **{head: replace(getattr(cfg, head), **{sub: value})})
        else:
            cfg = replace(cfg, **{key: value})
    return cfg


def ensure_sequence(
    root: Path, seed: int, recordings: int, frames: int, motion: SequenceMotion
) -> None:
    """Generate the sequence dataset at `root` unless it is there."""
    if (root / "test").exists():
        return
    cfg = SynthConfig(
        recordings=recordings,
        frames=frames,
        seed=seed,
        instruments=("all",) if seed >= 1000 else None,
    )
    t0 = time.perf_counter()
    generate_sequence(root, cfg, motion)
    print(f"generated {root} in {time.perf_counter() - t0:.0f} s")


def drift_sequence(
    root: Path,
    seed: int,
    frames: int,
    motion: SequenceMotion,
    renderer: Renderer,
    tcfg: TrackingConfig,
    models: SparseModelStore,
    use_depth: bool,
    block: int = 50,
) -> dict[str, object]:
    """Track one long recording; ADD(-S) against the ground truth per block of frames."""
    ensure_sequence(root, seed, 1, frames, motion)
    ds = BopMultiViewDataset(root)
    samples = ds.multiview_samples()
    index_of = {img: (s.recording, s.index) for s in samples for img in s.images.values()}
    diam = {o: i.diameter for o, i in ds.models_info().items()}
    t0 = time.perf_counter()
    run = track_dataset(
        ds,
        renderer,
        use_depth=use_depth,
        config=tcfg,
        models=models,  # type: ignore[arg-type]
    )
    wall = time.perf_counter() - t0
    e = errors(ds, run.estimates, index_of)
    present = {
        (index_of[img][0], index_of[img][1], g.obj_id)
        for s in samples
        for img in list(s.images.values())[:1]
        for g in ds.gt(*img)
    }
    started = {k[2] for k in e if k[1] == 0}
    targets = sorted(k for k in present if k[1] > 0 and k[2] in started)
    path_of = {
        (s.sample.recording, s.sample.index, u.obj_id): u.path.value
        for s in run.samples
        for u in s.updates
    }
    blocks = []
    for b0 in range(1, frames, block):
        ks = [k for k in targets if b0 <= k[1] < b0 + block]
        errs = [e[k] for k in ks if k in e]
        blocks.append(
            {
                "frames": [b0, min(b0 + block, frames) - 1],
                "targets": len(ks),
                "posed": len(errs),
                "median_mm": float(np.median(errs)) if errs else None,
                "p90_mm": float(np.percentile(errs, 90)) if errs else None,
                "recall_0.1d": float(np.mean([k in e and e[k] < 0.1 * diam[k[2]] for k in ks]))
                if ks
                else None,
                "paths": {
                    p: sum(path_of.get(k) == p for k in ks) for p in ("tracked", "full", "lost")
                },
            }
        )
    tracked = [s for s in run.samples if not s.initial]
    only = [s for s in tracked if all(u.path.value == "tracked" for u in s.updates)]
    return {
        "seed": seed,
        "frames": frames,
        "instruments_started": sorted(started),
        "paths": run.path_counts(),
        "wall_s": wall,
        "latency_per_frame_s": {"cpu": stats([s.cpu_seconds for s in only])},
        "accuracy_mm": stats([e[k] for k in targets if k in e]),
        "blocks": blocks,
        "note": "ADD(-S) of every (frame, started instrument) present in the frame against the "
        "ground truth; paths: which path posed it (lost = no pose)",
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--recordings", type=int, default=3)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--dataset", default=None, help="use (or create) this sequence dataset")
    ap.add_argument("--no-depth", action="store_true")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--drift-frames", type=int, default=300)
    ap.add_argument("--drift-seed", type=int, default=1002)
    ap.add_argument("--drift-dataset", default=None, help="use (or create) this drift sequence")
    ap.add_argument("--model-cache", default=".cache/sparse-models")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a TrackingConfig field (contour.X / acceptance.X for nested ones)",
    )
    args = ap.parse_args()
    load0 = os.getloadavg()
    motion = SequenceMotion()
    tmp = None
    if args.dataset is None:
        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name) / "seq"
    else:
        root = Path(args.dataset)
    ensure_sequence(root, args.seed, args.recordings, args.frames, motion)
    ds = BopMultiViewDataset(root)
    samples = ds.multiview_samples()
    index_of = {img: (s.recording, s.index) for s in samples for img in s.images.values()}
    diam = {o: i.diameter for o, i in ds.models_info().items()}
    renderer = create_renderer("egl")
    tcfg = with_overrides(TrackingConfig(), args.set)
    prof = cProfile.Profile() if args.profile else None
    if prof is not None:  # profile the tracked updates only (not the first frames' estimation)
        update = Tracker.update

        def profiled(self: Tracker, frameset: FrameSet) -> list[TrackUpdate]:
            prof.enable()  # type: ignore[union-attr]
            try:
                return update(self, frameset)
            finally:
                prof.disable()  # type: ignore[union-attr]

        Tracker.update = profiled  # type: ignore[method-assign]
    models = SparseModelStore(args.model_cache, tcfg.sparse_model)
    drift_out = None
    try:
        trk = track_dataset(ds, renderer, use_depth=not args.no_depth, config=tcfg, models=models)
        t0 = time.perf_counter()
        full = predict_dataset(ds, renderer, masks="gt", use_depth=not args.no_depth)
        full_s = time.perf_counter() - t0
        machine = machine_info(renderer)
        if args.drift_frames > 0:
            if args.drift_dataset is None:
                assert tmp is not None or args.dataset is not None
                droot = (Path(tmp.name) if tmp is not None else Path(args.dataset).parent) / (
                    f"drift{args.drift_seed}"
                )
            else:
                droot = Path(args.drift_dataset)
            drift_out = drift_sequence(
                droot,
                args.drift_seed,
                args.drift_frames,
                motion,
                renderer,
                tcfg,
                models,
                not args.no_depth,
            )
    finally:
        renderer.release()
    e_trk = errors(ds, trk.estimates, index_of)
    e_full = errors(ds, full.estimates, index_of)
    tracked = [s for s in trk.samples if not s.initial]
    per_inst: list[float] = []
    per_inst_cpu: list[float] = []
    stage: dict[str, list[float]] = defaultdict(list)
    only_tracked = [s for s in tracked if all(u.path.value == "tracked" for u in s.updates)]
    for s in only_tracked:
        n = max(len(s.updates), 1)
        per_inst.append(s.seconds / n)
        per_inst_cpu.append(s.cpu_seconds / n)
        for u in s.updates:
            for k, v in u.timings_s.items():
                stage[k].append(v)
    # targets: every (recording, index>0, obj) that the per-frame full estimation posed
    keys = sorted(k for k in e_full if k[1] > 0)
    paired = [(e_trk[k], e_full[k]) for k in keys if k in e_trk]
    missing = [k for k in keys if k not in e_trk]
    drift: dict[int, dict[str, float]] = {}
    by_idx: dict[int, list[tuple[float, float]]] = defaultdict(list)
    for k in keys:
        if k in e_trk:
            by_idx[k[1]].append((e_trk[k], e_full[k]))
    for i, pairs in sorted(by_idx.items()):
        a = np.asarray(pairs)
        drift[i] = {
            "n": len(pairs),
            "tracking_median_mm": float(np.median(a[:, 0])),
            "full_median_mm": float(np.median(a[:, 1])),
        }

    def recall(ks: list[tuple[int, int, int]], e: dict[tuple[int, int, int], float]) -> float:
        return float(np.mean([k in e and e[k] < 0.1 * diam[k[2]] for k in ks])) if ks else 0.0

    result = {
        "load_average_at_start": load0,
        "machine": machine,
        "dataset": {
            "seed": args.seed,
            "recordings": args.recordings,
            "frames": args.frames,
            "views": 5,
            "size": "640x480",
            "depth": not args.no_depth,
            "motion": asdict(motion),
            "instruments": "all 12 (held-out)" if args.seed >= 1000 else "8 tuning",
        },
        "tracking_config": {
            k: v for k, v in asdict(tcfg).items() if k not in ("contour", "acceptance")
        },
        "contour_config": asdict(tcfg.contour),
        "acceptance": asdict(tcfg.acceptance),
        "paths": trk.path_counts(),
        "latency_per_frame_s": {
            "wall": stats([s.seconds for s in only_tracked]),
            "cpu": stats([s.cpu_seconds for s in only_tracked]),
            "instruments_per_frame": stats([len(s.updates) for s in only_tracked]),
            "note": "frames where every instrument was tracked (no fallback); one frame = one "
            "5-view update of all its instruments",
        },
        "latency_per_instrument_s": {"wall": stats(per_inst), "cpu": stats(per_inst_cpu)},
        "latency_all_tracked_frames_s": stats([s.seconds for s in tracked]),
        "stage_s_per_instrument": {k: stats(v) for k, v in stage.items()},
        "full_per_frame_s": stats([s.seconds for s in full.samples]),
        "full_total_s": full_s,
        "accuracy_mm": {
            "targets": len(keys),
            "tracking_missing": len(missing),
            "tracking": stats([p[0] for p in paired]),
            "full_gt_masks": stats([e_full[k] for k in keys]),
            "difference_tracking_minus_full": stats([p[0] - p[1] for p in paired]),
            "recall_0.1d_tracking": recall(keys, e_trk),
            "recall_0.1d_full": recall(keys, e_full),
        },
        "drift_by_frame_index": drift,
        "drift_sequence": drift_out,
        "sparse_models": {"cache": args.model_cache, **models.stats},
    }
    if prof is not None:
        for order in ("cumulative", "tottime"):
            buf = io.StringIO()
            pstats.Stats(prof, stream=buf).sort_stats(order).print_stats(30)
            result[f"profile_updates_by_{order}"] = buf.getvalue().splitlines()[:45]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2, default=str))
    print(
        json.dumps(
            {k: result[k] for k in ("paths", "latency_per_frame_s", "accuracy_mm")}, indent=1
        )
    )
    print("per instrument", result["latency_per_instrument_s"])
    print("stages", {k: v.get("median") for k, v in result["stage_s_per_instrument"].items()})
    print("drift", drift)
    if drift_out is not None:
        print("drift sequence", json.dumps(drift_out, indent=1))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
