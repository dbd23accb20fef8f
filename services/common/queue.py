"""Redis Streams job queue: consumer groups, at-least-once delivery, idempotent jobs.

- `submit` creates the job record and adds the stream entry atomically (one Lua script); a
  job id that already exists is not queued again (the caller's idempotency key: a retry returns
  the stored job and, once done, its result).
- `read` = XREADGROUP; first it reclaims entries pending longer than `claim_idle_ms` on a dead
  consumer (XAUTOCLAIM). While a job runs, `heartbeat` re-claims it for its own consumer so a
  slow job is not taken over.
- A bounded queue (`submit(capacity=...)`) counts unfinished jobs in `ns:inflight:<name>` (a
  sorted set scored by deadline, so a job lost with its worker frees its slot at its deadline);
  at capacity `submit` raises `QueueFullError`. `terminate` cancels / expires a job; `forget`
  drops a finished one so a retry with its id runs anew. Workers record a heartbeat in
  `ns:consumers:<name>` (`beat`, `live_consumers`).
- `complete` stores the result, *then* acks (XACK) and wakes waiters; `fail` likewise. A job
  whose result is already stored (redelivered after a crash between store and ack) is only
  acked (`already_done`), so its work is done once.
- The stream stays bounded: after a job finishes, `trim` (at most once a second per process)
  drops entries every group has both delivered and acked (XTRIM MINID below the oldest
  pending or undelivered entry: a pending entry is never trimmed), keeping the newest
  `keep_recent` for listings. Job records expire `job_ttl_s` after their last change.

Job record `ns:job:<id>` (hash): status (queued/running/done/failed/cancelled/expired), kind,
request (JSON), created_at, updated_at, deadline (epoch s, 0 = none), attempts, consumer,
processed_by (JSON list of consumers that completed it), result (JSON), error, error_code.
Payloads are versioned JSON, never pickle.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import redis

from services.common.codec import PAYLOAD_VERSION

if TYPE_CHECKING:
    from services.common.settings import Settings

JOB_ID = re.compile(r"^[A-Za-z0-9_.:\-]{1,128}$")
#: job id prefixes the services use for their own jobs; a client's id may not start with one.
RESERVED_JOB_PREFIXES = ("register-",)

#: statuses after which a job never runs again.
TERMINAL = ("done", "failed", "cancelled", "expired")

# KEYS: job record, stream, in-flight set (member job id, score = deadline, epoch s).
# ARGV: kind, request, now, ttl, payload version, job id, capacity (0 = unbounded), deadline,
# fingerprint (hash of what the client sent; "" = none).
# Returns 1 queued, 0 the id exists (nothing queued), -1 at capacity (nothing queued).
_SUBMIT = """
if redis.call('EXISTS', KEYS[1]) == 1 then return 0 end
local cap = tonumber(ARGV[7])
if cap > 0 then
  redis.call('ZREMRANGEBYSCORE', KEYS[3], '-inf', ARGV[3])
  if redis.call('ZCARD', KEYS[3]) >= cap then return -1 end
  redis.call('ZADD', KEYS[3], ARGV[8], ARGV[6])
end
redis.call('HSET', KEYS[1], 'status', 'queued', 'kind', ARGV[1], 'request', ARGV[2],
           'created_at', ARGV[3], 'updated_at', ARGV[3], 'attempts', 0, 'deadline', ARGV[8],
           'fingerprint', ARGV[9])
redis.call('EXPIRE', KEYS[1], ARGV[4])
local eid = redis.call('XADD', KEYS[2], '*', 'v', ARGV[5], 'job_id', ARGV[6], 'kind', ARGV[1])
redis.call('HSET', KEYS[1], 'entry_id', eid)
return 1
"""

# KEYS: job record, in-flight set, done list. ARGV: new status, error, code, now, job id.
# Sets a terminal status unless the job already has one; 1 when it did.
_TERMINATE = """
local st = redis.call('HGET', KEYS[1], 'status')
if not st or st == 'done' or st == 'failed' or st == 'cancelled' or st == 'expired' then
  return 0
end
redis.call('HSET', KEYS[1], 'status', ARGV[1], 'error', ARGV[2], 'error_code', ARGV[3],
           'updated_at', ARGV[4])
redis.call('ZREM', KEYS[2], ARGV[5])
redis.call('RPUSH', KEYS[3], '1')
redis.call('EXPIRE', KEYS[3], 60)
return 1
"""


def _entry_id(raw: bytes | str) -> tuple[int, int]:
    text = raw.decode() if isinstance(raw, bytes) else raw
    ms, _, seq = text.partition("-")
    return int(ms), int(seq or 0)


class QueueFullError(RuntimeError):
    """The queue holds its capacity of unfinished jobs; retry later."""


def consumer_name() -> str:
    """A consumer name unique to this process: host-pid-random."""
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def check_job_id(job_id: str) -> str:
    if not isinstance(job_id, str) or not JOB_ID.match(job_id):
        shown = (
            repr(job_id[:40]) + f"... ({len(job_id)} characters)"
            if len(job_id) > 40
            else (repr(job_id))
        )
        raise ValueError(
            f"job_id: must be 1-128 characters of letters, digits and _.:- , got {shown}"
        )
    return job_id


def check_client_job_id(job_id: str) -> str:
    """`check_job_id`, and not in a namespace the services reserve (`RESERVED_JOB_PREFIXES`)."""
    check_job_id(job_id)
    for prefix in RESERVED_JOB_PREFIXES:
        if job_id.startswith(prefix):
            raise ValueError(f"job_id: ids starting with {prefix!r} are reserved")
    return job_id


@dataclass
class Delivery:
    """One stream entry handed to this consumer."""

    entry_id: str
    job_id: str
    kind: str


class JobQueue:
    """One stream (`ns:stream:<name>`) with one consumer group (`group`)."""

    def __init__(
        self,
        client: redis.Redis,
        namespace: str,
        name: str,
        group: str,
        *,
        job_ttl_s: int = 86400,
        claim_idle_ms: int = 60000,
        keep_recent: int = 400,
    ) -> None:
        self.r = client
        self.ns = namespace
        self.stream = f"{namespace}:stream:{name}"
        self.group = group
        self.job_ttl_s = int(job_ttl_s)
        self.claim_idle_ms = int(claim_idle_ms)
        self.inflight_key = f"{namespace}:inflight:{name}"
        self.consumers_key = f"{namespace}:consumers:{name}"
        self.keep_recent = int(keep_recent)
        self._last_trim = 0.0
        self._submit = self.r.register_script(_SUBMIT)
        self._terminate = self.r.register_script(_TERMINATE)

    # --- producer side -------------------------------------------------------------------

    def job_key(self, job_id: str) -> str:
        return f"{self.ns}:job:{job_id}"

    def _done_key(self, job_id: str) -> str:
        return f"{self.ns}:job:{job_id}:done"

    def submit(
        self,
        job_id: str,
        kind: str,
        request: dict[str, Any],
        *,
        capacity: int = 0,
        deadline: float | None = None,
        fingerprint: str = "",
    ) -> bool:
        """Create job `job_id` and queue it; False when the id exists (nothing is queued).

        capacity: at most this many unfinished jobs with a live deadline (0 = unbounded).
        deadline: epoch seconds after which the job is dropped unfinished (status expired).
        fingerprint: a hash of the client's request, stored with the job (an idempotency key
            reused with another request is told apart by it).

        Raises:
            QueueFullError: `capacity` unfinished jobs are queued or running.
        """
        check_job_id(job_id)
        now = time.time()
        if capacity > 0 and deadline is None:
            raise ValueError("a bounded submit needs a deadline (it frees the slot)")
        created = self._submit(
            keys=[self.job_key(job_id), self.stream, self.inflight_key],
            args=[
                kind,
                json.dumps(request),
                f"{now:.6f}",
                self.job_ttl_s,
                PAYLOAD_VERSION,
                job_id,
                int(capacity),
                f"{deadline:.6f}" if deadline is not None else "0",
                fingerprint,
            ],
        )
        if int(created) < 0:
            raise QueueFullError(f"{capacity} jobs are queued or running")
        return bool(created)

    def inflight(self) -> int:
        """Unfinished jobs of a bounded queue whose deadline has not passed."""
        return int(self.r.zcount(self.inflight_key, f"({time.time():.6f}", "+inf"))

    def terminate(self, job_id: str, status: str, error: str, code: int) -> bool:
        """Give an unfinished job a terminal status (`cancelled`, `expired`) and wake waiters;
        False when it had one already (or is unknown)."""
        check_job_id(job_id)
        if status not in TERMINAL:
            raise ValueError(f"status must be one of {TERMINAL}, got {status!r}")
        return bool(
            self._terminate(
                keys=[self.job_key(job_id), self.inflight_key, self._done_key(job_id)],
                args=[status, error, str(code), f"{time.time():.6f}", job_id],
            )
        )

    def forget(self, job_id: str) -> None:
        """Delete a finished job and its stream entry, so its id can be submitted again (a
        retry of a failed / cancelled / expired job runs it anew)."""
        check_job_id(job_id)
        eid = self.r.hget(self.job_key(job_id), "entry_id")
        pipe = self.r.pipeline()
        if eid is not None:
            pipe.xack(self.stream, self.group, eid)
            pipe.xdel(self.stream, eid)
        pipe.delete(self.job_key(job_id), self._done_key(job_id))
        pipe.zrem(self.inflight_key, job_id)
        pipe.execute()

    def live_error(self, job_id: str) -> str | None:
        """None while the job may keep running; else why not (`cancelled`, `expired`)."""
        st, deadline = self.r.hmget(self.job_key(job_id), ["status", "deadline"])
        status = st.decode() if isinstance(st, bytes) else st
        if status in ("cancelled", "expired"):
            return str(status)
        if deadline is not None and 0 < float(deadline) < time.time():
            return "expired"
        return None

    def job(self, job_id: str) -> dict[str, Any] | None:
        """The job record (result/request parsed from JSON), or None."""
        check_job_id(job_id)
        raw = self.r.hgetall(self.job_key(job_id))
        if not raw:
            return None
        d: dict[str, Any] = {
            (k.decode() if isinstance(k, bytes) else k): (v.decode() if isinstance(v, bytes) else v)
            for k, v in raw.items()
        }
        for k in ("request", "result", "processed_by"):
            if k in d:
                d[k] = json.loads(d[k])
        d["attempts"] = int(d.get("attempts", 0))
        d["job_id"] = job_id
        return d

    def wait(self, job_id: str, timeout_s: float) -> dict[str, Any] | None:
        """Block until the job is done/failed or `timeout_s` passes; the record or None."""
        deadline = time.monotonic() + timeout_s
        while True:
            rec = self.job(job_id)
            if rec is None or rec["status"] in TERMINAL:
                return rec
            left = deadline - time.monotonic()
            if left <= 0:
                return rec
            got = self.r.blpop([self._done_key(job_id)], timeout=min(left, 1.0))
            if got is not None:  # pass the wake-up on to any other waiter
                pipe = self.r.pipeline()
                pipe.rpush(self._done_key(job_id), b"1")
                pipe.expire(self._done_key(job_id), 60)
                pipe.execute()

    # --- consumer side -------------------------------------------------------------------

    def ensure_group_retrying(self, stop: threading.Event, period_s: float = 1.0) -> bool:
        """`ensure_group`, retried while Redis is unreachable; False if `stop` was set."""
        while not stop.is_set():
            try:
                self.ensure_group()
                return True
            except redis.ConnectionError:
                stop.wait(period_s)
        return False

    def read_or_wait(
        self, consumer: str, stop: threading.Event, block_ms: int = 500
    ) -> list[Delivery]:
        """`read`, or [] after a pause while Redis is unreachable (the worker keeps running)."""
        try:
            self.beat(consumer)
            return self.read(consumer, block_ms=block_ms)
        except redis.ConnectionError:
            stop.wait(1.0)
            return []
        except redis.ResponseError as e:
            # Redis lost its data (restart without persistence, FLUSHALL): the stream and the
            # group are gone (NOGROUP), or a blocked read was cut off (UNBLOCKED)
            if "NOGROUP" not in str(e) and "UNBLOCKED" not in str(e):
                raise
            try:
                self.ensure_group()
            except redis.RedisError:
                stop.wait(1.0)
            return []

    def ensure_group(self) -> None:
        try:
            self.r.xgroup_create(self.stream, self.group, id="0", mkstream=True)
        except redis.ResponseError as e:
            if "BUSYGROUP" not in str(e):
                raise

    def _deliveries(self, entries: Any) -> list[Delivery]:
        out = []
        for entry_id, fields in entries or []:
            if not fields:  # deleted entry
                self.r.xack(self.stream, self.group, entry_id)
                continue
            f = {
                (k.decode() if isinstance(k, bytes) else k): (
                    v.decode() if isinstance(v, bytes) else v
                )
                for k, v in fields.items()
            }
            eid = entry_id.decode() if isinstance(entry_id, bytes) else entry_id
            if f.get("v") != str(PAYLOAD_VERSION):
                self.r.xack(self.stream, self.group, eid)  # not ours to process; drop it
                continue
            out.append(Delivery(eid, f["job_id"], f.get("kind", "")))
        return out

    def read(self, consumer: str, block_ms: int = 1000, count: int = 1) -> list[Delivery]:
        """Reclaimed stale entries first, else new ones (blocking up to `block_ms`)."""
        res: Any = self.r.xautoclaim(
            self.stream, self.group, consumer, self.claim_idle_ms, start_id="0-0", count=count
        )
        claimed = self._deliveries(res[1] if len(res) > 1 else [])
        if claimed:
            return claimed
        got: Any = self.r.xreadgroup(
            self.group, consumer, {self.stream: ">"}, count=count, block=block_ms
        )
        entries = got[0][1] if got else []
        return self._deliveries(entries)

    def start(self, d: Delivery, consumer: str) -> dict[str, Any] | None:
        """Mark the job running (attempts + 1); None when its record is gone (expired)."""
        key = self.job_key(d.job_id)
        pipe = self.r.pipeline()
        pipe.exists(key)
        pipe.hincrby(key, "attempts", 1)
        pipe.hset(key, mapping={"consumer": consumer, "updated_at": f"{time.time():.6f}"})
        exists = pipe.execute()[0]
        if not exists:
            self.r.delete(key)  # hincrby re-created it
            self.ack(d)
            return None
        rec = self.job(d.job_id)
        if rec is not None and rec["status"] not in TERMINAL:
            self.r.hset(key, "status", "running")
        return rec

    @staticmethod
    def already_done(rec: dict[str, Any]) -> bool:
        return rec.get("status") in TERMINAL

    def begin(self, d: Delivery, consumer: str, max_attempts: int) -> dict[str, Any] | str:
        """`start` a delivery of a worker: the job's record to run, or the outcome when there
        is nothing to run: "skipped" (its record is gone, or its result was stored before this
        redelivery: acked only), "failed" (past `max_attempts`: failed with 500)."""
        rec = self.start(d, consumer)
        if rec is None:
            return "skipped"
        if self.already_done(rec):  # redelivered after its result was stored: ack only
            self.ack(d)
            return "skipped"
        if rec["attempts"] > max_attempts:
            self.fail(d, consumer, f"gave up after {rec['attempts'] - 1} attempts", 500)
            return "failed"
        return rec

    @contextmanager
    def heartbeat(self, d: Delivery, consumer: str, period_s: float) -> Iterator[None]:
        """Keep re-claiming the entry for `consumer` while the body runs (resets its idle
        time, so `read` of another consumer does not take a slow job over)."""
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(period_s):
                try:
                    self.r.xclaim(self.stream, self.group, consumer, 0, [d.entry_id], justid=True)
                    self.beat(consumer)
                except redis.RedisError:
                    pass

        t = threading.Thread(target=beat, daemon=True)
        t.start()
        try:
            yield
        finally:
            stop.set()
            t.join(timeout=1.0)

    def complete(self, d: Delivery, consumer: str, result: dict[str, Any]) -> None:
        """Store the result, then ack the entry, then wake waiters."""
        self._finish(d, consumer, {"status": "done", "result": json.dumps(result)})

    def fail(self, d: Delivery, consumer: str, error: str, code: int = 500) -> None:
        self._finish(d, consumer, {"status": "failed", "error": error, "error_code": str(code)})

    def _finish(self, d: Delivery, consumer: str, fields: dict[str, Any]) -> None:
        key = self.job_key(d.job_id)
        if not self.r.exists(key):  # forgotten meanwhile (its instrument deleted): no revival
            self.ack(d)
            return
        raw = self.r.hget(key, "processed_by")
        done_by = json.loads(raw) if raw else []
        done_by.append(consumer)
        fields = {**fields, "processed_by": json.dumps(done_by), "updated_at": f"{time.time():.6f}"}
        self.r.hset(key, mapping=fields)  # type: ignore[arg-type]  # stored first ...
        self.r.expire(key, self.job_ttl_s)
        self.r.zrem(self.inflight_key, d.job_id)
        self.ack(d)  # ... acked after
        pipe = self.r.pipeline()
        pipe.rpush(self._done_key(d.job_id), b"1")
        pipe.expire(self._done_key(d.job_id), 60)
        pipe.execute()
        self.maybe_trim()

    def ack(self, d: Delivery) -> None:
        self.r.xack(self.stream, self.group, d.entry_id)

    def trim(self) -> int:
        """Drop stream entries that every consumer group has delivered and acked, keeping the
        newest `keep_recent`; returns how many were dropped. Safe against concurrent use: ids
        only grow, pending entries only shrink, so the bound computed here stays safe."""
        groups: Any = self.r.xinfo_groups(self.stream)
        if not groups:
            return 0
        bound: tuple[int, int] | None = None
        for g in groups:
            name = g["name"].decode() if isinstance(g["name"], bytes) else g["name"]
            last = _entry_id(g["last-delivered-id"])
            nxt = (last[0], last[1] + 1)  # everything up to last-delivered was delivered
            summary: Any = self.r.xpending(self.stream, name)
            if summary and int(summary.get("pending", 0)) > 0 and summary.get("min"):
                nxt = min(nxt, _entry_id(summary["min"]))  # ... and is acked below the oldest
            bound = nxt if bound is None else min(bound, nxt)
        assert bound is not None
        if self.keep_recent > 0:
            recent: Any = self.r.xrevrange(self.stream, count=self.keep_recent)
            if len(recent) < self.keep_recent:
                return 0
            bound = min(bound, _entry_id(recent[-1][0]))
        return int(self.r.xtrim(self.stream, minid=f"{bound[0]}-{bound[1]}", approximate=False))

    def maybe_trim(self, period_s: float = 1.0) -> None:
        """`trim`, at most once per `period_s` in this process (best effort)."""
        now = time.monotonic()
        if now - self._last_trim < period_s:
            return
        self._last_trim = now
        try:
            self.trim()
        except redis.ResponseError:
            pass  # no stream / group (yet)

    def beat(self, consumer: str) -> None:
        """Record that `consumer` is alive (`ns:consumers:<name>`, scored by time): every
        `read_or_wait` and every job heartbeat. (XINFO CONSUMERS cannot tell: Redis 7.0 lists
        a consumer only once something was delivered to it.)"""
        self.r.zadd(self.consumers_key, {consumer: time.time()})

    def live_consumers(self, max_idle_ms: int) -> int:
        """Consumers seen within `max_idle_ms` (older entries are dropped)."""
        since = time.time() - max_idle_ms / 1000
        pipe = self.r.pipeline()
        pipe.zremrangebyscore(self.consumers_key, "-inf", f"({since - 3600:.6f}")
        pipe.zcount(self.consumers_key, f"{since:.6f}", "+inf")
        return int(pipe.execute()[1])

    def pending_count(self) -> int:
        info = self.r.xpending(self.stream, self.group)
        return int(info["pending"]) if isinstance(info, dict) else 0


def run_until_signalled(loop: Callable[[Settings, threading.Event], None]) -> None:
    """Run a queue worker's `loop(settings, stop)` with the environment's settings; SIGINT and
    SIGTERM set `stop`, so the worker finishes (and acks) the entry in hand before exiting."""
    from services.common.settings import get_settings

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    loop(get_settings(), stop)
