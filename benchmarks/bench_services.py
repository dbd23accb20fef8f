"""`/v1/estimate` latency through the services vs the in-process pipeline on the same frame set.

One synthetic 5-view RGB-D frame set (640x480, `toolsight synth` with `--seed`, one recording,
one frame; every bundled instrument registered, as in the demo). Both sides run the detection
pipeline (classical proposals -> CNOS scoring against 162-view templates -> association) and
coarse pose + contour refinement with the default settings, warm:

- in-process: `Detector` + `PosePipeline` built once (templates rendered before timing); each
  timed run = decode the frame set's PNGs + detect + estimate (what `predict_dataset` times).
- services: `toolsight serve` launcher (Redis: a private redis-server; 1 replica per stage
  unless `--replicas`), instruments registered over HTTP and ready; one untimed warm-up
  request (the stages load the template banks on first use); each timed run = one
  synchronous `POST /v1/estimate` (multipart PNGs) from this process.

Runs alternate (in-process, services, ...) so machine load drifts hit both. Reports medians of
wall time, CPU time (in-process: this process; services: every stack process + the client, from
/proc), the overhead % of the medians (target <= 15 %), the request/response payload sizes, and
the largest pose difference between the two (the services must not change results). Writes
benchmarks/results/services.json.

    .venv/bin/python benchmarks/bench_services.py [--runs 5] [--seed 7] [--replicas proposals=2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from _procs import machine_info, proc_cpu_s, stack_pids, start_local_stack

from services.client import GatewayClient, estimate_parts, pose_matrix
from services.launch import parse_replicas
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import SynthConfig, generate_dataset
from toolsight.detection.pipeline import DetectionConfig, Detector
from toolsight.pose.pipeline import PipelineConfig, PosePipeline
from toolsight.predict import load_dataset_instruments
from toolsight.render import create_renderer

RESULTS = Path(__file__).parent / "results" / "services.json"


def _max_pose_diff(result: dict[str, Any], poses: list[Any]) -> tuple[bool, float]:
    """(same instances in the same order, max |T_services - T_in_process| over the 4x4 entries
    of the non-rejected poses; mm for the translation column)."""
    got = result["instances"]
    same = [g["obj_id"] for g in got] == [p.obj_id for p in poses]
    diff = 0.0
    for g, p in zip(got, poses, strict=False):
        if g["status"] == "rejected" or p.status.value == "rejected":
            continue
        d = np.abs(pose_matrix(g["T_world_from_obj"]) - p.T_world_from_obj)
        diff = max(diff, float(np.nanmax(d)))
    return same, diff


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5, help="timed runs per side")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--replicas", default="", help="replicas per stage, e.g. proposals=2")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-services-"))
    data_dir = tmp / "dataset"
    generate_dataset(
        data_dir, SynthConfig(recordings=1, frames=1, width=640, height=480, seed=args.seed)
    )
    dataset = BopMultiViewDataset(data_dir, "test")
    (sample,) = dataset.multiview_samples()
    print(f"frame set: {len(sample)} views, {len(dataset.models_info())} instruments registered")

    # -- in-process side: everything built once -----------------------------------------
    renderer = create_renderer("egl")
    instruments = load_dataset_instruments(dataset)
    cfg = replace(PipelineConfig(), use_depth=True)
    t0, c0 = time.perf_counter(), time.process_time()
    detector = Detector(
        instruments, renderer, replace(DetectionConfig(), use_depth=True), cache_dir=None
    )
    pipeline = PosePipeline(instruments, renderer, cfg)
    inproc_setup = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
    print(f"in-process templates + pipeline: {inproc_setup['wall_s']:.1f} s")

    def in_process() -> tuple[float, float, list[Any]]:
        t0, c0 = time.perf_counter(), time.process_time()
        frameset = dataset.load_frameset(sample, depth=True)
        instances = detector.detect(frameset).instances
        poses = pipeline.estimate(frameset, instances)
        return time.perf_counter() - t0, time.process_time() - c0, poses

    # -- services side --------------------------------------------------------------------
    stack, stack_start_s = start_local_stack(tmp, "bench", replicas=parse_replicas(args.replicas))
    print(f"stack ready in {stack_start_s:.1f} s ({len(stack.procs)} processes)")
    inproc_runs: list[tuple[float, float]] = []
    svc_runs: list[tuple[float, float]] = []
    sizes: dict[str, int] = {}
    try:
        with GatewayClient(stack.gateway_url) as client:
            t0 = time.perf_counter()
            ids = client.register_dataset_instruments(dataset)
            client.wait_instruments_ready(ids.values(), timeout_s=1200)
            register_s = time.perf_counter() - t0
            print(f"registered {len(ids)} instruments (templates rendered) in {register_s:.1f} s")
            request, files = estimate_parts(
                dataset, sample, options={"instrument_ids": list(ids.values())}
            )
            # warm-up on both sides (first-use loads: template banks, GL programs)
            t0 = time.perf_counter()
            warm_call = client.estimate(request, files)
            svc_first_s = time.perf_counter() - t0
            inproc_first_s, _, first_poses = in_process()
            print(f"first call: services {svc_first_s:.2f} s, in-process {inproc_first_s:.2f} s")
            # CPU the idle stack burns (uvicorn loops, blocking stream reads, Redis)
            pids = stack_pids(stack)
            idle0, t0 = proc_cpu_s(pids), time.perf_counter()
            time.sleep(5.0)
            idle_cpu_per_s = (proc_cpu_s(pids) - idle0) / (time.perf_counter() - t0)
            last_svc: dict[str, Any] = warm_call.result
            last_poses: list[Any] = []
            for i in range(args.runs):
                wall, cpu, last_poses = in_process()
                inproc_runs.append((wall, cpu))
                pids = stack_pids(stack)
                cpu0 = proc_cpu_s(pids) + time.process_time()
                t0 = time.perf_counter()
                call = client.estimate(request, files)
                swall = time.perf_counter() - t0
                scpu = proc_cpu_s(pids) + time.process_time() - cpu0
                svc_runs.append((swall, scpu))
                last_svc = call.result
                sizes = {"request_bytes": call.request_bytes, "response_bytes": call.response_bytes}
                print(
                    f"run {i + 1}/{args.runs}: in-process {wall:.2f} s ({cpu:.2f} s CPU), "
                    f"services {swall:.2f} s ({scpu:.2f} s CPU)"
                )
    finally:
        stack.stop()
        renderer.release()

    # -- same results? (first calls, and the last warm calls, of both sides) -------------
    diff_first = _max_pose_diff(warm_call.result, first_poses)
    diff_warm = _max_pose_diff(last_svc, last_poses)
    inproc_run_to_run = max(
        (
            float(np.nanmax(np.abs(a.T_world_from_obj - b.T_world_from_obj)))
            for a, b in zip(first_poses, last_poses, strict=False)
            if a.status.value != "rejected" and b.status.value != "rejected"
        ),
        default=0.0,
    )
    same_ids = diff_first[0] and diff_warm[0]

    ip_wall = _median([w for w, _ in inproc_runs])
    sv_wall = _median([w for w, _ in svc_runs])
    ip_cpu = _median([c for _, c in inproc_runs])
    sv_cpu = _median([c for _, c in svc_runs])
    n_raw = sum(len(b) for _, (_, b, _) in files)
    out = {
        "machine": machine_info(),
        "load_avg_at_end": list(os.getloadavg()),
        "frame_set": {"views": len(sample), "width": 640, "height": 480, "seed": args.seed},
        "instruments": len(ids),
        "replicas": parse_replicas(args.replicas),
        "runs": args.runs,
        "in_process": {
            "median_wall_s": ip_wall,
            "median_cpu_s": ip_cpu,
            "runs": inproc_runs,
            "first_call_s": inproc_first_s,
            "setup": inproc_setup,
        },
        "services": {
            "median_wall_s": sv_wall,
            "median_cpu_s": sv_cpu,
            "runs": svc_runs,
            "first_call_s": svc_first_s,
            "stack_start_s": stack_start_s,
            "register_s": register_s,
            "idle_stack_cpu_s_per_s": idle_cpu_per_s,
            "stage_timings_s_last": last_svc["timings_s"],
        },
        "overhead_wall_pct": 100.0 * (sv_wall - ip_wall) / ip_wall,
        "overhead_cpu_pct": 100.0 * (sv_cpu - ip_cpu) / ip_cpu,
        "payload": {**sizes, "image_parts_bytes": n_raw},
        "same_instances": same_ids,
        "max_abs_pose_diff_first_calls": diff_first[1],
        "max_abs_pose_diff_warm_calls": diff_warm[1],
        "max_abs_pose_diff_in_process_first_vs_warm": inproc_run_to_run,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(
        f"\nmedian /v1/estimate {sv_wall:.2f} s vs in-process {ip_wall:.2f} s wall "
        f"({out['overhead_wall_pct']:+.1f} %), CPU {sv_cpu:.2f} vs {ip_cpu:.2f} s "
        f"({out['overhead_cpu_pct']:+.1f} %); request {sizes['request_bytes'] / 1e6:.2f} MB, "
        f"response {sizes['response_bytes'] / 1e3:.1f} kB; same instances {same_ids}, "
        f"max |dT| services vs in-process: first calls {diff_first[1]:.2e}, warm calls "
        f"{diff_warm[1]:.2e} (in-process first vs warm {inproc_run_to_run:.2e}); wrote {args.out}"
    )


if __name__ == "__main__":
    main()
