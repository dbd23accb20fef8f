"""Redis memory before/after N estimate jobs (issue 16, item 6), loopback only.

Starts the stack with the `toolsight serve` launcher on free ports with its own redis-server,
registers one instrument of a tiny synthetic scene (one camera, `--width`x`--height`, 12
template views), warms up, then runs `--jobs` synchronous `POST /v1/estimate` of that frame set
(the cheapest real job path: every stage runs; refinement off) from `--concurrency` client
threads, each with its own idempotency key. Redis is measured (INFO memory `used_memory`,
DBSIZE, the estimate stream's XLEN, job records and frame-set keys) after the warm-up, after
the jobs, and again once the job and frame TTLs (`--job-ttl-s`, `--frame-ttl-s`) have passed.
Writes benchmarks/results/redis_memory.json.

    .venv/bin/python benchmarks/bench_redis_memory.py [--jobs 1000 --concurrency 4]
"""

from __future__ import annotations

import argparse
import json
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
    register_and_warm_up,
    start_local_stack,
    verdict,
    write_result,
)

RESULTS = Path(__file__).parent / "results" / "redis_memory.json"


def _snapshot(r: redis.Redis, ns: str) -> dict[str, Any]:
    mem: Any = r.info("memory")
    stream = f"{ns}:stream:estimate"
    return {
        "used_memory_bytes": int(mem["used_memory"]),
        "dbsize": int(r.dbsize()),  # type: ignore[arg-type]
        "estimate_stream_len": int(r.xlen(stream)) if r.exists(stream) else 0,  # type: ignore[arg-type]
        "job_records": sum(1 for k in r.scan_iter(f"{ns}:job:*", count=1000) if k.count(b":") == 2),
        "frame_keys": sum(1 for _ in r.scan_iter(f"{ns}:fs:*", count=1000)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=1000)
    ap.add_argument("--concurrency", type=int, default=4)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--job-ttl-s", type=int, default=60, help="TOOLSIGHT_JOB_TTL_S")
    ap.add_argument("--frame-ttl-s", type=int, default=60, help="TOOLSIGHT_FRAME_TTL_S")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="ts-redis-mem-"))
    scene = one_frame_set_scene(
        tmp / "scene", ("scalpel",), seed=3, width=args.width, height=args.height, cameras=(0,)
    )
    ns = f"mem-{uuid.uuid4().hex[:6]}"
    stack, start_s = start_local_stack(
        tmp,
        ns,
        log_level="WARNING",
        extra_env={
            "TOOLSIGHT_TEMPLATE_VIEWS": "12",
            "TOOLSIGHT_JOB_TTL_S": str(args.job_ttl_s),
            "TOOLSIGHT_FRAME_TTL_S": str(args.frame_ttl_s),
            "TOOLSIGHT_MAX_QUEUED_JOBS": str(max(32, 2 * args.concurrency)),
        },
    )
    print(f"stack ready in {start_s:.1f} s", flush=True)
    try:
        r = redis.Redis.from_url(stack.config.redis_url)
        parts = register_and_warm_up(stack.gateway_url, *scene, ready_s=600, refine=False)
        before = _snapshot(r, ns)
        http = httpx.Client(base_url=stack.gateway_url, timeout=120)

        def one(i: int) -> int:
            key = f"mem-{i}-{uuid.uuid4().hex[:8]}"
            return http.post(
                "/v1/estimate", files=parts, headers={"Idempotency-Key": key}
            ).status_code

        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.concurrency) as pool:
            codes = list(pool.map(one, range(args.jobs)))
        wall = time.perf_counter() - t0
        after = _snapshot(r, ns)
        print(f"{args.jobs} jobs in {wall:.1f} s: {json.dumps(after)}", flush=True)
        time.sleep(max(args.job_ttl_s, args.frame_ttl_s) + 5)
        after_ttl = _snapshot(r, ns)
        by_status = count_by_status(codes)
        result = {
            "machine": machine_info(),
            "config": {k: v for k, v in vars(args).items() if k != "out"},
            "by_status": by_status,
            "wall_s": wall,
            "before": before,
            "after_jobs": after,
            "after_ttls": after_ttl,
            "growth_bytes_after_jobs": after["used_memory_bytes"] - before["used_memory_bytes"],
            "growth_bytes_after_ttls": after_ttl["used_memory_bytes"] - before["used_memory_bytes"],
        }
        write_result(args.out, result, ("by_status", "before", "after_ttls"))
        ok = by_status == {"200": args.jobs} and after["estimate_stream_len"] <= 400 + 1
        return verdict(ok, args.out)
    finally:
        stack.stop()


if __name__ == "__main__":
    raise SystemExit(main())
