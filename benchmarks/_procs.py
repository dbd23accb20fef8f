"""Helpers shared by the benchmarks (run as `python benchmarks/<script>.py`): free ports, process
CPU times, the local service stack's config and PIDs, percentiles and the `machine` block every
benchmark JSON records."""

from __future__ import annotations

import os
import platform
import socket
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from toolsight.versions import gl_renderer, library_versions

if TYPE_CHECKING:
    from services.launch import Stack, StackConfig

CLK_TCK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def local_stack_config(tmp: Path, namespace: str, **kw: Any) -> StackConfig:
    """`services.launch.StackConfig` of a stack on free ports with its own redis-server on a
    free port, the model store `tmp/model_store` and the data dir `tmp/serve`; `kw`: the rest."""
    from services.launch import StackConfig

    return StackConfig(
        port_base=None,
        redis_url=f"redis://127.0.0.1:{free_port()}/0",
        model_store=tmp / "model_store",
        data_dir=tmp / "serve",
        namespace=namespace,
        **kw,
    )


def stack_pids(stack: Stack) -> list[int]:
    """PIDs of a started `services.launch.Stack`: its processes and its redis-server."""
    pids = [p.popen.pid for p in stack.procs]
    if stack.redis_proc is not None:
        pids.append(stack.redis_proc.popen.pid)
    return pids


def percentile(values: list[float], q: float) -> float | None:
    """The nearest-rank `q` quantile of `values` (None when empty)."""
    if not values:
        return None
    v = sorted(values)
    return v[min(len(v) - 1, round(q * (len(v) - 1)))]


def proc_cpu_s(pids: Iterable[int], children: bool = True) -> float:
    """utime + stime of the processes, s, from /proc (gone processes count 0); `children` adds
    the CPU of their reaped children (cutime + cstime)."""
    total = 0
    n = 4 if children else 2
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        # fields[11:15] = utime stime cutime cstime (man 5 proc, 0-based after the state)
        total += sum(int(v) for v in fields[11 : 11 + n])
    return total / CLK_TCK


def machine_info(renderer: object | None = None, **extra: Any) -> dict[str, Any]:
    """The `machine` block of a benchmark JSON (figures are meaningless without it): cpus,
    platform, python, the process's nice value, the library versions (python, numpy, scipy,
    opencv, onnxruntime, moderngl, trimesh, toolsight) and the GL renderer string.

    Args:
        renderer: the benchmark's renderer, whose context gives the GL renderer; without one
            (service benchmarks: the stages render in their own processes on this machine) a
            headless EGL context on device 0 is asked ("unavailable: <reason>" without EGL).
        **extra: more entries of the block.
    """
    return {
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "nice": os.nice(0),
        "libraries": library_versions(),
        "gl_renderer": gl_renderer(renderer),
        **extra,
    }
