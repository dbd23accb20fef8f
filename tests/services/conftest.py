"""Real infrastructure for service tests (docs/architecture.md code rule 12): a private
redis-server and uvicorn/worker subprocesses on free loopback ports, each with its own log
file. Tests get them through fixtures: `run_stack` starts the whole stack, and the classes are
fixtures too, for a test that starts processes of its own; plain helpers (`model_zip`,
`frameset_parts`, `stop_process`, the in-process gateway's `in_process_gateway`) are imported
from here."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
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
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient

from services.common.model_store import ModelStore
from services.common.settings import Settings
from toolsight.data.bop import BopMultiViewDataset

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def env_of(pid: int) -> dict[str, str]:
    """The environment a running process was started with (Linux `/proc/<pid>/environ`)."""
    raw = Path(f"/proc/{pid}/environ").read_bytes()
    pairs = (item.split(b"=", 1) for item in raw.split(b"\0") if b"=" in item)
    return {k.decode(): v.decode() for k, v in pairs}


def stop_process(proc: subprocess.Popen[Any], timeout_s: float = 60) -> None:
    """SIGTERM `proc` if it still runs, and SIGKILL it if it has not exited `timeout_s` later."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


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
        stop_process(self.proc, 5)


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


def frameset_parts(
    dataset: BopMultiViewDataset, depth: bool = True
) -> tuple[list[dict[str, Any]], dict[str, tuple[str, bytes]]]:
    """The `views` of a `POST /v1/estimate` request for the dataset's only multi-view sample,
    in BOP's camera fields (`K`, `cam_R_w2c`, `cam_t_w2c`, `depth_scale`, `timestamp_us`), and
    its image parts as stored: `rgb_<cam_id>`, and with `depth` also `depth_<cam_id>`."""
    (sample,) = dataset.multiview_samples()
    views, files = [], {}
    for cam_id, (scene_id, im_id) in sorted(sample.images.items()):
        sc = json.loads((dataset.scene_dir(scene_id) / "scene_camera.json").read_text())
        e = sc[str(im_id)]
        views.append(
            {
                "cam_id": cam_id,
                "K": e["cam_K"],
                "cam_R_w2c": e["cam_R_w2c"],
                "cam_t_w2c": e["cam_t_w2c"],
                "depth_scale": e["depth_scale"],
                "timestamp_us": e["time_us"],
            }
        )
        images = {"rgb": dataset.rgb_path(scene_id, im_id)}
        if depth:
            images["depth"] = dataset.depth_path(scene_id, im_id)
        for kind, path in images.items():
            assert path is not None, (kind, scene_id, im_id)
            files[f"{kind}_{cam_id}"] = (path.name, path.read_bytes())
    return views, files


def png(img: np.ndarray) -> bytes:
    """`img` encoded as a PNG file."""
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return bytes(buf.tobytes())


def box_obj(size: float = 100.0) -> bytes:
    """A closed box mesh (OBJ text), `size` x `size / 4` x `size / 8` file units."""
    import trimesh

    mesh = trimesh.creation.box(extents=(size, size / 4, size / 8))
    return str(mesh.export(file_type="obj")).encode()


def add_ready(
    store: ModelStore, data: bytes, name: str = "tool", filename: str = "tool.obj"
) -> str:
    """The id of a new instrument (mesh `data`, mm) in `store`, marked ready (no templates
    rendered: enough for a gateway that only queues)."""
    meta = store.create(filename=filename, data=data, name=name, units="mm")
    store.update(meta["id"], status="ready", progress=1.0)
    return str(meta["id"])


@dataclass
class InProcessGateway:
    """The gateway app in a TestClient, its settings, the id of its ready instrument and a
    client of its Redis."""

    client: TestClient
    settings: Settings
    ready_id: str
    redis: redis.Redis

    def keys(self) -> list[bytes]:
        """The gateway's Redis keys (its namespace), sorted."""
        return sorted(self.redis.keys(f"{self.settings.namespace}:*"))


@contextmanager
def in_process_gateway(
    settings: Settings, before_start: Callable[[ModelStore], None] | None = None
) -> Iterator[InProcessGateway]:
    """The gateway of `settings` in a TestClient (its lifespan run) with a ready 100 mm box
    `tool` in its model store; `before_start(store)` adds more before the app starts."""
    from services.gateway.app import create_app

    store = ModelStore(settings.model_store)
    ready_id = add_ready(store, box_obj())
    if before_start is not None:
        before_start(store)
    with TestClient(create_app(settings)) as c:
        yield InProcessGateway(c, settings, ready_id, redis.Redis.from_url(settings.redis_url))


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


GatewaySettings = Callable[..., Settings]


@pytest.fixture
def gateway_settings(redis_server: RedisServer, namespace: str, tmp_path: Path) -> GatewaySettings:
    """`gateway_settings(**fields)`: the `Settings` of a gateway on `redis_server` in the test's
    namespace with its model store at `tmp_path / "store"` (`fields` set the others)."""

    def make(**fields: Any) -> Settings:
        return Settings(
            redis_url=redis_server.url,
            namespace=namespace,
            model_store=tmp_path / "store",
            **fields,
        )

    return make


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
