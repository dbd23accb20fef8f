"""Bounded load on the service stack over loopback (issue 6, item 6).

Starts the stack with the `toolsight serve` launcher (a private redis-server, 1 replica per stage
unless `--replicas`, the estimate queue bounded by `--max-queued`), registers the instruments of
a small synthetic scene, sends one warm-up request, then `--requests` synchronous
`POST /v1/estimate` of that frame set from `--concurrency` client threads, each with its own
idempotency key. Pass criteria (exit status 1 otherwise): every request answered 200 or 429
(with Retry-After; with `--retries N` a client retries a 429 after its Retry-After up to N
times and its last answer counts), 0 5xx, 0 lost (every 200 carries its own job id and that
job is `done`, processed by exactly one worker; every 429 left no job behind). Writes
benchmarks/results/load.json: counts by status, p50/p95/max latency of the 200s and of the 429s,
throughput, and the CPU time of the stack processes and of the client.

    .venv/bin/python benchmarks/bench_load.py [--requests 100 --concurrency 20 --max-queued 8]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import redis
from _procs import (
    count_by_status,
    machine_info,
    one_frame_set_scene,
    percentile,
    proc_cpu_s,
    register_and_warm_up,
    stack_pids,
    start_local_stack,
    verdict,
    write_result,
)

from services.launch import parse_replicas

RESULTS = Path(__file__).parent / "results" / "load.json"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--requests", type=int, default=100)
    ap.add_argument("--concurrency", type=int, default=20)
    ap.add_argument("--max-queued", type=int, default=8, help="TOOLSIGHT_MAX_QUEUED_JOBS")
    ap.add_argument("--replicas", default="", help="e.g. proposals=2,worker=2")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--cams", default="0,1,3")
    ap.add_argument("--template-views", type=int, default=42)
    ap.add_argument("--timeout-s", type=float, default=120.0, help="per request deadline")
    ap.add_argument(
        "--retries",
        type=int,
        default=0,
        help="a client retries a 429 after its Retry-After up to this many times (0: the "
        "first answer counts)",
    )
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="ts-load-"))
    cams = tuple(int(c) for c in args.cams.split(","))
    scene = one_frame_set_scene(
        tmp / "scene",
        ("scalpel", "forceps"),
        seed=args.seed,
        width=args.width,
        height=args.height,
        cameras=cams,
    )
    ns = f"load-{uuid.uuid4().hex[:6]}"
    stack, start_s = start_local_stack(
        tmp,
        ns,
        replicas=parse_replicas(args.replicas),
        log_level="WARNING",
        extra_env={
            "TOOLSIGHT_MAX_QUEUED_JOBS": str(args.max_queued),
            "TOOLSIGHT_TEMPLATE_VIEWS": str(args.template_views),
            "TOOLSIGHT_ESTIMATE_TIMEOUT_S": str(args.timeout_s),
        },
    )
    print(f"stack ready in {start_s:.1f} s ({len(stack.procs)} processes)")
    try:
        parts = register_and_warm_up(stack.gateway_url, *scene, ready_s=1200)
        pids = stack_pids(stack)
        http = httpx.Client(base_url=stack.gateway_url, timeout=args.timeout_s + 30)

        def one(i: int) -> dict[str, Any]:
            key = f"load-{i}-{uuid.uuid4().hex[:8]}"
            t = time.perf_counter()
            attempts = 0
            while True:
                attempts += 1
                try:
                    r = http.post("/v1/estimate", files=parts, headers={"Idempotency-Key": key})
                except httpx.HTTPError as e:
                    dt = time.perf_counter() - t
                    return {"key": key, "status": None, "error": repr(e), "s": dt}
                if r.status_code != 429 or attempts > args.retries:
                    break
                time.sleep(float(r.headers.get("retry-after", "1")))
            dt = time.perf_counter() - t
            out: dict[str, Any] = {"key": key, "status": r.status_code, "s": dt, "tries": attempts}
            if r.status_code == 200:
                out["job_id"] = r.json()["job_id"]
            elif r.status_code == 429:
                out["retry_after"] = r.headers.get("retry-after")
            else:
                out["body"] = r.text[:500]
            return out

        cpu0, ccpu0, t0 = proc_cpu_s(pids, children=False), time.process_time(), time.perf_counter()
        with ThreadPoolExecutor(args.concurrency) as pool:
            calls = list(pool.map(one, range(args.requests)))
        wall = time.perf_counter() - t0
        stack_cpu, client_cpu = proc_cpu_s(pids, children=False) - cpu0, time.process_time() - ccpu0
        # lost: a 200 that is not its own done job processed once, a 429 that left a job
        r = redis.Redis.from_url(stack.env["TOOLSIGHT_REDIS_URL"])
        lost = []
        for c in calls:
            rec = r.hgetall(f"{ns}:job:{c['key']}")
            if c["status"] == 200:
                by = json.loads(rec.get(b"processed_by", b"[]"))
                if c["job_id"] != c["key"] or rec.get(b"status") != b"done" or len(by) != 1:
                    lost.append(c)
            elif c["status"] == 429 and (rec or not c.get("retry_after")):
                lost.append(c)
        by_status = count_by_status(c["status"] for c in calls)
        ok = [c["s"] for c in calls if c["status"] == 200]
        busy = [c["s"] for c in calls if c["status"] == 429]
        bad = [c for c in calls if c["status"] not in (200, 429)]
        result = {
            "machine": machine_info(),
            "config": {
                **{k: v for k, v in vars(args).items() if k != "out"},
                "processes": len(stack.procs),
            },
            "by_status": by_status,
            "server_errors": sum(1 for c in calls if (c["status"] or 0) >= 500),
            "unanswered": sum(1 for c in calls if c["status"] is None),
            "lost": len(lost),
            "latency_200_s": {
                "p50": percentile(ok, 0.5),
                "p95": percentile(ok, 0.95),
                "max": max(ok, default=None),
                "mean": statistics.fmean(ok) if ok else None,
            },
            "latency_429_s": {"p50": percentile(busy, 0.5), "p95": percentile(busy, 0.95)},
            "wall_s": wall,
            "throughput_done_per_s": len(ok) / wall,
            "attempts_total": sum(c.get("tries", 1) for c in calls),
            "cpu_s": {"stack": stack_cpu, "client": client_cpu},
            "failures": (bad + lost)[:10],
        }
        write_result(args.out, result, ("by_status", "lost", "latency_200_s"))
        print(f"wall {wall:.1f} s, CPU stack {stack_cpu:.1f} s + client {client_cpu:.1f} s")
        return verdict(bool(not bad and not lost and ok), args.out)
    finally:
        stack.stop()


if __name__ == "__main__":
    raise SystemExit(main())
