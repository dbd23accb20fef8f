"""Local launcher: Redis (if none is reachable), every service as uvicorn on loopback, both workers.

`python -m services.launch [--replicas proposals=2,...] [--port-base 8000] [--model-store DIR]`
(also `toolsight serve ...`). Starts everything, waits until every `/readyz` answers 200 (or fails
naming the service and showing its log tail), then supervises until SIGINT/SIGTERM and stops
every process it started, workers first and its own Redis last.

Supervision: a child that exits after startup is restarted with exponential backoff
(0.5 s doubling to 30 s; a child that ran 60 s starts over), logged with its restart count; the
stack never stops because one child died. The launcher-run Redis is restarted the same way; an
external Redis is waited for (the children reconnect on their own). The children's states go
to Redis (`services.supervision`): the gateway's `/readyz` names a child that is down and its
`/metrics` counts restarts.

Every start generates an internal token (`TOOLSIGHT_INTERNAL_TOKEN`, unless one is given) that
the stage services require and the pipeline worker sends.

Replicas of a stage listen on consecutive ports `port_base + 10*k + offset` (k = 0, 1, ...); the
comma-separated list of a stage's URLs is passed to every process as `TOOLSIGHT_<STAGE>_URL`
and the pipeline worker spreads its calls over it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any
from urllib.parse import urlsplit

from services.common.settings import DEFAULT_PORTS
from services.supervision import Backoff, ChildState, publish

DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/0"
REPO_ROOT = Path(__file__).resolve().parent.parent
LOG_TAIL_LINES = 40


@dataclass(frozen=True)
class ServiceSpec:
    """One HTTP service: its uvicorn module (`<module>:app`) and port offset from the base."""

    name: str
    module: str
    port_offset: int
    url_env: str | None  # env var through which other processes find it (None: nobody calls it)


@dataclass(frozen=True)
class WorkerSpec:
    """One queue worker: a `python -m <module>` process without HTTP."""

    name: str
    module: str


def _spec(name: str, url_env: str | None) -> ServiceSpec:
    offset = DEFAULT_PORTS[name] - DEFAULT_PORTS["gateway"]
    return ServiceSpec(name, f"services.{name}.app", offset, url_env)


#: Every HTTP service, gateway first; ports follow services.common.settings.DEFAULT_PORTS.
SERVICES: tuple[ServiceSpec, ...] = (
    _spec("gateway", None),
    _spec("templates", "TOOLSIGHT_TEMPLATES_URL"),
    _spec("proposals", "TOOLSIGHT_PROPOSALS_URL"),
    _spec("association", "TOOLSIGHT_ASSOCIATION_URL"),
    _spec("coarse_pose", "TOOLSIGHT_COARSE_POSE_URL"),
    _spec("refinement", "TOOLSIGHT_REFINEMENT_URL"),
)
WORKERS: tuple[WorkerSpec, ...] = (
    WorkerSpec("worker", "services.worker"),
    WorkerSpec("templates_worker", "services.templates.worker"),
)
DEFAULT_PORT_BASE = DEFAULT_PORTS["gateway"]
REPLICA_PORT_STRIDE = 10


class LaunchError(RuntimeError):
    """The stack could not be started; the message names the process and shows its log tail."""


class _StopRequested(Exception):
    """Raised from the SIGINT/SIGTERM handler to unwind startup or the run loop."""


def parse_replicas(text: str) -> dict[str, int]:
    """`"proposals=2,coarse_pose=3"` -> `{"proposals": 2, "coarse_pose": 3}` (names validated)."""
    known = {s.name for s in SERVICES} | {w.name for w in WORKERS}
    out: dict[str, int] = {}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        name, sep, count = item.partition("=")
        name = name.strip()
        if not sep or name not in known:
            raise ValueError(
                f"--replicas: expected NAME=N with NAME in {sorted(known)}, got {item!r}"
            )
        try:
            n = int(count)
        except ValueError:
            raise ValueError(f"--replicas: {name}: expected an integer, got {count!r}") from None
        if n < 1:
            raise ValueError(f"--replicas: {name}: expected at least 1, got {n}")
        out[name] = n
    return out


def service_ports(port_base: int, replicas: Mapping[str, int]) -> dict[str, list[int]]:
    """Ports of every replica of every HTTP service: `port_base + 10*k + offset`."""
    return {
        s.name: [
            port_base + REPLICA_PORT_STRIDE * k + s.port_offset
            for k in range(replicas.get(s.name, 1))
        ]
        for s in SERVICES
    }


def _port_free(host: str, port: int) -> bool:
    """Whether a server could listen on `port` now. SO_REUSEADDR as uvicorn and redis-server
    bind: sockets of a stack just stopped linger in TIME-WAIT, which does not block them."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def find_free_port_base(
    host: str, replicas: Mapping[str, int], rng: random.Random | None = None
) -> int:
    """A port base (multiple of 10 in 20000-31990) whose every service port is free on `host`.

    The range stays below Linux's default ephemeral range (32768-60999): a port found free
    there can be taken by any outgoing connection before the service binds it."""
    rng = rng or random.Random()
    for _ in range(200):
        base = rng.randrange(2000, 3200) * 10
        ports = [p for ps in service_ports(base, replicas).values() for p in ps]
        if all(_port_free(host, p) for p in ports):
            return base
    raise LaunchError(f"no free port base found on {host} for ports {replicas}")


def redis_reachable(url: str, timeout_s: float = 1.0) -> bool:
    """True when a Redis server answers PING at `url`."""
    import redis

    client = redis.Redis.from_url(url, socket_connect_timeout=timeout_s, socket_timeout=timeout_s)
    try:
        return bool(client.ping())
    except (redis.RedisError, OSError):
        return False
    finally:
        client.close()


def _tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "(no log)"
    kept = text.splitlines()[-lines:]
    return "\n".join("    " + line for line in kept) if kept else "    (empty log)"


def _set_pdeathsig() -> None:
    """Linux: the child gets SIGTERM if the launcher dies without cleaning up (e.g. SIGKILL)."""
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass
class Proc:
    """One started process with its log file, and its supervision state."""

    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen[bytes]
    url: str | None = None
    log_file: IO[bytes] | None = None
    env: dict[str, str] = field(default_factory=dict)
    started_at: float = field(default_factory=time.monotonic)
    restart_at: float | None = None  # monotonic time of the pending restart (None: running)
    backoff: Backoff = field(default_factory=Backoff)
    state: ChildState = field(default_factory=ChildState)


@dataclass
class StackConfig:
    """What to start. `port_base=None` picks free ports."""

    replicas: dict[str, int] = field(default_factory=dict)
    port_base: int | None = DEFAULT_PORT_BASE
    host: str = "127.0.0.1"
    redis_url: str = DEFAULT_REDIS_URL
    model_store: Path = Path("model_store")
    models_dir: Path | None = None
    data_dir: Path = Path("runs/serve")
    namespace: str | None = None
    log_level: str = "INFO"
    ready_timeout_s: float = 180.0
    extra_env: dict[str, str] = field(default_factory=dict)


class Stack:
    """The processes of one local deployment. Use as a context manager or call start()/stop()."""

    def __init__(self, config: StackConfig) -> None:
        self.config = config
        self.procs: list[Proc] = []
        self.redis_proc: Proc | None = None
        self.port_base: int | None = None
        self.urls: dict[str, list[str]] = {}
        self.env: dict[str, str] = {}
        self._state_client: Any = None
        self._waiting_for_redis = False

    # -- public ----------------------------------------------------------------------------
    @property
    def gateway_url(self) -> str:
        return self.urls["gateway"][0]

    def __enter__(self) -> Stack:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Start Redis (if needed), every service and worker; return once all are ready."""
        cfg = self.config
        cfg.data_dir.mkdir(parents=True, exist_ok=True)
        (cfg.data_dir / "logs").mkdir(exist_ok=True)
        self._ensure_redis()
        base = cfg.port_base
        if base is None:
            base = find_free_port_base(cfg.host, cfg.replicas)
        self.port_base = base
        ports = service_ports(base, cfg.replicas)
        busy = [
            f"{name} port {p}"
            for name, ps in ports.items()
            for p in ps
            if not _port_free(cfg.host, p)
        ]
        if busy:
            raise LaunchError(
                f"ports already in use on {cfg.host}: {', '.join(busy)} "
                "(another stack running? pass --port-base N or --port-base auto)"
            )
        self.urls = {n: [f"http://{cfg.host}:{p}" for p in ps] for n, ps in ports.items()}
        self.env = self._child_env()
        t0 = time.monotonic()
        for spec in SERVICES:
            for k, port in enumerate(ports[spec.name]):
                argv = [
                    sys.executable,
                    "-m",
                    "uvicorn",
                    f"{spec.module}:app",
                    "--host",
                    cfg.host,
                    "--port",
                    str(port),
                    "--log-level",
                    cfg.log_level.lower(),
                    "--no-access-log",
                ]
                env = dict(self.env, TOOLSIGHT_PORT=str(port))
                self._spawn(f"{spec.name}-{k}", argv, env, url=self.urls[spec.name][k])
        for worker in WORKERS:
            for k in range(cfg.replicas.get(worker.name, 1)):
                argv = [sys.executable, "-m", worker.module]
                self._spawn(f"{worker.name}-{k}", argv, dict(self.env))
        self._wait_ready(t0 + cfg.ready_timeout_s)

    def check_alive(self) -> None:
        """Raise LaunchError when a started process has exited."""
        for proc in ([self.redis_proc] if self.redis_proc else []) + self.procs:
            rc = proc.popen.poll()
            if rc is not None:
                raise LaunchError(
                    f"{proc.name} exited with code {rc}; last lines of {proc.log_path}:\n"
                    + _tail(proc.log_path)
                )

    def supervise(self) -> None:
        """One supervision step: note children that exited, restart those whose backoff is
        over, wait for an external Redis, publish the states. Call it every ~0.25 s."""
        now = time.monotonic()
        for proc in ([self.redis_proc] if self.redis_proc else []) + self.procs:
            if proc.restart_at is None:
                rc = proc.popen.poll()
                if rc is None:
                    continue
                ran = now - proc.started_at
                delay = proc.backoff.delay(ran)
                proc.restart_at = now + delay
                proc.state.up = False
                proc.state.exit_code = rc
                proc.state.down_since = time.time()
                _say(
                    f"{proc.name} exited with code {rc} after {ran:.1f} s; restart "
                    f"#{proc.state.restarts + 1} in {delay:.1f} s (log {proc.log_path})"
                )
            elif now >= proc.restart_at:
                self._restart(proc)
        if self.redis_proc is None:
            up = redis_reachable(self.config.redis_url, timeout_s=0.3)
            if not up and not self._waiting_for_redis:
                _say(f"Redis at {self.config.redis_url} is not answering; waiting for it")
            elif up and self._waiting_for_redis:
                _say(f"Redis at {self.config.redis_url} is back")
            self._waiting_for_redis = not up
        self.publish_states()

    def publish_states(self) -> None:
        """Write every child's state where the gateway reads it (best effort)."""
        if self._state_client is None:
            import redis

            self._state_client = redis.Redis.from_url(
                self.config.redis_url, socket_timeout=0.5, socket_connect_timeout=0.5
            )
        states = {p.name: p.state for p in self.procs}
        if self.redis_proc is not None:
            states["redis"] = self.redis_proc.state
        publish(self._state_client, self.env.get("TOOLSIGHT_NAMESPACE", "toolsight"), states)

    def _restart(self, proc: Proc) -> None:
        if proc.log_file is not None:
            proc.log_file.close()
        log_file = proc.log_path.open("ab")
        log_file.write(f"\n[serve] restart #{proc.state.restarts + 1}\n".encode())
        log_file.flush()
        proc.popen = subprocess.Popen(
            proc.argv,
            env=proc.env,
            stdin=subprocess.DEVNULL,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_set_pdeathsig,
        )
        proc.log_file = log_file
        proc.started_at = time.monotonic()
        proc.restart_at = None
        proc.state.restarts += 1
        proc.state.up = True
        proc.state.pid = proc.popen.pid
        _say(f"{proc.name} restarted (pid {proc.popen.pid}, restart #{proc.state.restarts})")

    def stop(self, grace_s: float = 10.0) -> None:
        """SIGTERM workers, then services, then our Redis; SIGKILL what is left after grace_s."""
        workers = [p for p in self.procs if p.url is None]
        servers = [p for p in self.procs if p.url is not None]
        for group in (workers, servers, [self.redis_proc] if self.redis_proc else []):
            for proc in group:
                if proc.popen.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        proc.popen.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + grace_s
            for proc in group:
                try:
                    proc.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        proc.popen.kill()
                    proc.popen.wait()
                if proc.log_file is not None:
                    proc.log_file.close()
        self.procs = []
        self.redis_proc = None
        if self._state_client is not None:
            with contextlib.suppress(Exception):
                self._state_client.delete(
                    f"{self.env.get('TOOLSIGHT_NAMESPACE', 'toolsight')}:supervisor"
                )
                self._state_client.close()
            self._state_client = None

    def describe(self) -> dict[str, Any]:
        """JSON-able summary: URLs, pids, Redis, log directory."""
        return {
            "gateway": self.urls.get("gateway", [None])[0],
            "services": self.urls,
            "port_base": self.port_base,
            "redis_url": self.config.redis_url,
            "started_redis": self.redis_proc is not None,
            "namespace": self.env.get("TOOLSIGHT_NAMESPACE"),
            "model_store": self.env.get("TOOLSIGHT_MODEL_STORE"),
            "pids": {p.name: p.popen.pid for p in self.procs},
            "logs": str(self.config.data_dir / "logs"),
        }

    # -- internals -------------------------------------------------------------------------
    def _child_env(self) -> dict[str, str]:
        cfg = self.config
        env = dict(os.environ)
        env.update(cfg.extra_env)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(REPO_ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])
        )
        env["PYTHONUNBUFFERED"] = "1"
        env["TOOLSIGHT_REDIS_URL"] = cfg.redis_url
        env["TOOLSIGHT_MODEL_STORE"] = str(cfg.model_store.resolve())
        if cfg.models_dir is not None:
            env["TOOLSIGHT_MODELS_DIR"] = str(cfg.models_dir.resolve())
        if cfg.namespace is not None:
            env["TOOLSIGHT_NAMESPACE"] = cfg.namespace
        env["TOOLSIGHT_LOG_LEVEL"] = cfg.log_level.upper()
        env["TOOLSIGHT_HOST"] = cfg.host
        env.setdefault("TOOLSIGHT_NAMESPACE", "toolsight")
        if not env.get("TOOLSIGHT_INTERNAL_TOKEN"):  # a fresh one per start: stages need it
            env["TOOLSIGHT_INTERNAL_TOKEN"] = secrets.token_urlsafe(32)
        for spec in SERVICES:
            if spec.url_env is not None:
                env[spec.url_env] = ",".join(self.urls[spec.name])
        return env

    def _spawn(
        self, name: str, argv: list[str], env: dict[str, str], url: str | None = None
    ) -> Proc:
        log_path = self.config.data_dir / "logs" / f"{name}.log"
        log_file = log_path.open("wb")
        popen = subprocess.Popen(
            argv,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops children in order
            preexec_fn=_set_pdeathsig,
        )
        proc = Proc(name, argv, log_path, popen, url=url, log_file=log_file, env=env)
        proc.state.pid = popen.pid
        if name == "redis":
            self.redis_proc = proc
        else:
            self.procs.append(proc)
        return proc

    def _ensure_redis(self) -> None:
        cfg = self.config
        if redis_reachable(cfg.redis_url):
            return
        parts = urlsplit(cfg.redis_url)
        host = parts.hostname or "127.0.0.1"
        port = parts.port or 6379
        if parts.scheme != "redis" or host not in ("127.0.0.1", "localhost", "::1"):
            raise LaunchError(
                f"no Redis reachable at TOOLSIGHT_REDIS_URL={cfg.redis_url!r}; the launcher only "
                "starts one on loopback (redis://127.0.0.1:PORT/DB)"
            )
        exe = shutil.which("redis-server")
        if exe is None:
            raise LaunchError(
                f"no Redis reachable at {cfg.redis_url!r} and no redis-server on PATH "
                "(install it: apt-get install redis-server, or run scripts/setup.sh)"
            )
        redis_dir = (cfg.data_dir / "redis").resolve()
        redis_dir.mkdir(parents=True, exist_ok=True)
        argv = [
            exe,
            "--port",
            str(port),
            "--bind",
            "127.0.0.1",
            "--dir",
            str(redis_dir),
            "--appendonly",
            "yes",  # the launcher-run Redis keeps queued jobs across restarts
            "--save",
            "",
            "--daemonize",
            "no",
        ]
        proc = self._spawn("redis", argv, dict(os.environ))
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            if proc.popen.poll() is not None:
                raise LaunchError(
                    f"redis-server exited with code {proc.popen.returncode} "
                    f"(port {port} in use?); last lines of {proc.log_path}:\n"
                    + _tail(proc.log_path)
                )
            if redis_reachable(cfg.redis_url, timeout_s=0.5):
                return
            time.sleep(0.1)
        raise LaunchError(
            f"redis-server did not answer PING at {cfg.redis_url} within 15 s; last lines of "
            f"{proc.log_path}:\n" + _tail(proc.log_path)
        )

    def _wait_ready(self, deadline: float) -> None:
        import httpx

        pending = [p for p in self.procs if p.url is not None]
        last: dict[str, str] = {p.name: "no answer yet" for p in pending}
        with httpx.Client(timeout=2.0) as client:
            while pending:
                self.check_alive()
                still = []
                for proc in pending:
                    try:
                        resp = client.get(f"{proc.url}/readyz")
                    except httpx.HTTPError as exc:
                        last[proc.name] = f"{type(exc).__name__}"
                        still.append(proc)
                        continue
                    if resp.status_code == 200:
                        continue
                    last[proc.name] = f"HTTP {resp.status_code}: {resp.text[:300]}"
                    still.append(proc)
                pending = still
                if not pending:
                    break
                if time.monotonic() > deadline:
                    proc = pending[0]
                    others = ", ".join(p.name for p in pending[1:])
                    raise LaunchError(
                        f"{proc.name} ({proc.url}) not ready after "
                        f"{self.config.ready_timeout_s:g} s, last /readyz: {last[proc.name]}"
                        + (f" (also not ready: {others})" if others else "")
                        + f"; last lines of {proc.log_path}:\n"
                        + _tail(proc.log_path)
                    )
                time.sleep(0.25)
        self.check_alive()  # workers have no /readyz: at least they must still be running


def _say(message: str) -> None:
    print(f"[serve] {message}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def _signals_raise_stop() -> Iterator[None]:
    fired = False

    def handler(signum: int, frame: object) -> None:
        nonlocal fired
        if fired:  # a repeated Ctrl-C (or one forwarded by `toolsight serve`) changes nothing
            return
        fired = True
        raise _StopRequested(signal.Signals(signum).name)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="toolsight serve",
        description="Start Redis (if none is reachable), every toolsight service and both workers "
        "on loopback; stop them all on Ctrl-C / SIGTERM.",
    )
    p.add_argument(
        "--replicas",
        default="",
        help="replicas per stage/worker, e.g. proposals=2,coarse_pose=2,worker=2 (default 1 each)",
    )
    p.add_argument(
        "--port-base",
        default=str(DEFAULT_PORT_BASE),
        help="gateway port; stage i on base+i, replica k on base+10k+i ('auto': free ports)",
    )
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback)")
    p.add_argument(
        "--redis-url",
        default=None,
        help="Redis URL (default $TOOLSIGHT_REDIS_URL or redis://127.0.0.1:6379/0); a redis-server "
        "with append-only persistence is started there when none answers",
    )
    p.add_argument("--model-store", default=None, help="model store dir (default ./model_store)")
    p.add_argument("--models-dir", default=None, help="directory of user ONNX files")
    p.add_argument(
        "--data-dir", default="runs/serve", help="logs and the launcher-run Redis's data"
    )
    p.add_argument("--namespace", default=None, help="Redis key/stream prefix")
    p.add_argument("--log-level", default="INFO")
    p.add_argument("--ready-timeout", type=float, default=180.0, help="seconds to wait for /readyz")
    p.add_argument("--ready-file", default=None, help="write URLs and pids as JSON here once ready")
    return p


def config_from_args(args: argparse.Namespace) -> StackConfig:
    """Validate the CLI arguments into a StackConfig (ValueError names the bad option)."""
    replicas = parse_replicas(args.replicas)
    if args.port_base == "auto":
        port_base: int | None = None
    else:
        try:
            port_base = int(args.port_base)
        except ValueError:
            raise ValueError(
                f"--port-base: expected an integer or 'auto', got {args.port_base!r}"
            ) from None
        if not 1 <= port_base <= 65535 - REPLICA_PORT_STRIDE * max(replicas.values(), default=1):
            raise ValueError(f"--port-base: {port_base} out of range")
    if args.ready_timeout <= 0:
        raise ValueError(f"--ready-timeout: expected > 0, got {args.ready_timeout}")
    model_store = args.model_store or os.environ.get("TOOLSIGHT_MODEL_STORE") or "model_store"
    models_dir = args.models_dir or os.environ.get("TOOLSIGHT_MODELS_DIR")
    return StackConfig(
        replicas=replicas,
        port_base=port_base,
        host=args.host,
        redis_url=args.redis_url or os.environ.get("TOOLSIGHT_REDIS_URL") or DEFAULT_REDIS_URL,
        model_store=Path(model_store),
        models_dir=Path(models_dir) if models_dir else None,
        data_dir=Path(args.data_dir),
        namespace=args.namespace,
        log_level=args.log_level,
        ready_timeout_s=args.ready_timeout,
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = config_from_args(args)
    except ValueError as exc:
        print(f"toolsight serve: error: {exc}", file=sys.stderr)
        return 2
    ready_file = Path(args.ready_file) if args.ready_file else None
    stack = Stack(config)
    t0 = time.monotonic()
    with _signals_raise_stop():
        try:
            stack.start()
            info = stack.describe()
            if ready_file is not None:
                tmp = ready_file.with_suffix(ready_file.suffix + ".tmp")
                tmp.write_text(json.dumps(info, indent=2))
                tmp.replace(ready_file)
            print(
                f"[serve] ready in {time.monotonic() - t0:.1f} s: gateway {stack.gateway_url}"
                f" | redis {config.redis_url}"
                + (" (started here)" if info["started_redis"] else "")
                + f" | logs {info['logs']}",
                flush=True,
            )
            for name, urls in stack.urls.items():
                print(f"[serve]   {name:<12} {', '.join(urls)}", flush=True)
            while True:
                stack.supervise()  # restarts what exits; the stack itself keeps running
                time.sleep(0.25)
        except _StopRequested as stop:
            print(f"[serve] {stop.args[0]}: stopping", file=sys.stderr, flush=True)
            return 0
        except LaunchError as exc:
            print(f"toolsight serve: error: {exc}", file=sys.stderr, flush=True)
            return 1
        finally:
            # a second signal during shutdown must not abandon the children
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            stack.stop()
            if ready_file is not None:
                ready_file.unlink(missing_ok=True)


if __name__ == "__main__":
    raise SystemExit(main())
