"""Speed and accuracy of the multi-view contour refinement (ARCHITECTURE step 6).

Synthetic scenes: one bundled instrument at a random pose near the site of the MVPSP-like rig
(`toolsight.data.synth_rig`, cameras 1.1-1.3 m away), 640x480 images; masklets = the renderer's
instance pass (GT modal masks), depth with the synthetic sensor's noise. The refinement starts
from the ground truth perturbed by `--deg` degrees about a random axis and `--mm` mm in a random
direction. Reports, for 5 and 2 views, RGB only and with the optional depth term: the median
wall / CPU time per instance, ADD-S before / after (median, p90, max), the ADD-S < 0.1 d
recall and the iteration / render-round counts; writes benchmarks/results/contour.json.

    .venv/bin/python benchmarks/bench_contour.py [--poses 24] [--seed 1] [--deg 5] [--mm 10]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from toolsight.data.synth_rig import make_rig_camera
from toolsight.data.synth_sensor import DepthNoise, apply_depth_sensor
from toolsight.eval.pose_errors import adds
from toolsight.geometry.se3 import make_T, random_rotation, rotation_exp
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


def perturb(T: np.ndarray, rng: np.random.Generator, deg: float, mm: float) -> np.ndarray:
    """Rotate by `deg` about a random axis through the object origin, shift by `mm`."""
    ax = rng.normal(size=3)
    d = rng.normal(size=3)
    out = T.copy()
    out[:3, :3] = rotation_exp(ax / np.linalg.norm(ax) * np.radians(deg)) @ T[:3, :3]
    out[:3, 3] += d / np.linalg.norm(d) * mm
    return out


def make_scene(
    renderer: Renderer, instrument: Instrument, rng: np.random.Generator, deg: float, mm: float
) -> Scene:
    R = random_rotation(rng)
    t = np.array([rng.uniform(-80, 80), rng.uniform(-80, 80), rng.uniform(30, 150)])
    T_wo = make_T(R, t)
    views = []
    for cam_id in range(5):
        cam = make_rig_camera(cam_id, 640, 480, rng)
        out = renderer.render(
            [RenderItem(instrument.name, cam.T_cam_from_world @ T_wo, 1)], cam, rgb=False
        )
        depth = apply_depth_sensor(out.depth, np.zeros_like(out.mask), rng, DepthNoise())
        views.append(PoseView(cam_id, cam, out.mask.copy(), None, depth))
    return Scene(instrument, T_wo, perturb(T_wo, rng, deg, mm), views)


def run(poses: int, seed: int, deg: float, mm: float, config: ContourRefineConfig) -> dict:
    renderer = create_renderer("egl")
    instruments = bundled_instruments()
    points = {}
    for ins in instruments:
        renderer.add_mesh(ins.name, ins.render_mesh)
        points[ins.name] = np.vstack([ins.vertices, ins.points(20000, np.random.default_rng(0))])
    rng = np.random.default_rng(seed)
    scenes = [make_scene(renderer, instruments[i % len(instruments)], rng, deg, mm)
              for i in range(poses)]
    settings = {
        "5 views RGB": ([0, 1, 2, 3, 4], 0.0),
        "2 views RGB": ([1, 2], 0.0),
        "5 views RGB-D": ([0, 1, 2, 3, 4], 0.3),
        "2 views RGB-D": ([1, 2], 0.3),
    }
    report: dict[str, object] = {
        "poses": poses,
        "seed": seed,
        "start_perturbation": {"deg": deg, "mm": mm},
        "config": asdict(config),
    }
    s0 = scenes[0]  # warm-up (shader compilation, buffer sizes)
    refine_contour(renderer, s0.instrument.name, s0.instrument.info, s0.views, s0.T_init, config)
    for name, (cams, depth_weight) in settings.items():
        cfg = replace(config, depth_weight=depth_weight)
        rows = []
        for s in scenes:
            views = [v for v in s.views if v.cam_id in cams]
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
            "worst": {"instrument": max(rows, key=lambda r: r[3])[8], "adds_mm": float(after.max())},
        }
        print(
            f"{name:14s} time median {np.median(a[:, 0]) * 1e3:6.1f} ms (cpu "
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
