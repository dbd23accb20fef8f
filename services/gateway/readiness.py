"""What the gateway's `/readyz` checks beyond itself: every stage answers its `/readyz` within
a bound (a frozen or dead stage is named), and no child of `toolsight serve` is down (its
supervision record in Redis). The answer is cached for a second: probes and scrapers may call
often, and a stage that hangs must not hold every probe for the bound."""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import redis

from services.common.settings import Settings
from services.supervision import down_children, read_states

#: the stages the pipeline worker calls, by settings name (the templates service serves
#: template sets on request; no estimate depends on it).
STAGES = ("proposals", "association", "coarse_pose", "refinement")
_CACHE_S = 1.0


def _not_a_probe(record: logging.LogRecord) -> bool:
    return "/readyz" not in record.getMessage()


class StackReadiness:
    """`reason()`: None when every stage has a replica that answers and no supervised child is
    down, else what is wrong (stage names, URLs, the children down)."""

    def __init__(self, settings: Settings, client: redis.Redis) -> None:
        self.settings = settings
        self.redis = client
        self.timeout_s = settings.stage_probe_timeout_s
        self.targets = [(stage, url) for stage in STAGES for url in settings.urls(stage)]
        self._pool = ThreadPoolExecutor(max_workers=len(self.targets), thread_name_prefix="probe")
        self._http = httpx.Client(timeout=httpx.Timeout(self.timeout_s))
        self._lock = threading.Lock()
        self._cached: tuple[float, str | None] = (-1e9, None)
        # httpx logs every request at INFO: the probes would flood the gateway's log
        logging.getLogger("httpx").addFilter(_not_a_probe)

    def _probe(self, url: str) -> str | None:
        """None when the stage answers its /readyz (200, or 401 when health is closed)."""
        try:
            r = self._http.get(f"{url}/readyz")
        except httpx.TimeoutException:
            return f"no answer within {self.timeout_s:g} s"
        except httpx.TransportError as e:
            return f"unreachable ({type(e).__name__})"
        if r.status_code in (200, 401):
            return None
        try:
            why = str(r.json().get("reason", r.status_code))
        except ValueError:
            why = f"HTTP {r.status_code}"
        return f"not ready: {why[:200]}"

    def _compute(self) -> str | None:
        problems = []
        try:
            down = down_children(read_states(self.redis, self.settings.namespace))
        except redis.RedisError:
            down = []
        if down:
            problems.append("down: " + ", ".join(down))
        results = list(self._pool.map(lambda t: (t[0], t[1], self._probe(t[1])), self.targets))
        for stage in STAGES:
            mine = [(url, why) for s, url, why in results if s == stage]
            if mine and all(why is not None for _, why in mine):
                problems.append(f"stage {stage}: " + "; ".join(f"{url} {why}" for url, why in mine))
        return " | ".join(problems) if problems else None

    def reason(self) -> str | None:
        with self._lock:
            at, cached = self._cached
            if time.monotonic() - at < _CACHE_S:
                return cached
            out = self._compute()
            self._cached = (time.monotonic(), out)
            return out
