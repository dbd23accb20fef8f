"""Cost of one 5-view frame set against the number of registered instruments (issue 14, item 6).

A hospital registers a whole tray; only a few instruments are in view. On a held-out-style
synthetic scene (640x480, 5 cameras, RGB-D; seed >= 1000) whose dataset registers two
instruments (`--present`), the `Estimator` (detection -> pose -> verification, warm templates
from the on-disk cache) runs with K registered instruments: the two present ones plus K - 2
others that are never in view (bundled designs, then the same designs with other grip colours
and obj_ids, as a tray holds several sizes and colours of one design). Each frame set runs once
untimed, then `--runs` times; medians of wall and process CPU time per frame set and per stage,
and how many instances were posed.

    nice -n 5 .venv/bin/python benchmarks/bench_registered.py [--counts 6,12,24] [--runs 3] \
        [--out benchmarks/results/registered.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from _procs import machine_info

from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import SynthConfig, generate_dataset
from toolsight.detection.pipeline import DetectionConfig
from toolsight.estimator import Estimator
from toolsight.instruments.bundled import ALL_NAMES, bundled_instrument
from toolsight.instruments.instrument import Instrument
from toolsight.predict import load_dataset_instruments
from toolsight.render import create_renderer

#: grip colours of the tray's variants (the first round uses each design's own colour)
VARIANT_RGB = [(40, 90, 200), (200, 60, 40), (60, 170, 70), (220, 190, 40)]


def tray(present: list[Instrument], k: int) -> list[Instrument]:
    """The present instruments plus k - len(present) others, never in view, unique obj_ids."""
    out = list(present)
    taken = {i.name for i in present}
    next_id = max(i.obj_id for i in present) + 100
    for round_ in range(len(VARIANT_RGB) + 1):
        for name in ALL_NAMES:
            if len(out) >= k:
                return out
            if round_ == 0 and name in taken:
                continue
            rgb = None if round_ == 0 else VARIANT_RGB[round_ - 1]
            out.append(bundled_instrument(name, grip_rgb=rgb, obj_id=next_id))
            next_id += 1
    raise ValueError(f"cannot build a tray of {k} instruments")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="6,12,24")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--present", default="scalpel,forceps")
    ap.add_argument("--seed", type=int, default=1003)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--cache-dir", default=".cache/templates")
    ap.add_argument("--view-processes", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/registered.json")
    args = ap.parse_args()
    counts = [int(c) for c in args.counts.split(",")]
    renderer = create_renderer("egl")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cfg = SynthConfig(
            recordings=1,
            frames=args.frames,
            seed=args.seed,
            instruments=tuple(args.present.split(",")),
        )
        generate_dataset(Path(tmp), cfg)
        ds = BopMultiViewDataset(tmp, "test")
        present = load_dataset_instruments(ds)
        framesets = [ds.load_frameset(s) for s in ds.multiview_samples()]
        for k in counts:
            instruments = tray(present, k)
            t0 = time.perf_counter()
            est = Estimator(
                instruments,
                renderer,
                detection=DetectionConfig(view_processes=args.view_processes),
                cache_dir=args.cache_dir,
            )
            setup_s = time.perf_counter() - t0
            walls, cpus, stages, posed = [], [], [], []
            try:
                for fs in framesets:
                    est.estimate(fs)  # untimed: first-use caches
                    for _ in range(args.runs):
                        c0, w0 = time.process_time(), time.perf_counter()
                        out = est.estimate(fs)
                        walls.append(time.perf_counter() - w0)
                        cpus.append(time.process_time() - c0)
                        stages.append(out.timings_s)
                        posed.append(len(out.poses))
            finally:
                est.close()
            row = {
                "registered": k,
                "setup_s": setup_s,
                "wall_s_median": float(np.median(walls)),
                "cpu_s_median": float(np.median(cpus)),
                "stages_s_median": {s: float(np.median([t[s] for t in stages])) for s in stages[0]},
                "posed_median": float(np.median(posed)),
                "frame_sets": len(framesets),
                "runs": args.runs,
            }
            print(json.dumps(row))
            rows.append(row)
    base = rows[0]["wall_s_median"]
    result = {
        "machine": machine_info(renderer),
        "args": vars(args),
        "rows": rows,
        "ratio_wall_last_to_first": rows[-1]["wall_s_median"] / base,
    }
    renderer.release()
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"ratio {counts[-1]}/{counts[0]} registered: {result['ratio_wall_last_to_first']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
