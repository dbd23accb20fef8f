"""Speed and accuracy of the multi-view coarse pose (classical backend).

Synthetic scenes: one bundled instrument at a random rotation near the site of the MVPSP-like
rig (`toolsight.data.synth.rig`), 640x480 images, masks and depth from the renderer (depth with
the synthetic sensor's noise), the triangulated centre perturbed by up to 15 mm. Reports the
median time per instance and the symmetry-aware rotation / translation errors for 5 and 2 views,
RGB-D and RGB only, and writes benchmarks/results/coarse.json.

    .venv/bin/python benchmarks/bench_coarse.py [--poses 24] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from _procs import machine_info

from toolsight.data.synth.rig import make_rig_camera
from toolsight.data.synth.sensor import DepthNoise, apply_depth_sensor
from toolsight.eval.pose_errors import adds, mssd
from toolsight.geometry.camera import Camera
from toolsight.geometry.rotations import symmetric_pose_error
from toolsight.geometry.se3 import make_T, random_rotation
from toolsight.instruments.bundled import bundled_instruments
from toolsight.instruments.instrument import Instrument
from toolsight.pose.backends.classical import ClassicalBackend
from toolsight.pose.coarse import CoarsePoseConfig, CoarsePoseEstimator
from toolsight.pose.types import PoseView
from toolsight.render import RenderItem, create_renderer
from toolsight.render.base import Renderer

RESULTS = Path(__file__).parent / "results" / "coarse.json"


@dataclass
class Scene:
    instrument: Instrument
    mesh_key: str
    T_world_from_obj: np.ndarray
    views: list[PoseView]  # RGB-D views (depth noisy), all 5 cameras
    center_world: np.ndarray  # perturbed centre


def make_scene(
    renderer: Renderer,
    instrument: Instrument,
    mesh_key: str,
    rng: np.random.Generator,
    width: int = 640,
    height: int = 480,
    center_noise_mm: float = 15.0,
    depth_noise: bool = True,
) -> Scene:
    """One instrument at a random rotation above the site, seen by the 5 rig cameras."""
    R = random_rotation(rng)
    t = np.array([rng.uniform(-80, 80), rng.uniform(-80, 80), rng.uniform(30, 150)])
    T_wo = make_T(R, t)
    views = []
    for cam_id in range(5):
        cam: Camera = make_rig_camera(cam_id, width, height, rng)
        T_co = cam.T_cam_from_world @ T_wo
        out = renderer.render([RenderItem(mesh_key, T_co, 1)], cam, rgb=False)
        depth = out.depth
        if depth_noise:
            depth = apply_depth_sensor(depth, np.zeros_like(out.mask), rng, DepthNoise())
        views.append(PoseView(cam_id, cam, out.mask.copy(), None, depth.copy()))
    d = rng.normal(size=3)
    c = t + d / np.linalg.norm(d) * rng.uniform(0.5, 1.0) * center_noise_mm
    return Scene(instrument, mesh_key, T_wo, views, c)


def run(poses: int, seed: int, config: CoarsePoseConfig) -> dict[str, object]:
    renderer = create_renderer("egl")
    instruments = bundled_instruments()
    keys = {}
    for ins in instruments:
        keys[ins.obj_id] = f"obj_{ins.obj_id}"
        renderer.add_mesh(keys[ins.obj_id], ins.render_mesh)
    rng = np.random.default_rng(seed)
    scenes = []
    for i in range(poses):
        ins = instruments[i % len(instruments)]
        scenes.append(make_scene(renderer, ins, keys[ins.obj_id], rng))
    settings = {
        "5 views RGB-D": ([0, 1, 2, 3, 4], True),
        "5 views RGB": ([0, 1, 2, 3, 4], False),
        "2 views RGB-D": ([1, 2], True),
        "2 views RGB": ([1, 2], False),
    }
    report: dict[str, object] = {
        "machine": machine_info(renderer),
        "poses": poses,
        "seed": seed,
        "config": asdict(config),
        "notes": "time_s = wall clock per instance, cpu_s = process CPU time per instance "
        "(the machine may be shared); errors are symmetry-aware; 'ok' = rotation <= 10 deg and "
        "translation <= 10 mm; mssd / adds relative to the diameter",
    }
    backend = ClassicalBackend()
    est_by_depth = {
        d: CoarsePoseEstimator(renderer, config, backend, use_depth=d) for d in (True, False)
    }
    pts = {ins.obj_id: ins.points(1000, np.random.default_rng(0)) for ins in instruments}
    t0 = time.perf_counter()
    for ins in instruments:  # per-instrument caches: distance field, deduplicated hypotheses
        for est in est_by_depth.values():
            est.prepare(ins)
    report["instrument_setup_s"] = (time.perf_counter() - t0) / len(instruments)
    for name, (cams, depth) in settings.items():
        est = est_by_depth[depth]
        rows = []
        stage: dict[str, list[float]] = {}
        for s in scenes:
            views = [v for v in s.views if v.cam_id in cams]
            t0, c0 = time.perf_counter(), time.process_time()
            res = est.estimate(s.mesh_key, s.instrument, views, s.center_world)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            syms = s.instrument.symmetries()
            r, t = symmetric_pose_error(res.T_world_from_obj, s.T_world_from_obj, syms)
            p = pts[s.instrument.obj_id]
            d = s.instrument.diameter
            rows.append(
                {
                    "instrument": s.instrument.name,
                    "time_s": dt,
                    "cpu_s": dc,
                    "rot_deg": r,
                    "trans_mm": t,
                    "mssd_rel": mssd(res.T_world_from_obj, s.T_world_from_obj, p, syms) / d,
                    "adds_rel": adds(res.T_world_from_obj, s.T_world_from_obj, p) / d,
                    "margin": res.runner_up_margin,
                }
            )
            for k, v in res.timings_s.items():
                stage.setdefault(k, []).append(v)

        def col(key: str, rows: list[dict[str, float | str]] = rows) -> np.ndarray:
            return np.array([float(x[key]) for x in rows])

        ok = (col("rot_deg") <= 10.0) & (col("trans_mm") <= 10.0)
        not_awl = np.array([x["instrument"] != "awl" for x in rows])
        report[name] = {
            "median_time_s": float(np.median(col("time_s"))),
            "median_cpu_s": float(np.median(col("cpu_s"))),
            "p90_time_s": float(np.percentile(col("time_s"), 90)),
            "median_stage_s": {k: float(np.median(v)) for k, v in stage.items()},
            "median_rot_err_deg": float(np.median(col("rot_deg"))),
            "median_trans_err_mm": float(np.median(col("trans_mm"))),
            "frac_within_10deg_10mm": float(ok.mean()),
            "frac_within_10deg_10mm_without_awl": float(ok[not_awl].mean()),
            "frac_mssd_below_0.1d": float(np.mean(col("mssd_rel") < 0.1)),
            "frac_adds_below_0.1d": float(np.mean(col("adds_rel") < 0.1)),
            "failures": [
                {k: (round(v, 3) if isinstance(v, float) else v) for k, v in x.items()}
                for x, good in zip(rows, ok, strict=True)
                if not good
            ],
        }
        print(
            f"{name:14s} time median {np.median(col('time_s')) * 1e3:6.1f} ms "
            f"(cpu {np.median(col('cpu_s')) * 1e3:6.1f} ms)  rot med "
            f"{np.median(col('rot_deg')):5.2f} deg  trans med {np.median(col('trans_mm')):5.2f} mm"
            f"  within 10/10: {ok.mean() * 100:5.1f} % (w/o awl {ok[not_awl].mean() * 100:5.1f} %)"
            f"  MSSD<0.1d: {np.mean(col('mssd_rel') < 0.1) * 100:5.1f} %"
        )
    renderer.release()
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--poses", type=int, default=24)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    report = run(args.poses, args.seed, CoarsePoseConfig())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
