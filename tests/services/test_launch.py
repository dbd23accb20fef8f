"""`toolsight serve` / `python -m services.launch`: real processes, a launcher-run Redis, replicas,
readiness, clear start-up errors, and a clean stop on SIGTERM."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from services.launch import (
    SERVICES,
    WORKERS,
    find_free_port_base,
    parse_replicas,
    redis_reachable,
    service_ports,
)
from tests.services.conftest import env_of, free_port, stop_process

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(shutil.which("redis-server") is None, reason="needs redis-server")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its dead parent) counts as gone
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _launch(args: list[str], env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "toolsight.cli", "serve", *args],
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


# -- pure helpers ----------------------------------------------------------------------------


def test_parse_replicas_validates_names_and_counts() -> None:
    assert parse_replicas("proposals=2, coarse_pose=3,worker=2") == {
        "proposals": 2,
        "coarse_pose": 3,
        "worker": 2,
    }
    assert parse_replicas("") == {}
    with pytest.raises(ValueError, match="propsals"):
        parse_replicas("propsals=2")
    with pytest.raises(ValueError, match="proposals: expected at least 1"):
        parse_replicas("proposals=0")
    with pytest.raises(ValueError, match="expected an integer"):
        parse_replicas("proposals=two")


def test_replica_ports_are_consecutive_blocks_without_collisions() -> None:
    ports = service_ports(8000, {"proposals": 3, "refinement": 2})
    assert ports["gateway"] == [8000]
    assert ports["proposals"] == [8002, 8012, 8022]
    assert ports["refinement"] == [8005, 8015]
    flat = [p for ps in ports.values() for p in ps]
    assert len(flat) == len(set(flat))
    base = find_free_port_base("127.0.0.1", {"proposals": 2})
    assert base % 10 == 0 and 20000 <= base < 32000  # below the ephemeral port range


def test_bad_arguments_fail_before_starting_anything(capfd: pytest.CaptureFixture[str]) -> None:
    from services.launch import main

    assert main(["--replicas", "gateway=x"]) == 2
    assert "--replicas: gateway: expected an integer" in capfd.readouterr().err
    assert main(["--port-base", "eighty"]) == 2
    assert "--port-base" in capfd.readouterr().err


def test_busy_port_is_reported_with_the_service_name(tmp_path: Path) -> None:
    base = find_free_port_base("127.0.0.1", {})
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", base + 2))  # proposals
        busy.listen()
        proc = _launch(
            ["--port-base", str(base), "--data-dir", str(tmp_path), "--model-store", str(tmp_path)],
            env={"TOOLSIGHT_REDIS_URL": "redis://127.0.0.1:6379/0"},
        )
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err
    assert f"proposals port {base + 2}" in err


# -- the whole stack -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """`toolsight serve` with its own Redis (none at that port yet) and 2 proposals replicas."""
    tmp = tmp_path_factory.mktemp("serve")
    redis_port = free_port()
    redis_url = f"redis://127.0.0.1:{redis_port}/0"
    assert not redis_reachable(redis_url)
    ready_file = tmp / "ready.json"
    proc = _launch(
        [
            "--port-base",
            "auto",
            "--replicas",
            "proposals=2",
            "--data-dir",
            str(tmp / "data"),
            "--model-store",
            str(tmp / "store"),
            "--namespace",
            f"test-launch-{uuid.uuid4().hex[:8]}",
            "--ready-file",
            str(ready_file),
            "--ready-timeout",
            "240",
        ],
        env={"TOOLSIGHT_REDIS_URL": redis_url, "TOOLSIGHT_TEMPLATE_VIEWS": "42"},
    )
    deadline = time.monotonic() + 300
    while not ready_file.exists():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"launcher exited with {proc.returncode}:\n{out}\n{err}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("launcher not ready after 300 s")
        time.sleep(0.2)
    info = json.loads(ready_file.read_text())
    info.update(proc=proc, tmp=tmp, ready_file=ready_file, redis_url=redis_url)
    try:
        yield info
    finally:
        stop_process(proc)


def test_stack_starts_redis_every_service_and_both_workers(stack: dict[str, Any]) -> None:
    assert stack["started_redis"] is True
    assert redis_reachable(stack["redis_url"])
    assert (stack["tmp"] / "data" / "redis").is_dir()
    names = set(stack["pids"])
    for spec in SERVICES:
        n = 2 if spec.name == "proposals" else 1
        assert {f"{spec.name}-{k}" for k in range(n)} <= names
        assert len(stack["services"][spec.name]) == n
    assert {f"{w.name}-0" for w in WORKERS} <= names
    assert all(_alive(pid) for pid in stack["pids"].values())
    with httpx.Client(timeout=5) as client:
        for spec in SERVICES:
            for url in stack["services"][spec.name]:
                assert client.get(f"{url}/readyz").status_code == 200, url
                assert client.get(f"{url}/healthz").status_code == 200, url


def test_replica_urls_reach_every_process(stack: dict[str, Any]) -> None:
    base = stack["port_base"]
    assert stack["services"]["proposals"] == [
        f"http://127.0.0.1:{base + 2}",
        f"http://127.0.0.1:{base + 12}",
    ]
    expected = ",".join(stack["services"]["proposals"])
    for name, pid in stack["pids"].items():
        env = env_of(pid)
        assert env["TOOLSIGHT_PROPOSALS_URL"] == expected, name
        assert env["TOOLSIGHT_REDIS_URL"] == stack["redis_url"], name
        assert env["TOOLSIGHT_NAMESPACE"] == stack["namespace"], name
        assert Path(env["TOOLSIGHT_MODEL_STORE"]) == stack["tmp"] / "store", name


def test_sigterm_stops_every_process_and_the_launcher_run_redis(stack: dict[str, Any]) -> None:
    proc: subprocess.Popen[str] = stack["proc"]
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=90)
    assert proc.returncode == 0, err
    assert "[serve] ready" in out
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in stack["pids"].values()) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [n for n, p in stack["pids"].items() if _alive(p)]
    assert not redis_reachable(stack["redis_url"])
    assert not stack["ready_file"].exists()
    # append-only persistence of the launcher-run Redis
    assert list((stack["tmp"] / "data" / "redis").rglob("*.aof")), "no AOF written"


def test_a_crashing_service_is_named_with_its_log_tail(tmp_path: Path) -> None:
    proc = _launch(
        ["--port-base", "auto", "--data-dir", str(tmp_path), "--model-store", str(tmp_path)],
        env={
            "TOOLSIGHT_REDIS_URL": f"redis://127.0.0.1:{free_port()}/0",
            "TOOLSIGHT_TEMPLATE_VIEWS": "7",  # refused by Settings: every service exits
        },
    )
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 1, out + err
    assert "exited with code" in err
    assert "template_views" in err  # the validation error, from the log tail
    assert "[serve] ready" not in out


def test_readiness_timeout_names_the_service(tmp_path: Path) -> None:
    proc = _launch(
        [
            "--port-base",
            "auto",
            "--data-dir",
            str(tmp_path),
            "--model-store",
            str(tmp_path),
            "--ready-timeout",
            "0.2",  # far less than a Python service needs to import
        ],
        env={"TOOLSIGHT_REDIS_URL": f"redis://127.0.0.1:{free_port()}/0"},
    )
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, out + err
    assert "gateway-0 (http://127.0.0.1:" in err and "not ready after 0.2 s" in err
    assert "last lines of" in err
