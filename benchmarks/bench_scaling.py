"""Throughput of the service stack vs replicas of its busiest stage (issue 7, item 4).

For each replica count (default 1 then 2) of one stage, a fresh `python -m services.launch
--port-base auto --replicas <stage>=N,worker=W` stack on loopback (own redis-server on a free
port, own model store); the scene's instruments are registered over HTTP and become ready, every
replica is warmed (`--warmup` sequential requests), then `--jobs` synchronous `POST /v1/estimate`
calls are posted by `--clients` concurrent client threads (frame sets cycled). Reported per
configuration: throughput (jobs / wall time from the first post to the last answer), request
latency median / p95, the CPU used by every stack process (utime + stime from /proc), and the
stages' compute seconds per job (from the results' `timings_s`). The stack is always stopped
(SIGTERM to the launcher, which stops all its children).

The pipeline worker runs one job at a time (it fans a job's views out to the proposals replicas
and its instances to the coarse_pose / refinement replicas in parallel), so `W` pipeline workers
(default 2) keep several jobs in flight in both configurations; only the stage's replicas change.
`--stage auto` (default) picks the stage with the most compute seconds per job in the first
configuration's warm-up. The frame sets: `toolsight.data.synth` 640x480, 5 views, 2 registered
instruments (scalpel, forceps), seeds >= 1000. On a machine with few cores (and other load) a
second replica can only help as far as idle cores exist: compare the CPU columns too.
`--control STAGE` adds a configuration with a stage that is not the bottleneck at the same
replica count (it should not help), and `--repeats R` runs all configurations R times,
alternating, so that load drifts hit each; the summary gives medians per configuration.

    nice -n 5 .venv/bin/python benchmarks/bench_scaling.py [--replicas 1,2] [--stage auto] \
        [--jobs 8] [--clients 3] [--workers 2] [--frame-sets 2] [--control association] \
        [--repeats 2] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from _procs import machine_info, proc_cpu_s
from bench_pipeline import _child_pids, _load, launched_stack, make_dataset

from services.client import GatewayClient, estimate_parts
from toolsight.data.bop import BopMultiViewDataset

RESULTS = Path(__file__).parent / "results" / "scaling.json"
#: stage name (launcher / --replicas) -> its compute key in EstimateResult.timings_s
STAGE_COMPUTE = {
    "proposals": "proposals_compute",
    "association": "association_compute",
    "coarse_pose": "coarse_pose_compute",
    "refinement": "refinement_compute",
}


def _stack_pids(info: dict[str, Any]) -> list[int]:
    pids = list(info["pids"].values())
    pids += [p for p in _child_pids(info["launcher_pid"]) if p not in pids]  # redis
    return pids


def run_config(
    ds: BopMultiViewDataset,
    tmp: Path,
    stage: str,
    n: int,
    workers: int,
    jobs: int,
    clients: int,
    warmup: int,
) -> dict[str, Any]:
    replicas = f"{stage}={n},worker={workers}" if stage != "auto" else f"worker={workers}"
    samples = ds.multiview_samples()
    out: dict[str, Any] = {"stage": stage, "replicas": n, "workers": workers, "argv": replicas}
    t0 = time.perf_counter()
    with launched_stack(tmp, replicas) as info:
        out["stack_start_s"] = time.perf_counter() - t0
        out["processes"] = sorted(info["pids"])
        with GatewayClient(info["gateway"], timeout_s=900) as client:
            t0 = time.perf_counter()
            ids = client.register_dataset_instruments(ds)
            client.wait_instruments_ready(ids.values(), timeout_s=1200)
            out["register_s"] = time.perf_counter() - t0
            opts = {"instrument_ids": list(ids.values())}
            parts = [estimate_parts(ds, s, options=opts) for s in samples]
            warm = []
            for i in range(warmup):
                call = client.estimate(*parts[i % len(parts)])
                warm.append({"s": call.seconds, "timings_s": call.result["timings_s"]})
        out["warmup"] = warm
        pids = _stack_pids(info)
        lat: list[float] = []
        timings: list[dict[str, float]] = []
        errors: list[str] = []
        lock = threading.Lock()
        counter = iter(range(jobs))

        def client_loop() -> None:
            with GatewayClient(info["gateway"], timeout_s=900) as c:
                while True:
                    with lock:
                        k = next(counter, None)
                    if k is None:
                        return
                    try:
                        call = c.estimate(*parts[k % len(parts)])
                    except Exception as exc:  # noqa: BLE001 - counted and reported
                        with lock:
                            errors.append(f"{type(exc).__name__}: {exc}"[:300])
                        continue
                    with lock:
                        lat.append(call.seconds)
                        timings.append(call.result["timings_s"])

        load_before = _load()
        cpu0 = proc_cpu_s(pids)
        t0 = time.perf_counter()
        threads = [threading.Thread(target=client_loop) for _ in range(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - t0
        cpu = proc_cpu_s(pids) - cpu0
    ok = len(lat)
    out.update(
        jobs=jobs,
        clients=clients,
        ok=ok,
        errors=errors,
        elapsed_s=elapsed,
        throughput_jobs_per_min=60.0 * ok / elapsed,
        latency_s={
            "median": float(np.median(lat)) if lat else None,
            "p95": float(np.percentile(lat, 95)) if lat else None,
        },
        stack_cpu_s=cpu,
        stack_cpu_s_per_job=cpu / ok if ok else None,
        cpu_utilisation_cores=cpu / elapsed,
        load_avg_before=load_before,
        load_avg_after=_load(),
        timings_s_median={
            k: float(statistics.median(t[k] for t in timings if k in t))
            for k in (timings[0] if timings else {})
        },
    )
    return out


def busiest_stage(warm: list[dict[str, Any]]) -> str:
    """The stage with the most compute seconds per job in the warm-up answers."""
    per = {
        s: statistics.median(w["timings_s"].get(k, 0.0) for w in warm)
        for s, k in STAGE_COMPUTE.items()
    }
    return max(per, key=lambda s: per[s])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--replicas", default="1,2", help="replica counts of the stage, in order")
    ap.add_argument("--stage", default="auto", help=f"auto or one of {sorted(STAGE_COMPUTE)}")
    ap.add_argument("--jobs", type=int, default=8, help="timed jobs per configuration")
    ap.add_argument("--clients", type=int, default=3, help="concurrent client threads")
    ap.add_argument("--workers", type=int, default=2, help="pipeline worker processes")
    ap.add_argument("--warmup", type=int, default=2, help="untimed sequential requests")
    ap.add_argument("--frame-sets", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=1, help="rounds over the configurations")
    ap.add_argument(
        "--control",
        default="",
        help="also run this (non-bottleneck) stage at the largest replica count, e.g. association",
    )
    ap.add_argument("--work-dir", default=None)
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()
    if args.stage != "auto" and args.stage not in STAGE_COMPUTE:
        raise SystemExit(f"--stage: expected auto or one of {sorted(STAGE_COMPUTE)}")
    counts = [int(x) for x in args.replicas.split(",")]
    if not counts or min(counts) < 1:
        raise SystemExit("--replicas: expected counts >= 1, e.g. 1,2")
    if args.control and args.control not in STAGE_COMPUTE:
        raise SystemExit(f"--control: expected one of {sorted(STAGE_COMPUTE)}")
    if min(args.jobs, args.clients, args.workers, args.warmup, args.frame_sets, args.repeats) < 1:
        raise SystemExit(
            "--jobs, --clients, --workers, --warmup, --frame-sets, --repeats must be >= 1"
        )
    root = Path(args.work_dir or tempfile.mkdtemp(prefix="bench-scaling-"))
    ds = BopMultiViewDataset(make_dataset(root, 2, "640x480", args.frame_sets, args.seed))
    stage = args.stage
    if stage == "auto" and counts[0] != 1:
        raise SystemExit("--stage auto needs the first --replicas count to be 1")
    results: list[dict[str, Any]] = []
    k = 0
    for rep in range(args.repeats):
        plan = [(stage, n) for n in counts]
        if args.control:
            plan.append((args.control, max(counts)))
        for name, n in plan:
            name = stage if name == "auto" and stage != "auto" else name
            res = run_config(
                ds, root / f"stack_{k}", name, n, args.workers, args.jobs, args.clients, args.warmup
            )
            k += 1
            if name == "auto":
                stage = name = busiest_stage(res["warmup"])
                res["stage"] = stage
                res["stage_picked_from_warmup"] = True
            res["label"] = f"{name}={n}"
            res["repeat"] = rep
            results.append(res)
            print(
                f"[{rep}] {name}={n} (worker={args.workers}): {res['ok']}/{args.jobs} jobs in "
                f"{res['elapsed_s']:.1f} s = {res['throughput_jobs_per_min']:.2f} jobs/min, "
                f"latency median {res['latency_s']['median']:.2f} s, stack CPU "
                f"{res['stack_cpu_s_per_job']:.2f} s/job ({res['cpu_utilisation_cores']:.2f} "
                f"cores), load {res['load_avg_after']}",
                flush=True,
            )
    labels = list(dict.fromkeys(r["label"] for r in results))
    summary: dict[str, dict[str, Any]] = {
        lab: {
            "throughput_jobs_per_min": [
                r["throughput_jobs_per_min"] for r in results if r["label"] == lab
            ],
            "median_throughput_jobs_per_min": float(
                statistics.median(
                    r["throughput_jobs_per_min"] for r in results if r["label"] == lab
                )
            ),
            "median_latency_s": float(
                statistics.median(r["latency_s"]["median"] for r in results if r["label"] == lab)
            ),
            "median_stack_cpu_s_per_job": float(
                statistics.median(r["stack_cpu_s_per_job"] for r in results if r["label"] == lab)
            ),
        }
        for lab in labels
    }
    base = summary[labels[0]]["median_throughput_jobs_per_min"]
    for lab in labels:
        summary[lab]["speedup_vs_" + labels[0]] = (
            summary[lab]["median_throughput_jobs_per_min"] / base
        )
    out = {
        "machine": machine_info(),
        "scene": "synthetic 640x480, 5 views, 2 instruments (scalpel, forceps), RGB-D",
        "seed": args.seed,
        "frame_sets": args.frame_sets,
        "stage": stage,
        "control": args.control,
        "args": vars(args),
        "summary": summary,
        "configs": results,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    for lab in labels:
        s = summary[lab]
        print(
            f"{lab}: median {s['median_throughput_jobs_per_min']:.2f} jobs/min "
            f"(x{s['speedup_vs_' + labels[0]]:.2f}), latency {s['median_latency_s']:.2f} s, "
            f"CPU {s['median_stack_cpu_s_per_job']:.2f} s/job"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
