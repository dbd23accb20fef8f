"""Template registration speed and descriptor accuracy per viewsphere size.

1. Registration: a ~20k-face instrument (a bundled model, subdivided) -> `Instrument` (with its
   decimated render mesh) -> templates at each n_views, cold (empty cache), cache hit (same
   `TemplateCache`), and restart (a new `TemplateCache` on the same directory).
2. Rendered queries: each bundled instrument at random off-grid rotations and distances, another
   light, random background, gain and noise; top-1 accuracy of CNOS scoring (top-5 mean) among
   all bundled instruments, with the metric scale from depth ("rgbd") and without ("rgb").
3. With --dataset DIR (a synthetic BOP dataset, `toolsight.data.synth`): every GT modal mask
   (visib_fract >= 0.1) is a masklet; top-1 classification accuracy among the dataset's models,
   RGB-D (scale from the median masked depth), RGB only, and RGB with the known distance (the
   GT centre depth, standing in for a triangulated instance). This isolates the descriptor.

    .venv/bin/python benchmarks/bench_templates.py [--views 42 162 642] [--queries 20] \
        [--dataset /tmp/ds/normal_2 --dataset /tmp/ds/hard_2] \
        [--out benchmarks/results/templates.json]

Tune on datasets with seeds 1-99 only; held-out seeds >= 1000 are for final figures.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from _procs import machine_info

from toolsight.data.bop import BopMultiViewDataset
from toolsight.detection.descriptors import create_descriptor, crop_masklet
from toolsight.detection.descriptors.base import Descriptor, MaskedCrop
from toolsight.detection.scoring import TemplateBank, class_scores
from toolsight.detection.templates import TemplateCache, TemplateConfig, build_templates
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import random_rotation
from toolsight.instruments import bundled_instrument, bundled_instruments, instrument_from_mesh
from toolsight.instruments.loading import load_instrument
from toolsight.render import Light, RenderItem, create_renderer
from toolsight.render.base import Renderer

RESULTS = Path(__file__).parent / "results" / "templates.json"


def registration_timing(renderer: Renderer, views: list[int]) -> dict[str, object]:
    base = bundled_instrument("needle_holder")
    mesh = base.mesh.copy()
    while len(mesh.faces) < 18000:
        mesh = mesh.subdivide()
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, visual=mesh.visual, process=False)
    t0 = time.perf_counter()
    inst = instrument_from_mesh(mesh, obj_id=1, name="needle_holder_20k")
    t_inst = time.perf_counter() - t0
    desc = create_descriptor("classical")
    out: dict[str, object] = {
        "faces": len(inst.mesh.faces),
        "render_faces": len(inst.render_mesh.faces),
        "instrument_s": round(t_inst, 3),
        "per_views": {},
    }
    build_templates(inst, renderer, TemplateConfig(n_views=42), desc)  # GL warm-up
    per: dict[str, object] = {}
    for n in views:
        cfg = TemplateConfig(n_views=n)
        with tempfile.TemporaryDirectory() as tmp:
            cache = TemplateCache(tmp)
            t0 = time.perf_counter()
            cache.get_or_build(inst, renderer, cfg, desc)
            cold = time.perf_counter() - t0
            t0 = time.perf_counter()
            cache.get_or_build(inst, renderer, cfg, desc)
            hit = time.perf_counter() - t0
            t0 = time.perf_counter()
            TemplateCache(tmp).get_or_build(inst, renderer, cfg, desc)
            restart = time.perf_counter() - t0
            size = sum(p.stat().st_size for p in Path(tmp).iterdir())
        per[str(n)] = {
            "cold_s": round(cold, 3),
            "registration_s": round(cold + t_inst, 3),
            "cache_hit_s": round(hit, 4),
            "restart_hit_s": round(restart, 4),
            "cache_mb": round(size / 2**20, 1),
        }
        print(
            f"views {n:4d}: cold {cold:.2f} s (+ instrument {t_inst:.2f} s), "
            f"hit {hit * 1e3:.0f} ms, restart {restart * 1e3:.0f} ms, {size / 2**20:.1f} MB"
        )
    out["per_views"] = per
    return out


def rendered_accuracy(
    renderer: Renderer, desc: Descriptor, views: list[int], n_queries: int, seed: int
) -> dict[str, object]:
    insts = bundled_instruments()
    rng = np.random.default_rng(seed)
    K = np.array([[620.0, 0, 319.5], [0, 620.0, 239.5], [0, 0, 1]])
    cam = Camera(K, 640, 480)
    crops: dict[str, list[MaskedCrop]] = {"rgbd": [], "rgb": []}
    labels = []
    for inst in insts:
        key = f"bench/{inst.obj_id}"
        renderer.add_mesh(key, inst.render_mesh)
        for _ in range(n_queries):
            T = np.eye(4)
            T[:3, :3] = random_rotation(rng)
            T[:3, 3] = [rng.uniform(-100, 100), rng.uniform(-80, 80), rng.uniform(800, 1400)]
            ld = rng.normal(size=3)
            ld[2] = abs(ld[2]) + 0.5
            light = Light(tuple(ld), ambient=rng.uniform(0.3, 0.6), diffuse=rng.uniform(0.4, 0.8))
            bg = tuple(int(x) for x in rng.integers(0, 255, 3))
            o = renderer.render([RenderItem(key, T, 1)], cam, light=light, background=bg)
            if o.mask.sum() < 30 or o.rgb is None:
                continue
            noisy = o.rgb * rng.uniform(0.7, 1.3) + rng.normal(0, 6, o.rgb.shape)
            rgb = np.clip(noisy, 0, 255).astype(np.uint8)
            depth = o.depth * (1 + rng.normal(0, 0.003, o.depth.shape))
            crops["rgbd"].append(crop_masklet(rgb, o.mask, depth, cam))
            crops["rgb"].append(crop_masklet(rgb, o.mask, None, cam))
            labels.append(inst.obj_id)
        renderer.remove_mesh(key)  # type: ignore[attr-defined]
    y = np.array(labels)
    out: dict[str, object] = {"n": len(y)}
    for n in views:
        sets = [build_templates(i, renderer, TemplateConfig(n_views=n), desc) for i in insts]
        bank = TemplateBank.from_sets(sets)
        acc = {}
        for mode, cs in crops.items():
            S = class_scores(desc.describe(cs), bank)
            acc[mode] = round(float(np.mean(np.array(bank.obj_ids)[S.argmax(1)] == y)), 3)
        out[str(n)] = acc
        print(
            f"rendered queries, views {n:4d}: top-1 {acc} (n={len(y)}, chance {1 / len(insts):.3f})"
        )
    return out


def dataset_accuracy(
    renderer: Renderer, desc: Descriptor, root: str, views: list[int], cache: TemplateCache
) -> dict[str, object]:
    ds = BopMultiViewDataset(root)
    insts = [
        load_instrument(ds.model_path(o), units="mm", obj_id=o) for o in sorted(ds.models_info())
    ]
    crops: dict[str, list[MaskedCrop]] = {"rgbd": [], "rgb": [], "rgb_known_distance": []}
    labels, vis = [], []
    t0 = time.perf_counter()
    for sid in ds.scene_ids():
        for im in ds.image_ids(sid):
            rgb, depth, cam = ds.load_rgb(sid, im), ds.load_depth(sid, im), ds.camera(sid, im)
            for g in ds.gt(sid, im):
                if g.info is None or g.info.visib_fract < 0.1:
                    continue
                m = ds.load_mask(sid, im, g.gt_idx, True)
                if m is None or m.sum() < 20:
                    continue
                z = float(g.T_cam_from_obj[2, 3])
                crops["rgbd"].append(crop_masklet(rgb, m, depth, cam))
                crops["rgb"].append(crop_masklet(rgb, m, None, cam))
                crops["rgb_known_distance"].append(crop_masklet(rgb, m, None, cam, distance_mm=z))
                labels.append(g.obj_id)
                vis.append(g.info.visib_fract)
    t_crop = time.perf_counter() - t0
    y, vf = np.array(labels), np.array(vis)
    out: dict[str, object] = {"n": len(y), "n_visib_gt_0.5": int((vf > 0.5).sum())}
    for n in views:
        bank = TemplateBank.from_sets(
            [cache.get_or_build(i, renderer, TemplateConfig(n_views=n), desc) for i in insts]
        )
        acc = {}
        for mode, cs in crops.items():
            t0 = time.perf_counter()
            q = desc.describe(cs)
            t_desc = (time.perf_counter() - t0) / max(len(cs), 1)
            ok = np.array(bank.obj_ids)[class_scores(q, bank).argmax(1)] == y
            acc[mode] = {
                "all": round(float(ok.mean()), 3),
                "visib_gt_0.5": round(float(ok[vf > 0.5].mean()), 3),
            }
        out[str(n)] = acc
        print(f"{root}, views {n:4d}: {acc} (n={len(y)})")
    out["ms_per_crop_describe"] = round(t_desc * 1e3, 2)
    out["ms_per_crop_cut"] = round(t_crop / max(3 * len(y), 1) * 1e3, 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--views", type=int, nargs="+", default=[42, 162, 642])
    ap.add_argument("--queries", type=int, default=20, help="rendered queries per instrument")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--dataset", action="append", default=[], help="synthetic BOP dataset root")
    ap.add_argument("--cache", default=None, help="template cache dir (default: a temp dir)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    renderer = create_renderer("egl")
    desc = create_descriptor("classical")
    report: dict[str, object] = {
        "machine": machine_info(renderer),
        "descriptor": f"{desc.name} {desc.version}",
    }
    report["registration"] = registration_timing(renderer, args.views)
    report["rendered_queries"] = rendered_accuracy(
        renderer, desc, args.views, args.queries, args.seed
    )
    with tempfile.TemporaryDirectory() as tmp:
        cache = TemplateCache(args.cache or tmp)
        report["datasets"] = {
            root: dataset_accuracy(renderer, desc, root, args.views, cache) for root in args.dataset
        }
    renderer.release()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
