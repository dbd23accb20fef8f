"""Chaos soak of `toolsight serve` (issue 16, item 8), bounded, loopback only.

Starts `toolsight serve` (its own redis-server on a free port, free service ports), registers
one instrument of a small synthetic scene, then for `--duration` s sends synchronous
`POST /v1/estimate` of that frame set from `--concurrency` client threads, each request with
its own idempotency key and retried with that key (after Retry-After) on 429/503/504 or a
dropped connection until it gets 200 or `--give-up-s` passes. Meanwhile every ~`--kill-every`
s (uniform +-50 %) a random pipeline worker or stage service gets SIGKILL (serve restarts it),
and once, half way, the serve-run Redis gets SIGTERM (serve restarts it; its append-only file
keeps the jobs). Afterwards, per idempotency key, the job record says whether it was done and
by how many workers.

Figures (benchmarks/results/chaos_soak.json): requests sent, jobs accepted (a job record was
created) / done / lost (accepted, never done) / duplicated (done by more than one worker),
restarts per child (serve's supervision record), every non-200 answer by status, the 5xx
that were not a 503 with Retry-After (unexplained), p50/p95 of the successful requests'
end-to-end time (retries included). Exit status 1 when a job was lost or duplicated or a 5xx
was unexplained.

    .venv/bin/python benchmarks/chaos_soak.py [--duration 600 --concurrency 4 --kill-every 30]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sys
import tempfile
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import redis
from _procs import (
    count_by_status,
    free_port,
    launcher_process,
    machine_info,
    one_frame_set_scene,
    percentile,
    register_and_warm_up,
    verdict,
    write_result,
)

RESULTS = Path(__file__).parent / "results" / "chaos_soak.json"
VICTIMS = ("worker-0", "proposals-0", "association-0", "coarse_pose-0", "refinement-0")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--concurrency", type=int, default=4)
    ap.add_argument("--kill-every", type=float, default=30.0)
    ap.add_argument("--give-up-s", type=float, default=300.0, help="per request, retries included")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    rng = random.Random(args.seed)

    tmp = Path(tempfile.mkdtemp(prefix="ts-chaos-"))
    scene = one_frame_set_scene(
        tmp / "scene", ("scalpel",), seed=5, width=160, height=120, cameras=(0, 1)
    )
    ns = f"chaos-{uuid.uuid4().hex[:6]}"
    redis_url = f"redis://127.0.0.1:{free_port()}/0"
    env = {
        "TOOLSIGHT_REDIS_URL": redis_url,
        "TOOLSIGHT_TEMPLATE_VIEWS": "12",
        "TOOLSIGHT_CLAIM_IDLE_MS": "5000",  # a killed worker's job is reclaimed after 5 s
        "TOOLSIGHT_ESTIMATE_TIMEOUT_S": "30",
        "TOOLSIGHT_LOG_LEVEL": "WARNING",
    }
    serve = [sys.executable, "-m", "toolsight.cli", "serve", "--port-base", "auto",
             "--data-dir", str(tmp / "serve"), "--model-store", str(tmp / "store"),
             "--namespace", ns]  # fmt: skip
    with launcher_process(serve, tmp, env, ready_s=600) as (_, info):
        gateway = info["gateway"]
        r = redis.Redis.from_url(redis_url, socket_timeout=5)
        parts = register_and_warm_up(gateway, *scene, ready_s=600, refine=False)
        http = httpx.Client(base_url=gateway, timeout=60)
        stop_at = time.monotonic() + args.duration
        answers: list[dict[str, Any]] = []
        calls: list[dict[str, Any]] = []
        lock = threading.Lock()

        def one(key: str) -> None:
            t0 = time.monotonic()
            while True:
                try:
                    resp = http.post("/v1/estimate", files=parts, headers={"Idempotency-Key": key})
                    code: int | None = resp.status_code
                    retry_after = resp.headers.get("retry-after")
                    text = resp.text[:300] if code != 200 else ""
                except httpx.HTTPError as e:
                    code, retry_after, text = None, None, repr(e)[:300]
                with lock:
                    answers.append(
                        {"key": key, "status": code, "retry_after": retry_after, "text": text}
                    )
                if code == 200:
                    with lock:
                        calls.append({"key": key, "ok": True, "s": time.monotonic() - t0})
                    return
                if time.monotonic() - t0 > args.give_up_s or code not in (None, 429, 503, 504):
                    with lock:
                        calls.append({"key": key, "ok": False, "s": time.monotonic() - t0})
                    return
                time.sleep(float(retry_after or 1))

        def client_loop(i: int) -> None:
            n = 0
            while time.monotonic() < stop_at:
                one(f"chaos-{i}-{n}-{uuid.uuid4().hex[:6]}")
                n += 1

        kills: list[dict[str, Any]] = []

        def chaos() -> None:
            redis_done = False
            t_start = time.monotonic()
            while True:
                wait = args.kill_every * rng.uniform(0.5, 1.5)
                if time.monotonic() + wait > stop_at:
                    return
                time.sleep(wait)
                if not redis_done and time.monotonic() - t_start > args.duration / 2:
                    try:
                        pid = int(r.info("server")["process_id"])  # type: ignore[index]
                        os.kill(pid, signal.SIGTERM)
                        kills.append(
                            {"t": time.monotonic() - t_start, "child": "redis", "sig": "TERM"}
                        )
                    except (redis.RedisError, OSError) as e:
                        kills.append(
                            {"t": time.monotonic() - t_start, "child": "redis", "error": repr(e)}
                        )
                    redis_done = True
                    continue
                victim = rng.choice(VICTIMS)
                try:
                    state = json.loads(r.hget(f"{ns}:supervisor", victim) or b"{}")
                    os.kill(int(state["pid"]), signal.SIGKILL)
                    kills.append({"t": time.monotonic() - t_start, "child": victim, "sig": "KILL"})
                except (redis.RedisError, OSError, KeyError, ValueError) as e:
                    kills.append(
                        {"t": time.monotonic() - t_start, "child": victim, "error": repr(e)}
                    )

        t0 = time.monotonic()
        chaos_thread = threading.Thread(target=chaos, daemon=True)
        chaos_thread.start()
        with ThreadPoolExecutor(args.concurrency) as pool:
            list(pool.map(client_loop, range(args.concurrency)))
        wall = time.monotonic() - t0
        chaos_thread.join(timeout=5)
        time.sleep(5)
        keys = sorted({a["key"] for a in answers})
        accepted = done = lost = dup = 0
        lost_keys, dup_keys = [], []
        for key in keys:
            rec = r.hgetall(f"{ns}:job:{key}")
            if not rec:
                continue
            accepted += 1
            by = json.loads(rec.get(b"processed_by", b"[]"))
            if rec.get(b"status") == b"done":
                done += 1
                if len(by) > 1:
                    dup += 1
                    dup_keys.append(key)
            else:
                lost += 1
                lost_keys.append((key, rec.get(b"status", b"?").decode()))
        states = {k.decode(): json.loads(v) for k, v in r.hgetall(f"{ns}:supervisor").items()}
        by_status = count_by_status(a["status"] for a in answers)
        unexplained = [
            a for a in answers
            if a["status"] is not None and a["status"] >= 500
            and not (a["status"] == 503 and a["retry_after"])
            and a["status"] != 504
        ]  # fmt: skip
        ok_s = [c["s"] for c in calls if c["ok"]]
        result = {
            "machine": machine_info(),
            "config": {k: v for k, v in vars(args).items() if k != "out"},
            "wall_s": wall,
            "requests": len(keys),
            "answers_by_status": by_status,
            "jobs": {"accepted": accepted, "done": done, "lost": lost, "duplicated": dup},
            "requests_given_up": sum(1 for c in calls if not c["ok"]),
            "kills": kills,
            "restarts": {k: v.get("restarts", 0) for k, v in sorted(states.items())},
            "unexplained_5xx": unexplained[:20],
            "n_unexplained_5xx": len(unexplained),
            "latency_ok_s": {
                "p50": percentile(ok_s, 0.5),
                "p95": percentile(ok_s, 0.95),
                "max": max(ok_s, default=None),
            },
            "lost_keys": lost_keys[:20],
            "duplicated_keys": dup_keys[:20],
            "non_200_samples": [a for a in answers if a["status"] != 200][:20],
        }
        shown = ("jobs", "restarts", "answers_by_status", "n_unexplained_5xx", "latency_ok_s")
        write_result(args.out, result, shown)
        return verdict(lost == 0 and dup == 0 and not unexplained, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
