"""Tracking mode through the services: per-frame latency of a tracked `/v1/estimate` (with a
`track_id`) vs a full one on the same frame sets, and the accuracy of both.

A synthetic tracking sequence (`toolsight.data.synth.sequence`, `--seed`, one recording of
`--runs + 1` frames, 5 views 640x480 RGB-D, two instruments moving 5-20 mm / 2-10 deg per frame);
a `toolsight serve` stack (1 replica per stage, private redis-server, default settings:
classical backends, 162-view templates), both instruments registered over HTTP. Frame 0 is
posted twice untimed (full, to warm the template banks; then with the track id, starting the
tracks). For each later frame: one full call (no track id) and one tracked call (the track id),
alternating. Per call: client wall time, CPU of every stack process + this client (from /proc),
CPU of the refinement process alone (where the tracked update runs), and the stage's own compute
seconds; ADD(-S) of each pose against the ground truth. Writes
benchmarks/results/tracking_services.json.

    .venv/bin/python benchmarks/bench_tracking_services.py [--runs 5] [--seed 11]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from _procs import machine_info, proc_cpu_s, stack_pids, start_local_stack

from services.client import GatewayClient, pose_matrix
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import SynthConfig
from toolsight.data.synth.sequence import SequenceMotion, generate_sequence
from toolsight.eval.pose_errors import adds
from toolsight.predict import load_dataset_instruments

RESULTS = Path(__file__).parent / "results" / "tracking_services.json"


def _med(xs: list[float]) -> float | None:
    return float(statistics.median(xs)) if xs else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5, help="timed frames (each: full + tracked)")
    ap.add_argument("--seed", type=int, default=11, help="tuning seeds < 100, held-out >= 1000")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-track-svc-"))
    cfg = SynthConfig(
        recordings=1,
        frames=args.runs + 1,
        width=640,
        height=480,
        seed=args.seed,
        instruments=("scalpel", "forceps"),
        instruments_per_frame=(2, 2),
    )
    generate_sequence(tmp / "dataset", cfg, SequenceMotion())
    dataset = BopMultiViewDataset(tmp / "dataset")
    samples = dataset.multiview_samples()
    pts = {i.obj_id: np.asarray(i.mesh.vertices) for i in load_dataset_instruments(dataset)}

    def gt_of(k: int) -> dict[int, np.ndarray]:
        sid, im = samples[k].images[0]
        W = np.linalg.inv(dataset.camera(sid, im).T_cam_from_world)
        return {g.obj_id: W @ g.T_cam_from_obj for g in dataset.gt(sid, im)}

    stack, _ = start_local_stack(tmp, "bench-track", log_level="WARNING")
    rows: dict[str, list[dict[str, Any]]] = {"full": [], "tracked": []}
    tid = f"bench-{uuid.uuid4().hex[:6]}"
    try:
        pids = stack_pids(stack)
        refine_pid = next(p.popen.pid for p in stack.procs if p.name.startswith("refinement"))
        with GatewayClient(stack.gateway_url) as client:
            ids = client.register_dataset_instruments(dataset)
            client.wait_instruments_ready(ids.values(), timeout_s=1800)
            opts = {"instrument_ids": sorted(ids.values())}
            client.estimate_sample(dataset, samples[0], options=opts)  # warm-up
            first = client.estimate_sample(dataset, samples[0], options=opts, track_id=tid)
            print("frame 0 (track start):", first.result["tracking"]["paths"])
            for k in range(1, len(samples)):
                gt = gt_of(k)
                for mode in ("full", "tracked"):
                    c0, r0 = proc_cpu_s(pids) + time.process_time(), proc_cpu_s([refine_pid])
                    t0 = time.perf_counter()
                    call = client.estimate_sample(
                        dataset,
                        samples[k],
                        options=opts,
                        track_id=tid if mode == "tracked" else None,
                    )
                    wall = time.perf_counter() - t0
                    cpu = proc_cpu_s(pids) + time.process_time() - c0
                    res = call.result
                    errs = {
                        str(g["obj_id"]): float(
                            adds(
                                pose_matrix(g["T_world_from_obj"]),
                                gt[g["obj_id"]],
                                pts[g["obj_id"]],
                            )
                        )
                        for g in res["instances"]
                        if g["T_world_from_obj"] is not None and g["obj_id"] in gt
                    }
                    ts = res["timings_s"]
                    rows[mode].append(
                        {
                            "frame": k,
                            "wall_s": wall,
                            "stack_cpu_s": cpu,
                            "refinement_cpu_s": proc_cpu_s([refine_pid]) - r0,
                            "stage_compute_s": ts.get("track_compute"),
                            "paths": [g["path"] for g in res["instances"]],
                            "tracking": res.get("tracking"),
                            "add_mm": errs,
                            "timings_s": ts,
                        }
                    )
                    print(
                        f"frame {k} {mode:<7}: {wall:.2f} s wall, {cpu:.2f} s CPU "
                        f"(refinement {rows[mode][-1]['refinement_cpu_s']:.2f} s), "
                        f"paths {rows[mode][-1]['paths']}, ADD mm "
                        + ", ".join(f"{o}: {e:.2f}" for o, e in errs.items())
                    )
    finally:
        stack.stop()

    def summary(rs: list[dict[str, Any]]) -> dict[str, Any]:
        adds_all = [e for r in rs for e in r["add_mm"].values()]
        return {
            "median_wall_s": _med([r["wall_s"] for r in rs]),
            "median_stack_cpu_s": _med([r["stack_cpu_s"] for r in rs]),
            "median_refinement_cpu_s": _med([r["refinement_cpu_s"] for r in rs]),
            "median_track_stage_compute_s": _med(
                [r["stage_compute_s"] for r in rs if r["stage_compute_s"] is not None]
            ),
            "median_add_mm": _med(adds_all),
            "max_add_mm": max(adds_all) if adds_all else None,
            "poses": len(adds_all),
        }

    paths = [p for r in rows["tracked"] for p in r["paths"]]
    out = {
        "machine": machine_info(),
        "load_avg_at_end": list(os.getloadavg()),
        "sequence": {"seed": args.seed, "frames": len(samples), "views": 5, "size": [640, 480]},
        "full": summary(rows["full"]),
        "tracked": summary(rows["tracked"]),
        "tracked_paths": {p: paths.count(p) for p in sorted(set(paths))},
        "runs": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps({k: out[k] for k in ("full", "tracked", "tracked_paths")}, indent=1))
    print(f"load average at end: {out['load_avg_at_end']}; wrote {args.out}")


if __name__ == "__main__":
    main()
