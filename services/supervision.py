"""Supervision state of `toolsight serve`: restart backoff of its children, and the record the
gateway reads (`/readyz` names a child that is down, `/metrics` counts restarts).

The launcher writes one Redis hash `<namespace>:supervisor` (field = child name, value = JSON
`{"up", "restarts", "exit_code", "down_since", "pid"}`) every second with a short TTL, so a
launcher that is gone leaves no stale "down" behind.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

#: the supervisor hash expires this long after the launcher's last write, s.
STATE_TTL_S = 10
#: a child that ran this long before exiting restarts without backoff, s.
STABLE_AFTER_S = 60.0


def state_key(namespace: str) -> str:
    return f"{namespace}:supervisor"


@dataclass
class Backoff:
    """Exponential restart delay: `base_s * 2**n` capped at `max_s` for the n-th quick exit in a
    row; a child that ran `STABLE_AFTER_S` before exiting starts over at `base_s`."""

    base_s: float = 0.5
    max_s: float = 30.0
    quick_exits: int = 0

    def delay(self, ran_s: float) -> float:
        if ran_s >= STABLE_AFTER_S:
            self.quick_exits = 0
        d = min(self.max_s, self.base_s * 2.0**self.quick_exits)
        self.quick_exits += 1
        return d


@dataclass
class ChildState:
    """What the gateway learns of one supervised child."""

    up: bool = True
    restarts: int = 0
    exit_code: int | None = None
    down_since: float | None = None
    pid: int | None = None

    def to_json(self) -> str:
        return json.dumps(
            {
                "up": self.up,
                "restarts": self.restarts,
                "exit_code": self.exit_code,
                "down_since": self.down_since,
                "pid": self.pid,
            }
        )


def publish(client: Any, namespace: str, states: dict[str, ChildState]) -> None:
    """Write the children's states (best effort: Redis may be the child that is down)."""
    import redis

    key = state_key(namespace)
    try:
        pipe = client.pipeline()
        pipe.delete(key)
        if states:
            pipe.hset(key, mapping={name: s.to_json() for name, s in states.items()})
            pipe.expire(key, STATE_TTL_S)
        pipe.execute()
    except (redis.RedisError, OSError):
        pass


def read_states(client: Any, namespace: str) -> dict[str, dict[str, Any]]:
    """The children's states as the launcher last wrote them ({} without a launcher)."""
    raw = client.hgetall(state_key(namespace))
    out = {}
    for k, v in raw.items():
        name = k.decode() if isinstance(k, bytes) else str(k)
        try:
            out[name] = json.loads(v)
        except ValueError:
            continue
    return out


def down_children(states: dict[str, dict[str, Any]], now: float | None = None) -> list[str]:
    """'<name> (down N s, restart #k pending)' for every child that is down."""
    now = time.time() if now is None else now
    out = []
    for name, s in sorted(states.items()):
        if s.get("up", True):
            continue
        since = s.get("down_since")
        for_s = f"down {now - float(since):.0f} s" if since else "down"
        code = s.get("exit_code")
        out.append(
            f"{name} ({for_s}, exit code {code}, restarts {int(s.get('restarts', 0))})"
            if code is not None
            else f"{name} ({for_s}, restarts {int(s.get('restarts', 0))})"
        )
    return out


class SupervisorCollector:
    """Prometheus collector of the supervision record, read at scrape time:
    `toolsight_supervised_child_up{child}` (1/0) and `toolsight_supervised_restarts_total{child}`
    (nothing when no launcher writes the record or Redis is away)."""

    def __init__(self, client: Any, namespace: str) -> None:
        self.client = client
        self.namespace = namespace

    def collect(self) -> Any:
        import redis
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        try:
            states = read_states(self.client, self.namespace)
        except (redis.RedisError, OSError):
            return
        up = GaugeMetricFamily(
            "toolsight_supervised_child_up",
            "child of toolsight serve running (1) or not",
            labels=["child"],
        )
        restarts = CounterMetricFamily(
            "toolsight_supervised_restarts",
            "restarts of a child of toolsight serve",
            labels=["child"],
        )
        for name, s in sorted(states.items()):
            up.add_metric([name], 1.0 if s.get("up", True) else 0.0)
            restarts.add_metric([name], float(s.get("restarts", 0)))
        yield up
        yield restarts
