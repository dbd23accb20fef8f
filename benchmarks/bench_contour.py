"""Speed and accuracy of the multi-view contour refinement (docs/architecture.md step 6).

Synthetic scenes: one bundled instrument at a random pose near the site of the MVPSP-like rig
(`toolsight.data.synth.rig`, cameras 1.1-1.3 m away), 640x480 images; masklets = the renderer's
instance pass (GT modal masks), depth with the synthetic sensor's noise. The refinement starts
from the ground truth perturbed by `--deg` degrees about a random axis and `--mm` mm in a random
direction. Reports, for 5 and 2 views, RGB only and with the optional depth term: the median
wall / CPU time per instance, ADD-S before / after (median, p90, max), the ADD-S < 0.1 d
recall and the iteration / render-round counts; also an ablation (no occlusion filter) and
masks drawn like the synthetic GT masks (a pixel is in when any of 3x3 subsamples is), with and
without `mask_supersample=3`. Writes benchmarks/results/contour.json.
CPU time includes the renderer's (llvmpipe) threads; on a busy machine the wall time is the
CPU time plus waiting.

    .venv/bin/python benchmarks/bench_contour.py [--poses 24] [--seed 1] [--deg 5] [--mm 10]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from _procs import machine_info

from toolsight.data.synth.rig import make_rig_camera
from toolsight.data.synth.sensor import DepthNoise, apply_depth_sensor
from toolsight.eval.pose_errors import adds
from toolsight.geometry.se3 import make_T, perturbed, random_rotation
from toolsight.instruments.bundled import bundled_instruments
from toolsight.instruments.instrument import Instrument
from toolsight.pose.contour import ContourRefineConfig, refine_contour
from toolsight.pose.types import PoseView
from toolsight.render import RenderItem, create_renderer
from toolsight.render.base import Renderer

RESULTS = Path(__file__).parent / "results" / "contour.json"


@dataclass
class Scene:
    instrument: Instrument
    T_world_from_obj: np.ndarray
    T_init: np.ndarray
    views: list[PoseView]  # all 5 rig cameras, RGB-D (noisy depth)
    views_ss3: list[PoseView]  # the same with 3x3-supersampled "any subsample" masks (synth GT)


def make_scene(
    renderer: Renderer, instrument: Instrument, rng: np.random.Generator, deg: float, mm: float
) -> Scene:
    R = random_rotation(rng)
    t = np.array([rng.uniform(-80, 80), rng.uniform(-80, 80), rng.uniform(30, 150)])
    T_wo = make_T(R, t)
    views, views_ss3 = [], []
    for cam_id in range(5):
        cam = make_rig_camera(cam_id, 640, 480, rng)
        item = [RenderItem(instrument.name, cam.T_cam_from_world @ T_wo, 1)]
        out = renderer.render(item, cam, rgb=False)
        depth = apply_depth_sensor(out.depth, np.zeros_like(out.mask), rng, DepthNoise())
        views.append(PoseView(cam_id, cam, out.mask.copy(), None, depth))
        big = renderer.render(item, cam.crop(0, 0, 3 * 640, 3 * 480, scale=3.0), rgb=False)
        ss3 = np.asarray(big.mask.reshape(480, 3, 640, 3).any(axis=(1, 3)), dtype=bool)
        views_ss3.append(PoseView(cam_id, cam, ss3, None, None))
    return Scene(instrument, T_wo, perturbed(T_wo, rng, deg, mm), views, views_ss3)


def run(poses: int, seed: int, deg: float, mm: float, config: ContourRefineConfig) -> dict:
    renderer = create_renderer("egl")
    instruments = bundled_instruments()
    points = {}
    for ins in instruments:
        renderer.add_mesh(ins.name, ins.render_mesh)
        points[ins.name] = np.vstack([ins.vertices, ins.points(20000, np.random.default_rng(0))])
    rng = np.random.default_rng(seed)
    scenes = [
        make_scene(renderer, instruments[i % len(instruments)], rng, deg, mm) for i in range(poses)
    ]
    # name: (cameras, overrides of the config, supersampled masks)
    settings: dict[str, tuple[list[int], dict[str, object], bool]] = {
        "5 views RGB": ([0, 1, 2, 3, 4], {}, False),
        "2 views RGB": ([1, 2], {}, False),
        "5 views RGB-D": ([0, 1, 2, 3, 4], {"depth_weight": 0.3}, False),
        "2 views RGB-D": ([1, 2], {"depth_weight": 0.3}, False),
        "5 views RGB, no occlusion filter": ([0, 1, 2, 3, 4], {"occlusion_filter": False}, False),
        "5 views RGB, 3x3-supersampled masks, uncorrected": ([0, 1, 2, 3, 4], {}, True),
        "5 views RGB, 3x3-supersampled masks, mask_supersample=3": (
            [0, 1, 2, 3, 4],
            {"mask_supersample": 3},
            True,
        ),
        "2 views RGB, 3x3-supersampled masks, mask_supersample=3": (
            [1, 2],
            {"mask_supersample": 3},
            True,
        ),
    }
    report: dict[str, object] = {
        "load_average_at_start": list(os.getloadavg()),
        "machine": machine_info(renderer),
        "poses": poses,
        "seed": seed,
        "start_perturbation": {"deg": deg, "mm": mm},
        "config": asdict(config),
    }
    s0 = scenes[0]  # warm-up (shader compilation, buffer sizes)
    refine_contour(renderer, s0.instrument.name, s0.instrument.info, s0.views, s0.T_init, config)
    for name, (cams, overrides, supersampled) in settings.items():
        cfg = replace(config, **overrides)  # type: ignore[arg-type]
        rows = []
        for s in scenes:
            views = [v for v in (s.views_ss3 if supersampled else s.views) if v.cam_id in cams]
            t0, c0 = time.perf_counter(), time.process_time()
            res = refine_contour(
                renderer, s.instrument.name, s.instrument.info, views, s.T_init, cfg
            )
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            pts = points[s.instrument.name]
            rows.append(
                (
                    dt,
                    dc,
                    adds(s.T_init, s.T_world_from_obj, pts),
                    adds(res.T_world_from_obj, s.T_world_from_obj, pts),
                    s.instrument.info.diameter,
                    res.iterations,
                    len(res.history),
                    res.mean_mask_iou,
                    s.instrument.name,
                )
            )
        a = np.array([r[:8] for r in rows], dtype=np.float64)
        before, after = a[:, 2], a[:, 3]
        report[name] = {
            "overrides": overrides,
            "median_time_s": float(np.median(a[:, 0])),
            "p90_time_s": float(np.percentile(a[:, 0], 90)),
            "median_cpu_time_s": float(np.median(a[:, 1])),
            "adds_before_mm": {"median": float(np.median(before)), "max": float(before.max())},
            "adds_after_mm": {
                "median": float(np.median(after)),
                "p90": float(np.percentile(after, 90)),
                "max": float(after.max()),
            },
            "recall_adds_0.1d": float(np.mean(after < 0.1 * a[:, 4])),
            "frac_adds_below_1mm": float(np.mean(after < 1.0)),
            "mean_iterations": float(a[:, 5].mean()),
            "mean_render_rounds": float(a[:, 6].mean()),
            "median_mask_iou": float(np.median(a[:, 7])),
            "worst": {
                "instrument": max(rows, key=lambda r: r[3])[8],
                "adds_mm": float(after.max()),
            },
        }
        print(
            f"{name:56s} time median {np.median(a[:, 0]) * 1e3:6.1f} ms (cpu "
            f"{np.median(a[:, 1]) * 1e3:6.1f} ms)  ADD-S {np.median(before):5.2f} -> median "
            f"{np.median(after):5.3f} / p90 {np.percentile(after, 90):5.3f} / max "
            f"{after.max():5.2f} mm  rounds {a[:, 6].mean():4.1f}",
            flush=True,
        )
    renderer.release()
    return report


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--poses", type=int, default=24)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--deg", type=float, default=5.0)
    p.add_argument("--mm", type=float, default=10.0)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    report = run(args.poses, args.seed, args.deg, args.mm, ContourRefineConfig())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
