"""Helpers shared by the benchmarks (run as `python benchmarks/<script>.py`): free ports, process
CPU times, the one-frame-set synthetic scene, the local service stack (in process or a launcher
child process), the registration + warm-up request, counts and percentiles, and the `machine`
block every benchmark JSON records."""

from __future__ import annotations

import json
import os
import platform
import signal
import socket
import subprocess
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from toolsight.versions import gl_renderer, library_versions

if TYPE_CHECKING:
    from services.launch import Stack, StackConfig
    from toolsight.data.bop import BopMultiViewDataset
    from toolsight.data.bop_types import MultiViewSample

CLK_TCK = os.sysconf("SC_CLK_TCK")
ROOT = Path(__file__).resolve().parents[1]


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


def start_local_stack(tmp: Path, namespace: str, **kw: Any) -> tuple[Stack, float]:
    """A started `services.launch.Stack` of `local_stack_config(tmp, namespace, **kw)` and the
    seconds its start took (until every process was ready)."""
    from services.launch import Stack

    stack = Stack(local_stack_config(tmp, namespace, **kw))
    t0 = time.perf_counter()
    stack.start()
    return stack, time.perf_counter() - t0


@contextmanager
def launcher_process(
    argv: list[str], tmp: Path, extra_env: Mapping[str, str] | None = None, ready_s: float = 620
) -> Iterator[tuple[subprocess.Popen[bytes], dict[str, Any]]]:
    """A service launcher (`python -m services.launch` or `toolsight serve`: `argv`, given
    `--ready-file tmp/ready.json`) run from the repository root with `extra_env` added to the
    environment and its output in `tmp/launcher.log`; yields the process and its ready-file
    JSON (gateway URL, pids) and stops it (SIGTERM to the launcher, which stops every child;
    SIGKILL of the launcher's group after 60 s). RuntimeError with the log's tail when it exits
    or is not ready after `ready_s` seconds."""
    tmp.mkdir(parents=True, exist_ok=True)
    ready = tmp / "ready.json"
    ready.unlink(missing_ok=True)
    log_path = tmp / "launcher.log"
    log = log_path.open("wb")
    proc = subprocess.Popen(
        [*argv, "--ready-file", str(ready)],
        cwd=ROOT,
        env=dict(os.environ, **(extra_env or {})),
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + ready_s
        while not ready.exists():
            if proc.poll() is not None:
                tail = log_path.read_text()[-3000:]
                raise RuntimeError(f"the launcher exited with {proc.returncode}: {tail}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the launcher was not ready after {ready_s:.0f} s")
            time.sleep(0.25)
        yield proc, json.loads(ready.read_text())
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        log.close()


def one_frame_set_scene(
    root: Path, instruments: tuple[str, ...], **config: Any
) -> tuple[BopMultiViewDataset, MultiViewSample]:
    """A synthetic scene in `root` of one frame set showing every one of `instruments`
    (`toolsight.data.synth.generate_dataset`; `config`: the other `SynthConfig` fields), its
    dataset and that sample."""
    from toolsight.data.bop import BopMultiViewDataset
    from toolsight.data.synth import SynthConfig, generate_dataset

    n = len(instruments)
    cfg = SynthConfig(
        recordings=1, frames=1, instruments=instruments, instruments_per_frame=(n, n), **config
    )
    generate_dataset(root, cfg)
    dataset = BopMultiViewDataset(root)
    (sample,) = dataset.multiview_samples()
    return dataset, sample


def register_and_warm_up(
    gateway: str,
    dataset: BopMultiViewDataset,
    sample: MultiViewSample,
    ready_s: float,
    **options: Any,
) -> list[Any]:
    """Register the dataset's instruments on the gateway (waiting up to `ready_s` for them to
    become ready), then estimate `sample` once with them (first-use loads: template banks, GL
    programs). Returns the multipart parts of that `POST /v1/estimate` (the request JSON
    first, then the images), `options` added to the request's options."""
    from services.client import GatewayClient, estimate_parts

    with GatewayClient(gateway) as client:
        ids = client.register_dataset_instruments(dataset)
        client.wait_instruments_ready(ids.values(), timeout_s=ready_s)
        request, files = estimate_parts(
            dataset, sample, options={"instrument_ids": list(ids.values()), **options}
        )
        client.estimate(request, files)
    body = ("request", (None, json.dumps(request).encode(), "application/json"))
    return [body, *files]


def count_by_status(statuses: Iterable[int | None]) -> dict[str, int]:
    """How many answers had each HTTP status (None: no answer), keyed by its text, in the
    order the statuses first occur."""
    counts: dict[str, int] = {}
    for status in statuses:
        counts[str(status)] = counts.get(str(status), 0) + 1
    return counts


def write_result(out: Path, result: dict[str, Any], shown: Iterable[str]) -> None:
    """`result` as JSON into `out` (its folder made), its `shown` entries printed on one line."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: result[k] for k in shown}))


def verdict(passed: bool, out: Path) -> int:
    """ "PASS -> out" or "FAIL -> out" printed; the exit status (0 when passed, else 1)."""
    print("PASS" if passed else "FAIL", f"-> {out}")
    return 0 if passed else 1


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


def summary_stats(values: Sequence[float], *stats: str) -> dict[str, float]:
    """The named statistics of `values`, in the order named: "median", "mean", "min", "max",
    "n" (the count, an int) and "pNN" (the NN-th percentile, numpy's linear interpolation)."""
    a = np.asarray(values, dtype=np.float64)
    out: dict[str, float] = {}
    for name in stats:
        if name == "n":
            out[name] = int(a.size)
        elif name.startswith("p"):
            out[name] = float(np.percentile(a, int(name[1:])))
        else:
            out[name] = float(getattr(np, name)(a))
    return out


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
