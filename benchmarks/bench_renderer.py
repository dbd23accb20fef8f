"""Renderer speed: ms per render of a ~5k-face mesh at 640x480 and in 160x160 crops.

Usage: .venv/bin/python benchmarks/bench_renderer.py [--n 100] [--backend egl]

Prints a table (median / p90 / min wall ms and median process-CPU ms per render over `--n`
timed renders after warm-up) and writes benchmarks/results/renderer.json (with the load
average: timings on a shared machine are only comparable at similar load). The pose stage's
case (252 hypotheses in 160x160 crops) is timed both as 252 `render` calls and as one
`render_many` call (reported per render).
Reference (issue): moderngl EGL llvmpipe ~4 ms per 640x480 colour+depth render of a 5k-face mesh,
~1.3 ms at 160x160.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh
from _procs import machine_info

from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import make_T
from toolsight.render import STEEL, Light, RenderItem, create_renderer
from toolsight.render.moderngl_renderer import ModernGLRenderer

RESULTS = Path(__file__).parent / "results" / "renderer.json"


def bench_mesh(rng: np.random.Generator) -> trimesh.Trimesh:
    """Noisy icosphere (5120 faces, radius ~50 mm) with per-vertex colours."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=50.0)
    mesh.vertices *= 1.0 + 0.04 * rng.standard_normal((len(mesh.vertices), 1))
    colors = rng.integers(80, 255, size=(len(mesh.vertices), 4), dtype=np.uint8)
    colors[:, 3] = 255
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colors)
    return mesh


def timeit(fn: Callable[[], object], n: int, warmup: int = 10) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    ts = np.empty(n)
    cpu = np.empty(n)
    for i in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts[i], cpu[i] = time.perf_counter() - t0, time.process_time() - c0
    ts *= 1e3
    return {
        "median_ms": float(np.median(ts)),
        "p90_ms": float(np.percentile(ts, 90)),
        "min_ms": float(ts.min()),
        # CPU time of all threads of this process (llvmpipe's rasteriser threads included):
        # robust to other processes competing for the cores
        "cpu_median_ms": float(np.median(cpu) * 1e3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="timed renders per case (>= 50)")
    ap.add_argument("--backend", default="egl")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    n = max(int(args.n), 50)

    rng = np.random.default_rng(0)
    renderer = create_renderer(args.backend)
    mesh = bench_mesh(rng)
    if isinstance(renderer, ModernGLRenderer):  # shiny steel exercises the specular term
        renderer.add_mesh("obj", mesh, material=STEEL)
    else:
        renderer.add_mesh("obj", mesh)
    renderer.add_mesh("tiny", trimesh.creation.box((1.0, 1.0, 1.0)))

    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    cam = Camera(K, 640, 480)
    T = make_T(trimesh.transformations.euler_matrix(0.3, -0.4, 0.2)[:3, :3], [10.0, -5.0, 400.0])
    item = [RenderItem("obj", T)]
    tiny = [RenderItem("tiny", T)]
    # FoundationPose-style crop: window of 1.2x the projected diameter around the centre
    uv, _ = cam.project(T[:3, 3][None])
    side = 1.2 * 2 * 50.0 * K[0, 0] / T[2, 3]
    crop = cam.crop(uv[0, 0] - side / 2, uv[0, 1] - side / 2, 160, 160, 160 / side)
    light = Light()
    # 252 hypotheses: random rotations at the same translation
    hyp = []
    for _ in range(252):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        R = trimesh.transformations.quaternion_matrix(q)[:3, :3]
        hyp.append([RenderItem("obj", make_T(R, T[:3, 3]))])

    cases: dict[str, Callable[[], object]] = {
        "640x480 rgb+depth": lambda: renderer.render(item, cam, light=light),
        "640x480 depth+mask (rgb=False)": lambda: renderer.render(item, cam, rgb=False),
        "640x480 rgb+depth+normals": lambda: renderer.render(item, cam, normals=True),
        "160x160 rgb+depth": lambda: renderer.render(item, crop, light=light),
        "160x160 depth+mask (rgb=False)": lambda: renderer.render(item, crop, rgb=False),
        "160x160 per-call overhead (12-face box, rgb)": lambda: renderer.render(tiny, crop),
        "640x480 per-call overhead (12-face box, rgb)": lambda: renderer.render(tiny, cam),
    }
    results: dict[str, dict[str, float]] = {}
    for name, fn in cases.items():
        results[name] = timeit(fn, n)
    if isinstance(renderer, ModernGLRenderer):  # the whole image drawn and read back
        renderer.crop_to_objects = False
        results["640x480 rgb+depth, crop_to_objects=False"] = timeit(
            lambda: renderer.render(item, cam, light=light), n
        )
        results["640x480 depth+mask, crop_to_objects=False"] = timeit(
            lambda: renderer.render(item, cam, rgb=False), n
        )
        renderer.crop_to_objects = True

    n_batch = max(3, n // 20)
    if hasattr(renderer, "render_many"):
        for label, kw in (("rgb+depth", {}), ("depth+mask", {"rgb": False})):
            r = timeit(lambda kw=kw: renderer.render_many(hyp, crop, **kw), n_batch, warmup=2)
            results[f"160x160 x252 render_many {label} (per render)"] = {
                k: v / len(hyp) for k, v in r.items()
            }
    r = timeit(lambda: [renderer.render(h, crop, rgb=False) for h in hyp], n_batch, warmup=1)
    results["160x160 x252 render loop depth+mask (per render)"] = {
        k: v / len(hyp) for k, v in r.items()
    }

    info = getattr(renderer, "gl_info", {})
    meta = {
        "backend": args.backend,
        "gl": info,
        "machine": machine_info(renderer),
        "mesh_faces": int(len(mesh.faces)),
        "n": n,
        "n_batch_calls": n_batch,
        "load_average": list(os.getloadavg()),
    }
    renderer.release()

    width = max(len(k) for k in results)
    print(f"{'case':<{width}}  median_ms  p90_ms  min_ms  cpu_ms")
    for k, v in results.items():
        print(
            f"{k:<{width}}  {v['median_ms']:9.3f}  {v['p90_ms']:6.3f}  {v['min_ms']:6.3f}"
            f"  {v['cpu_median_ms']:6.3f}"
        )
    print(f"GL: {info.get('GL_RENDERER', '?')}; load average {meta['load_average']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
