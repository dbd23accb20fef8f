"""`toolsight serve` under faults (issue 16, items 1, 2 and 5), real processes: with API keys and
TOOLSIGHT_REQUIRE_AUTH=true the stages refuse calls without the per-start internal token; a
killed worker or stage is restarted with a counter (log, supervision record, gateway /metrics)
and the gateway's /readyz names it while it is down; a frozen stage is named by /readyz within
its probe bound and a synchronous estimate answers by its timeout_s; the launcher-run Redis is
restarted; a stack stopped and started again at once on the same ports comes up."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import redis

from services.common.model_store import ModelStore
from tests.services.conftest import env_of, free_port, stop_process

ROOT = Path(__file__).resolve().parents[2]
KEY = "admin+estimate:" + "k" * 32
HEADERS = {"Authorization": "Bearer " + "k" * 32}
pytestmark = pytest.mark.skipif(shutil.which("redis-server") is None, reason="needs redis-server")


def _until(what: str, check: Callable[[], Any], timeout_s: float, period_s: float = 0.2) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        got = check()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what}")
        time.sleep(period_s)


class Serve:
    """One `toolsight serve` process with its ready file and stderr log."""

    def __init__(self, tmp: Path, args: list[str], env: dict[str, str], tag: str) -> None:
        self.ready_file = tmp / f"ready-{tag}.json"
        self.err_path = tmp / f"serve-{tag}.err"
        self.err = self.err_path.open("w")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "toolsight.cli",
                "serve",
                *args,
                "--ready-file",
                str(self.ready_file),
            ],
            cwd=ROOT,
            env={**os.environ, **env},
            stdout=subprocess.DEVNULL,
            stderr=self.err,
            text=True,
        )
        deadline = time.monotonic() + 300
        while not self.ready_file.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                pytest.fail(f"serve not ready ({self.proc.returncode}):\n{self.log()[-3000:]}")
            time.sleep(0.2)
        self.info: dict[str, Any] = json.loads(self.ready_file.read_text())

    def log(self) -> str:
        self.err.flush()
        return self.err_path.read_text(errors="replace")

    def stop(self) -> int:
        stop_process(self.proc)
        self.err.close()
        return int(self.proc.returncode)


@pytest.fixture(scope="module")
def serve(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("supervise")
    ns = f"test-sup-{uuid.uuid4().hex[:8]}"
    store = ModelStore(tmp / "store")
    import trimesh

    mesh = trimesh.creation.box(extents=(100, 25, 12)).export(file_type="obj").encode()
    meta = store.create(filename="t.obj", data=mesh, name="t", units="mm")
    store.update(meta["id"], status="ready", progress=1.0)
    redis_url = f"redis://127.0.0.1:{free_port()}/0"
    args = [
        "--port-base", "auto",
        "--data-dir", str(tmp / "data"),
        "--model-store", str(tmp / "store"),
        "--namespace", ns,
        "--ready-timeout", "240",
    ]  # fmt: skip
    env = {
        "TOOLSIGHT_REDIS_URL": redis_url,
        "TOOLSIGHT_TEMPLATE_VIEWS": "12",
        "TOOLSIGHT_API_KEYS": KEY,
        "TOOLSIGHT_REQUIRE_AUTH": "true",
        "TOOLSIGHT_STAGE_PROBE_TIMEOUT_S": "1",
        "TOOLSIGHT_STAGE_RETRY_S": "0.5",
    }
    env.pop("TOOLSIGHT_INTERNAL_TOKEN", None)
    s = Serve(tmp, args, {**env, "TOOLSIGHT_INTERNAL_TOKEN": ""}, "first")
    state = {"serve": s, "tmp": tmp, "ns": ns, "args": args, "env": env, "instrument": meta["id"]}
    state["redis"] = redis.Redis.from_url(redis_url)
    try:
        yield state
    finally:
        state["serve"].stop()


def _pid(state: dict[str, Any], child: str) -> int:
    raw = state["redis"].hget(f"{state['ns']}:supervisor", child)
    return int(json.loads(raw)["pid"]) if raw else int(state["serve"].info["pids"][child])


def _child(state: dict[str, Any], child: str) -> dict[str, Any]:
    raw = state["redis"].hget(f"{state['ns']}:supervisor", child)
    return dict(json.loads(raw)) if raw else {}


def _readyz(state: dict[str, Any]) -> httpx.Response:
    return httpx.get(state["serve"].info["gateway"] + "/readyz", timeout=10)


def test_stages_refuse_calls_without_the_internal_token(serve: dict[str, Any]) -> None:
    info = serve["serve"].info
    token = env_of(info["pids"]["proposals-0"])["TOOLSIGHT_INTERNAL_TOKEN"]
    assert len(token) >= 32
    assert env_of(info["pids"]["worker-0"])["TOOLSIGHT_INTERNAL_TOKEN"] == token
    assert (
        "TOOLSIGHT_INTERNAL_TOKEN" not in os.environ
        or os.environ["TOOLSIGHT_INTERNAL_TOKEN"] != token
    )
    with httpx.Client(timeout=10) as c:
        templates = info["services"]["templates"][0]
        assert c.get(f"{templates}/v1/templates").status_code == 401
        bad = c.get(f"{templates}/v1/templates", headers={"X-Internal-Token": "x" * 40})
        assert bad.status_code == 401
        good = c.get(f"{templates}/v1/templates", headers={"X-Internal-Token": token})
        assert good.status_code == 200, good.text
        proposals = info["services"]["proposals"][0]
        r = c.post(f"{proposals}/v1/propose", json={"frameset_key": "x", "instrument_ids": []})
        assert r.status_code == 401, r.text
        assert c.get(f"{proposals}/healthz").status_code == 200
        assert c.get(info["gateway"] + "/v1/instruments").status_code == 401
        assert c.get(info["gateway"] + "/v1/instruments", headers=HEADERS).status_code == 200


def test_a_killed_worker_is_restarted_and_counted(serve: dict[str, Any]) -> None:
    old = _pid(serve, "worker-0")
    os.kill(old, signal.SIGKILL)
    _until(
        "worker-0 restarted",
        lambda: (
            _child(serve, "worker-0").get("restarts") == 1
            and _child(serve, "worker-0").get("up")
            and _pid(serve, "worker-0") != old
        ),
        30,
    )
    assert serve["serve"].proc.poll() is None, "the stack stopped"
    assert "worker-0 exited with code -9" in serve["serve"].log()
    metrics = httpx.get(serve["serve"].info["gateway"] + "/metrics", timeout=10).text
    assert 'toolsight_supervised_restarts_total{child="worker-0"} 1.0' in metrics, metrics[-2000:]
    assert 'toolsight_supervised_child_up{child="worker-0"} 1.0' in metrics


def test_a_killed_stage_is_named_by_readyz_until_it_is_back(serve: dict[str, Any]) -> None:
    _until("ready before", lambda: _readyz(serve).status_code == 200, 60)
    os.kill(_pid(serve, "coarse_pose-0"), signal.SIGKILL)
    down = _until(
        "readyz names coarse_pose",
        lambda: (r := _readyz(serve)).status_code == 503 and "coarse_pose" in r.text and r,
        15,
        period_s=0.1,
    )
    assert "retry-after" in down.headers
    _until("ready again", lambda: _readyz(serve).status_code == 200, 180, period_s=0.5)
    assert _child(serve, "coarse_pose-0")["restarts"] == 1
    assert serve["serve"].proc.poll() is None


def _estimate_body(instrument: str) -> tuple[dict[str, str], dict[str, tuple[str, bytes]]]:
    W, H = 64, 48
    K = [[50.0, 0.0, W / 2], [0.0, 50.0, H / 2], [0.0, 0.0, 1.0]]
    req = {
        "views": [{"cam_id": 0, "K": K, "T_cam_from_world": np.eye(4).tolist()}],
        "options": {"instrument_ids": [instrument]},
        "timeout_s": 3,
        "deadline_s": 5,
    }
    ok, png = cv2.imencode(".png", np.full((H, W, 3), 128, np.uint8))
    return {"request": json.dumps(req)}, {"rgb_0": ("0.png", png.tobytes())}


def test_a_frozen_stage_is_named_and_the_estimate_answers_by_its_timeout(
    serve: dict[str, Any],
) -> None:
    _until("ready before", lambda: _readyz(serve).status_code == 200, 120)
    pid = _pid(serve, "proposals-0")
    os.kill(pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        r = _until(
            "readyz names the frozen stage",
            lambda: (r := _readyz(serve)).status_code == 503 and "stage proposals" in r.text and r,
            10,
        )
        assert "no answer within 1 s" in r.json()["reason"], r.text
        assert time.monotonic() - t0 < 10
        data, files = _estimate_body(serve["instrument"])
        t0 = time.monotonic()
        r = httpx.post(
            serve["serve"].info["gateway"] + "/v1/estimate",
            data=data,
            files=files,
            headers=HEADERS,
            timeout=60,
        )
        took = time.monotonic() - t0
        assert r.status_code == 504, r.text
        assert took < 3 + 2.5, f"answered after {took:.1f} s for timeout_s 3"
    finally:
        os.kill(pid, signal.SIGCONT)
    _until("ready again", lambda: _readyz(serve).status_code == 200, 60)


def test_the_serve_run_redis_is_restarted(serve: dict[str, Any]) -> None:
    pid = int(serve["redis"].info("server")["process_id"])
    os.kill(pid, signal.SIGKILL)

    def back() -> bool:
        try:
            return int(serve["redis"].info("server")["process_id"]) != pid
        except redis.RedisError:
            return False

    _until("redis restarted", back, 30)
    assert re.search(r"redis exited with code -9", serve["serve"].log())
    # the record is rewritten by the launcher's next supervision step (every 0.25 s)
    _until("redis restart recorded", lambda: _child(serve, "redis").get("restarts") == 1, 10)
    _until("ready again", lambda: _readyz(serve).status_code == 200, 60)


def test_a_stack_started_right_after_stop_comes_up(serve: dict[str, Any]) -> None:
    first: Serve = serve["serve"]
    token = env_of(first.info["pids"]["proposals-0"])["TOOLSIGHT_INTERNAL_TOKEN"]
    # traffic first, so the ports have TIME-WAIT connections
    for _ in range(20):
        httpx.get(first.info["gateway"] + "/healthz", timeout=5)
    assert first.stop() == 0
    args = [a if a != "auto" else str(first.info["port_base"]) for a in serve["args"]]
    t0 = time.monotonic()
    second = Serve(serve["tmp"], args, serve["env"], "second")
    serve["serve"] = second
    assert second.info["port_base"] == first.info["port_base"]
    assert "ports already in use" not in second.log()
    assert time.monotonic() - t0 < 240
    assert env_of(second.info["pids"]["proposals-0"])["TOOLSIGHT_INTERNAL_TOKEN"] != token


def test_an_external_redis_is_waited_for(
    redis_class: Any, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """Serve does not own an external Redis: it says it is waiting while it is away, and that
    it is back (the children reconnect by themselves)."""
    from services.launch import Stack, StackConfig

    server = redis_class()
    stack = Stack(StackConfig(redis_url=server.url, data_dir=tmp_path))
    try:
        stack.supervise()
        server.stop()
        stack.supervise()
        assert "is not answering; waiting for it" in capsys.readouterr().err
        server.start()
        stack.supervise()
        assert f"Redis at {server.url} is back" in capsys.readouterr().err
        assert stack.redis_proc is None  # not started by serve, not restarted by it
    finally:
        stack.stop()
        server.stop()
