"""Real infrastructure for service tests (docs/architecture.md code rule 12): a private
redis-server and uvicorn/worker subprocesses on free loopback ports, each with its own log
file. Tests get them through fixtures: `run_stack` starts the whole stack, and the classes are
fixtures too, for a test that starts processes of its own; plain helpers (`model_zip`) are
imported from here."""

from __future__ import annotations

import io
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import uuid
import zipfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import redis

from toolsight.data.bop import BopMultiViewDataset

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class RedisServer:
    """`redis-server --port <free> --save '' --appendonly no` in a temp dir (`persist`:
    `--appendonly yes --appendfsync always`, so a restart keeps every write)."""

    def __init__(self, persist: bool = False) -> None:
        self.dir = tempfile.mkdtemp(prefix="ts-redis-")
        self.port = free_port()
        self.persist = persist
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.start()

    def start(self) -> None:
        """Start redis-server on this port and dir (again, after `stop`)."""
        aof = ["--appendonly", "yes", "--appendfsync", "always"] if self.persist else []
        self.proc = subprocess.Popen(
            [
                "redis-server",
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                *aof,
                "--dir",
                self.dir,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 10
        while True:
            try:
                redis.Redis.from_url(self.url).ping()
                break
            except redis.ConnectionError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise RuntimeError("redis-server did not start") from None
                time.sleep(0.05)

    def client(self) -> redis.Redis:
        return redis.Redis.from_url(self.url)

    def restart(self) -> None:
        self.stop()
        self.start()

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


#: The stage apps behind the gateway (`services.<name>.app`), in the order they are started.
STAGE_APPS = ("templates", "proposals", "association", "coarse_pose", "refinement")


@dataclass
class StackUrls:
    """Base URLs of a started stack, per app name (`gateway` and `STAGE_APPS`)."""

    by_app: dict[str, list[str]]

    @property
    def gateway(self) -> str:
        return self.by_app["gateway"][0]

    @property
    def all(self) -> list[str]:
        return [u for urls in self.by_app.values() for u in urls]


class Processes:
    """Started subprocesses (uvicorn apps and workers), stopped together."""

    def __init__(self, env: dict[str, str], log_dir: Path) -> None:
        self.env = {**os.environ, **env}
        self.log_dir = log_dir
        self.procs: list[tuple[str, subprocess.Popen[bytes], Path]] = []

    def _spawn(self, name: str, args: list[str], env: dict[str, str] | None) -> None:
        log = self.log_dir / f"{name}-{len(self.procs)}.log"
        fh = open(log, "wb")  # noqa: SIM115 - closed when the process is stopped
        p = subprocess.Popen(
            [sys.executable, *args],
            cwd=ROOT,
            env={**self.env, **(env or {})},
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
        fh.close()
        self.procs.append((name, p, log))

    def app(self, module: str, port: int, env: dict[str, str] | None = None) -> str:
        self._spawn(
            module.split(".")[1],
            [
                "-m",
                "uvicorn",
                f"{module}:app",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--log-level",
                "warning",
            ],
            env,
        )
        return f"http://127.0.0.1:{port}"

    def worker(self, module: str, env: dict[str, str] | None = None) -> None:
        self._spawn(module, ["-m", module], env)

    def start_stack(
        self,
        free_port: Callable[[], int],
        replicas: Mapping[str, int] | None = None,
        pipeline_workers: int = 1,
    ) -> StackUrls:
        """The gateway and every stage app (`replicas[stage]` processes each, default 1) on free
        ports, with the stages' URLs (`TOOLSIGHT_<STAGE>_URL`, replicas comma-separated) in the
        environment of every process started from now on; then the templates worker and
        `pipeline_workers` pipeline workers. Not waited for: `wait_ready(urls.all)`."""
        n = dict(replicas or {})
        ports = {k: [free_port() for _ in range(n.get(k, 1))] for k in ("gateway", *STAGE_APPS)}
        for k in STAGE_APPS:
            urls = ",".join(f"http://127.0.0.1:{p}" for p in ports[k])
            self.env[f"TOOLSIGHT_{k.upper()}_URL"] = urls
        out = StackUrls(
            {k: [self.app(f"services.{k}.app", p) for p in ps] for k, ps in ports.items()}
        )
        self.worker("services.templates.worker")
        for _ in range(pipeline_workers):
            self.worker("services.worker")
        return out

    def logs(self) -> str:
        out = []
        for name, p, log in self.procs:
            text = log.read_text(errors="replace") if log.exists() else ""
            out.append(f"--- {name} (rc={p.poll()}) ---\n{text[-3000:]}")
        return "\n".join(out)

    def wait_ready(self, urls: list[str], timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        pending = list(urls)
        while pending:
            for name, p, _ in self.procs:
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited early:\n{self.logs()}")
            url = pending[0]
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    pending.pop(0)
                    continue
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"{url} not ready after {timeout_s} s:\n{self.logs()}")
            time.sleep(0.1)

    def stop(self) -> None:
        for _, p, _ in self.procs:
            if p.poll() is None:
                p.terminate()
        for _, p, _ in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


def model_zip(dataset: BopMultiViewDataset, obj_id: int) -> bytes:
    """The model's `.ply` and its `.png` texture in a zip, as `POST /v1/instruments` takes it."""
    ply = dataset.model_path(obj_id)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for f in sorted(ply.parent.glob(f"{ply.stem}.*")):
            if f.suffix in (".ply", ".png"):
                z.write(f, f.name)
    return buf.getvalue()


@dataclass
class LiveStack:
    """A stack started by `run_stack`: its processes, URLs, Redis namespace and model store."""

    procs: Processes
    urls: StackUrls
    namespace: str
    model_store: Path

    @property
    def gateway(self) -> str:
        return self.urls.gateway

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        self.procs.wait_ready(self.urls.all, timeout_s)


RunStack = Callable[..., AbstractContextManager[LiveStack]]


@pytest.fixture(scope="session")
def redis_server() -> Iterator[RedisServer]:
    if shutil.which("redis-server") is None:
        pytest.skip("needs redis-server")
    server = RedisServer()
    yield server
    server.stop()


@pytest.fixture
def namespace() -> str:
    """A Redis namespace unique to the test."""
    return f"test-{uuid.uuid4().hex[:10]}"


@pytest.fixture(scope="session", name="free_port")
def free_port_fixture() -> Callable[[], int]:
    return free_port


@pytest.fixture(scope="session", name="processes")
def processes_fixture() -> type[Processes]:
    return Processes


@pytest.fixture(scope="session", name="redis_class")
def redis_class_fixture() -> type[RedisServer]:
    """The class, for a test that needs its own (e.g. persistent, restartable) redis-server."""
    if shutil.which("redis-server") is None:
        pytest.skip("needs redis-server")
    return RedisServer


@pytest.fixture(scope="session")
def run_stack(redis_server: RedisServer, tmp_path_factory: pytest.TempPathFactory) -> RunStack:
    """`with run_stack(prefix, env, replicas=..., pipeline_workers=...) as live:` starts the
    gateway, every stage and the workers (`Processes.start_stack`) on `redis_server`, in the
    namespace `<prefix>-<8 hex>` with a fresh model store and 42 template views (`env` adds to
    or overrides those variables), and stops them on leaving. Not waited for: `live.wait_ready()`.
    """

    @contextmanager
    def run(
        prefix: str,
        env: Mapping[str, str] | None = None,
        replicas: Mapping[str, int] | None = None,
        pipeline_workers: int = 1,
    ) -> Iterator[LiveStack]:
        ns = f"{prefix}-{uuid.uuid4().hex[:8]}"
        store = tmp_path_factory.mktemp("model_store")
        full_env = {
            "TOOLSIGHT_REDIS_URL": redis_server.url,
            "TOOLSIGHT_NAMESPACE": ns,
            "TOOLSIGHT_MODEL_STORE": str(store),
            "TOOLSIGHT_TEMPLATE_VIEWS": "42",
            **(env or {}),
        }
        procs = Processes(full_env, tmp_path_factory.mktemp("logs"))
        try:
            urls = procs.start_stack(free_port, replicas, pipeline_workers)
            yield LiveStack(procs, urls, ns, store)
        finally:
            procs.stop()

    return run
