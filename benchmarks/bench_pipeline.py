"""Per-stage and end-to-end latency of the full in-process pipeline (issue 7, items 1-2).

For every combination of views (2 = cameras {1, 2}, 5 = cameras 0-4), image size (640x480,
1280x720) and registered instruments (1, 3; every one of them in each frame set), on small
held-out-style synthetic scenes (`toolsight.data.synth.generate_dataset`, seeds >= 1000, one
frame per recording, the dataset's own distractors): the detection stage (`Detector.detect`:
classical proposals -> CNOS scoring against 162-view templates -> multi-view association) and the
pose stage (`PosePipeline.estimate`: coarse pose + contour refinement) on frame sets already in
memory (PNG decode reported apart). Each frame set runs once untimed (first-use costs), then
`--runs` timed times. Per stage (proposals, scoring, association, coarse, refine) and end to end:
median and p95 of wall and CPU time (process time: this process incl. the llvmpipe render
threads). Stage times come from wrapping the backends' calls on the objects themselves (the
proposer's `propose`, `Detector.associate_views`, `PosePipeline.coarse_instance` /
`refine_instance`; scoring = the rest of `detect`), so the pipeline code runs unchanged.

Also: template registration (162 views) per instrument and the coarse-pose caches
(`PosePipeline.prepare`), wall + CPU; and (unless `--no-memory`) the peak RSS (`VmHWM` from
/proc, psutil not needed) of every process of a `python -m services.launch` stack (own
redis-server on a free port) after registering the 2-instrument scene's instruments and one
`/v1/estimate`. The machine's core count and load averages before / after each part are
recorded: on a shared machine CPU times are the fairer figure.

With `--profile` it instead runs the issue's target case (5 views, 640x480, 2 instruments,
classical backends) `--runs` times per frame set under cProfile and writes the top functions by
own time and by cumulative time (`benchmarks/results/pipeline_profile.txt`, and the latency of
the same runs without the profiler to `pipeline_profile.json`).

    nice -n 5 .venv/bin/python benchmarks/bench_pipeline.py [--quick] [--runs 3] [--samples 2] \
        [--no-memory] [--view-processes 2] [--out benchmarks/results/pipeline.json]
    nice -n 5 .venv/bin/python benchmarks/bench_pipeline.py --profile [--runs 2]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import resource
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from _procs import free_port, launcher_process, machine_info, proc_cpu_s, summary_stats

from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.frameset import FrameSet
from toolsight.data.synth import SynthConfig, generate_dataset
from toolsight.detection.pipeline import DetectionConfig, Detector
from toolsight.detection.templates import TemplateCache
from toolsight.pose.pipeline import PipelineConfig, PosePipeline
from toolsight.predict import load_dataset_instruments
from toolsight.render import create_renderer
from toolsight.render.base import Renderer

RESULTS = Path(__file__).parent / "results" / "pipeline.json"
PROFILE_TXT = Path(__file__).parent / "results" / "pipeline_profile.txt"
PROFILE_JSON = Path(__file__).parent / "results" / "pipeline_profile.json"
STAGES = ("proposals", "scoring", "association", "coarse", "refine")
#: Registered instruments per scene count (a mix of tuning and held-out designs).
INSTRUMENT_SETS: dict[int, tuple[str, ...]] = {
    1: ("forceps",),
    2: ("scalpel", "forceps"),
    3: ("scalpel", "forceps", "curette"),
}
VIEW_SETS: dict[int, tuple[int, ...]] = {2: (1, 2), 5: (0, 1, 2, 3, 4)}
SIZES: dict[str, tuple[int, int]] = {"640x480": (640, 480), "1280x720": (1280, 720)}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _stats(xs: Sequence[float]) -> dict[str, float]:
    return summary_stats(xs, "median", "p95", "mean", "min", "max", "n")


class _Clock:
    """Accumulates wall and CPU seconds per stage name."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.wall[name] += time.perf_counter() - t0
                self.cpu[name] += time.process_time() - c0

        return timed

    def reset(self) -> None:
        self.wall.clear()
        self.cpu.clear()


class Bench:
    """One dataset's instruments: a Detector + PosePipeline with timing wrappers on their
    stage calls (instance attributes; the classes are untouched)."""

    def __init__(
        self,
        dataset: BopMultiViewDataset,
        renderer: Renderer,
        work_dir: Path | None = None,
        view_processes: int = 1,
    ) -> None:
        self.dataset = dataset
        self.instruments = load_dataset_instruments(dataset)
        self.registration: dict[str, Any] = {}
        det_cfg = replace(DetectionConfig(), use_depth=True, view_processes=view_processes)
        # template registration, timed per instrument: rendered + described + written to an
        # on-disk cache (as the templates worker does); the Detector then loads that cache
        cache_dir = Path(tempfile.mkdtemp(prefix="templates-", dir=work_dir))
        cache = TemplateCache(cache_dir)
        descriptor = _descriptor(det_cfg)
        per: list[dict[str, float]] = []
        for ins in self.instruments:
            t0, c0 = time.perf_counter(), time.process_time()
            cache.get_or_build(ins, renderer, det_cfg.templates, descriptor)
            per.append(
                {
                    "obj_id": ins.obj_id,
                    "wall_s": time.perf_counter() - t0,
                    "cpu_s": time.process_time() - c0,
                }
            )
        self.registration["templates_per_instrument"] = per
        self.registration["template_views"] = det_cfg.templates.n_views
        self.detector = Detector(self.instruments, renderer, det_cfg, cache_dir=cache_dir)
        self.pipeline = PosePipeline(self.instruments, renderer, PipelineConfig(use_depth=True))
        t0, c0 = time.perf_counter(), time.process_time()
        self.pipeline.prepare()
        self.registration["pose_prepare"] = {
            "wall_s": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0,
            "instruments": len(self.instruments),
        }
        self.clock = _Clock()
        d, p = self.detector, self.pipeline
        # with worker processes the proposer is pickled to them: leave it unwrapped (proposals
        # then count in "scoring", i.e. proposals + scoring of the views)
        wrap_proposer = view_processes == 1
        wrapped: tuple[tuple[object, str, str], ...] = (
            *(((d.proposer, "propose", "proposals"),) if wrap_proposer else ()),
            (d, "associate_views", "association"),
            (p, "coarse_instance", "coarse"),
            (p, "refine_instance", "refine"),
        )
        for obj, attr, stage in wrapped:  # instance attributes shadow the methods
            setattr(obj, attr, self.clock.wrap(stage, getattr(obj, attr)))

    def run(self, fs: FrameSet) -> dict[str, Any]:
        """One full pipeline call on an in-memory frame set: per-stage and total times."""
        self.clock.reset()
        t0, c0 = time.perf_counter(), self._cpu()
        det = self.detector.detect(fs)
        t1, c1 = time.perf_counter(), self._cpu()
        poses = self.pipeline.estimate(fs, det.instances)
        t2, c2 = time.perf_counter(), self._cpu()
        w, c = self.clock.wall, self.clock.cpu
        wall = {s: w.get(s, 0.0) for s in STAGES}
        cpu = {s: c.get(s, 0.0) for s in STAGES}
        wall["scoring"] = (t1 - t0) - wall["proposals"] - wall["association"]
        cpu["scoring"] = (c1 - c0) - cpu["proposals"] - cpu["association"]
        wall.update(detect=t1 - t0, pose=t2 - t1, total=t2 - t0)
        cpu.update(detect=c1 - c0, pose=c2 - c1, total=c2 - c0)
        return {
            "wall": wall,
            "cpu": cpu,
            "instances": len(det.instances),
            "posed": len(poses),
            "statuses": [p.status.value for p in poses],
        }

    def _cpu(self) -> float:
        """CPU s of this process plus the detector's view worker processes (if any)."""
        return time.process_time() + proc_cpu_s(self.detector.worker_pids(), children=False)


def _descriptor(cfg: DetectionConfig) -> Any:
    from toolsight.detection.descriptors import create_descriptor

    return create_descriptor(cfg.descriptor, **cfg.backend_kwargs.get(cfg.descriptor, {}))


def make_dataset(root: Path, n_instruments: int, size: str, samples: int, seed: int) -> Path:
    w, h = SIZES[size]
    out = root / f"ds_{size}_{n_instruments}i_{samples}fs_s{seed}"
    if not (out / "test").exists():
        generate_dataset(
            out,
            SynthConfig(
                recordings=samples,
                frames=1,
                width=w,
                height=h,
                seed=seed,
                instruments=INSTRUMENT_SETS[n_instruments],
                instruments_per_frame=(n_instruments, n_instruments),
            ),
        )
    return out


def bench_config(bench: Bench, views: int, runs: int, log: Callable[[str], None]) -> dict[str, Any]:
    ds = bench.dataset
    samples = ds.multiview_samples(list(VIEW_SETS[views]))
    load_before = _load()
    decode: list[tuple[float, float]] = []
    rows: list[dict[str, Any]] = []
    first: list[float] = []
    for sample in samples:
        t0, c0 = time.perf_counter(), time.process_time()
        fs = ds.load_frameset(sample, depth=True)
        decode.append((time.perf_counter() - t0, time.process_time() - c0))
        first.append(bench.run(fs)["wall"]["total"])  # untimed warm-up of this frame set
        for _ in range(runs):
            rows.append(bench.run(fs))
    out: dict[str, Any] = {
        "views": views,
        "cams": list(VIEW_SETS[views]),
        "frame_sets": len(samples),
        "runs_per_frame_set": runs,
        "load_avg_before": load_before,
        "load_avg_after": _load(),
        "first_call_wall_s": first,
        "decode": {
            "wall": _stats([d[0] for d in decode]),
            "cpu": _stats([d[1] for d in decode]),
        },
        "instances_median": float(np.median([r["instances"] for r in rows])),
        "posed_median": float(np.median([r["posed"] for r in rows])),
        "statuses": sorted({s for r in rows for s in r["statuses"]}),
        "wall": {k: _stats([r["wall"][k] for r in rows]) for k in rows[0]["wall"]},
        "cpu": {k: _stats([r["cpu"][k] for r in rows]) for k in rows[0]["cpu"]},
    }
    log(
        f"  {views} views: total wall median {out['wall']['total']['median']:.2f} s "
        f"p95 {out['wall']['total']['p95']:.2f}, CPU median {out['cpu']['total']['median']:.2f} s"
        f" | "
        + ", ".join(f"{s} {out['cpu'][s]['median']:.2f}" for s in STAGES)
        + f" (CPU s) | load {out['load_avg_after']}"
    )
    return out


# -- peak memory of a services stack -----------------------------------------------------------


def proc_status_kb(pid: int, field: str) -> int | None:
    """A `kB` field of /proc/<pid>/status (VmHWM = peak RSS, VmRSS = current), None if gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


@contextmanager
def launched_stack(
    tmp: Path, replicas: str = "", extra_env: dict[str, str] | None = None
) -> Iterator[dict[str, Any]]:
    """`python -m services.launch --port-base auto` with a private redis-server and model store
    under `tmp` (`_procs.launcher_process`); yields its ready-file JSON (gateway URL, pids) and
    the launcher's pid under "launcher_pid"."""
    argv = [sys.executable, "-m", "services.launch", "--port-base", "auto",
            "--redis-url", f"redis://127.0.0.1:{free_port()}/0",
            "--model-store", str(tmp / "model_store"), "--data-dir", str(tmp / "serve"),
            "--namespace", "bench", "--log-level", "WARNING", "--ready-timeout", "600"]  # fmt: skip
    if replicas:
        argv += ["--replicas", replicas]
    with launcher_process(argv, tmp, extra_env) as (proc, info):
        info["launcher_pid"] = proc.pid
        yield info


def _child_pids(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def stack_memory(dataset: Path, tmp: Path, log: Callable[[str], None]) -> dict[str, Any]:
    """Peak RSS per process of a launched stack after registration + one estimate."""
    from services.client import GatewayClient, estimate_parts

    ds = BopMultiViewDataset(dataset)
    (sample, *_) = ds.multiview_samples()
    out: dict[str, Any] = {"load_avg_before": _load()}
    with launched_stack(tmp) as info:
        with GatewayClient(info["gateway"], timeout_s=600) as client:
            t0 = time.perf_counter()
            ids = client.register_dataset_instruments(ds)
            client.wait_instruments_ready(ids.values(), timeout_s=1200)
            out["register_s"] = time.perf_counter() - t0
            request, files = estimate_parts(
                ds, sample, options={"instrument_ids": list(ids.values())}
            )
            t0 = time.perf_counter()
            call = client.estimate(request, files)
            out["estimate_s"] = time.perf_counter() - t0
            out["instances"] = len(call.result["instances"])
        pids = dict(info["pids"])
        redis_pid = [p for p in _child_pids(info["launcher_pid"]) if p not in pids.values()]
        if redis_pid:
            pids["redis"] = redis_pid[0]
        procs = {}
        for name, pid in sorted(pids.items()):
            procs[name] = {
                "pid": pid,
                "peak_rss_mb": (proc_status_kb(pid, "VmHWM") or 0) / 1024,
                "rss_mb": (proc_status_kb(pid, "VmRSS") or 0) / 1024,
            }
        launcher = info["launcher_pid"]
        procs["launcher"] = {
            "pid": launcher,
            "peak_rss_mb": (proc_status_kb(launcher, "VmHWM") or 0) / 1024,
            "rss_mb": (proc_status_kb(launcher, "VmRSS") or 0) / 1024,
        }
    out["processes"] = procs
    out["total_peak_rss_mb"] = sum(p["peak_rss_mb"] for p in procs.values())
    out["load_avg_after"] = _load()
    log(
        "  peak RSS MB: "
        + ", ".join(f"{k} {v['peak_rss_mb']:.0f}" for k, v in procs.items())
        + f" (sum {out['total_peak_rss_mb']:.0f})"
    )
    return out


# -- profile ---------------------------------------------------------------------------------------
def profile(root: Path, runs: int, samples: int, seed: int, top: int) -> None:
    renderer = create_renderer("egl")
    try:
        path = make_dataset(root, 2, "640x480", samples, seed)
        bench = Bench(BopMultiViewDataset(path), renderer, root)
        ds = bench.dataset
        fss = [ds.load_frameset(s, depth=True) for s in ds.multiview_samples(list(VIEW_SETS[5]))]
        for fs in fss:
            bench.run(fs)  # warm
        plain = [bench.run(fs) for fs in fss for _ in range(runs)]
        prof = cProfile.Profile(time.process_time)  # CPU time of the whole process
        c0 = time.process_time()
        prof.enable()
        for fs in fss:
            for _ in range(runs):
                bench.run(fs)
        prof.disable()
        cpu_total = time.process_time() - c0
        prof.dump_stats(str(root / "pipeline.prof"))  # for pstats (callers) / snakeviz
    finally:
        renderer.release()
    st = pstats.Stats(prof)
    rows = []
    for (file, line, fn), (_cc, nc, tt, ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        rows.append(
            {
                "function": f"{Path(file).as_posix().split('site-packages/')[-1]}:{line}({fn})",
                "calls": nc,
                "own_s": tt,
                "cum_s": ct,
            }
        )
    for r in rows:
        r["own_share"] = r["own_s"] / cpu_total
        r["cum_share"] = r["cum_s"] / cpu_total
    by_own = sorted(rows, key=lambda r: -r["own_s"])[:top]
    by_cum = sorted(rows, key=lambda r: -r["cum_s"])[:top]
    n = len(fss) * runs
    summary: dict[str, Any] = {
        "case": "5 views, 640x480, 2 instruments (scalpel, forceps), classical backends, RGB-D",
        "machine": machine_info(),
        "load_avg_at_end": _load(),
        "seed": seed,
        "frame_sets": len(fss),
        "runs": n,
        "unprofiled": {
            "wall": {k: _stats([r["wall"][k] for r in plain]) for k in plain[0]["wall"]},
            "cpu": {k: _stats([r["cpu"][k] for r in plain]) for k in plain[0]["cpu"]},
        },
        "profiled_cpu_s_per_run": cpu_total / n,
        "top_own": by_own,
        "top_cumulative": by_cum,
    }
    PROFILE_JSON.parent.mkdir(parents=True, exist_ok=True)
    PROFILE_JSON.write_text(json.dumps(summary, indent=2) + "\n")
    buf = io.StringIO()
    buf.write(
        f"cProfile (timer: process CPU time) of {n} full pipeline runs, {summary['case']}; "
        f"{cpu_total:.2f} s CPU in all ({cpu_total / n:.2f} s per run), load {_load()}\n\n"
    )
    for title, key, sel in (("own time", "own", by_own), ("cumulative", "cum", by_cum)):
        buf.write(f"== top {top} by {title} ==\n")
        buf.write(f"{'share':>6} {'s/run':>7} {'calls/run':>9}  function\n")
        for r in sel:
            buf.write(
                f"{100 * r[key + '_share']:5.1f}% {r[key + '_s'] / n:7.3f} "
                f"{r['calls'] / n:9.1f}  {r['function']}\n"
            )
        buf.write("\n")
    PROFILE_TXT.write_text(buf.getvalue())
    print(buf.getvalue())
    u = summary["unprofiled"]
    print(
        f"unprofiled: total wall median {u['wall']['total']['median']:.2f} s, CPU median "
        f"{u['cpu']['total']['median']:.2f} s; wrote {PROFILE_TXT} and {PROFILE_JSON}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="640x480 only, 1 frame set, 1 run")
    ap.add_argument("--runs", type=int, default=3, help="timed runs per frame set")
    ap.add_argument("--samples", type=int, default=2, help="frame sets (recordings) per scene")
    ap.add_argument("--seed", type=int, default=1000, help="synthesis seed (held-out: >= 1000)")
    ap.add_argument("--sizes", default=",".join(SIZES), help="image sizes, e.g. 640x480")
    ap.add_argument("--instruments", default="1,3", help="registered instruments per scene")
    ap.add_argument("--views", default="2,5")
    ap.add_argument("--no-memory", action="store_true", help="skip the services stack memory")
    ap.add_argument("--profile", action="store_true", help="cProfile the 5-view target instead")
    ap.add_argument("--top", type=int, default=30, help="--profile: functions listed")
    ap.add_argument("--work-dir", default=None, help="datasets + stack files (default: temp)")
    ap.add_argument(
        "--view-processes",
        type=int,
        default=1,
        help="DetectionConfig.view_processes (> 1: proposals are counted in scoring)",
    )
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()
    if args.runs < 1 or args.samples < 1:
        raise SystemExit("--runs and --samples must be >= 1")
    sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    for s in sizes:
        if s not in SIZES:
            raise SystemExit(f"--sizes: unknown size {s!r} (known: {', '.join(SIZES)})")
    n_instr = [int(x) for x in args.instruments.split(",")]
    for n in n_instr:
        if n not in INSTRUMENT_SETS:
            raise SystemExit(f"--instruments: {n} not in {sorted(INSTRUMENT_SETS)}")
    views = [int(x) for x in args.views.split(",")]
    for v in views:
        if v not in VIEW_SETS:
            raise SystemExit(f"--views: {v} not in {sorted(VIEW_SETS)}")
    if args.quick:
        sizes, args.samples, args.runs = ["640x480"], 1, 1
    root = Path(args.work_dir or tempfile.mkdtemp(prefix="bench-pipeline-"))
    root.mkdir(parents=True, exist_ok=True)
    if args.profile:
        profile(root, args.runs, args.samples, args.seed, args.top)
        return

    def log(msg: str) -> None:
        print(msg, flush=True)

    t_start = time.perf_counter()
    out: dict[str, Any] = {
        "machine": machine_info(),
        "load_avg_at_start": _load(),
        "args": vars(args),
        "configs": [],
        "registration": [],
    }
    renderer = create_renderer("egl")
    try:
        for size in sizes:
            for n in n_instr:
                t0 = time.perf_counter()
                path = make_dataset(root, n, size, args.samples, args.seed)
                log(f"{size}, {n} instrument(s): dataset in {time.perf_counter() - t0:.1f} s")
                bench = Bench(BopMultiViewDataset(path), renderer, root, args.view_processes)
                reg = bench.registration
                out["registration"].append({"size": size, "instruments": n, **reg})
                per = reg["templates_per_instrument"]
                log(
                    "  templates (162 views) per instrument: "
                    + ", ".join(f"{p['wall_s']:.2f} s ({p['cpu_s']:.2f} CPU)" for p in per)
                    + f"; pose prepare {reg['pose_prepare']['cpu_s']:.2f} s CPU"
                )
                for v in views:
                    res = bench_config(bench, v, args.runs, log)
                    out["configs"].append({"size": size, "instruments": n, **res})
                bench.detector.close()
    finally:
        renderer.release()
    if not args.no_memory:
        log("services stack peak memory (2 instruments, 640x480, 5 views):")
        path = make_dataset(root, 2, "640x480", 1, args.seed)
        out["services_memory"] = stack_memory(path, root / "stack", log)
    out["bench_process_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["load_avg_at_end"] = _load()
    out["elapsed_s"] = time.perf_counter() - t_start
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    log(f"wrote {args.out} ({out['elapsed_s']:.0f} s, load {out['load_avg_at_end']})")


if __name__ == "__main__":
    main()
