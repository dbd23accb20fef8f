"""Masklet proposals: recall, oracle mask AP and speed on synthetic datasets.

For every image of a synthetic BOP dataset (`toolsight.data.synth`), run a proposer on the view
(RGB-D and RGB only) and measure against the GT modal masks (`mask_visib`, GTs with
visib_fract >= 0.1; the others are ignored, BOP22):

- recall@0.5 / recall@0.75: fraction of GTs with a masklet of mask IoU >= 0.5 / 0.75;
- oracle mask AP (the scoring oracle of the ablation, `toolsight.detection.oracle`): each
  masklet is scored by its IoU with the best GT modal mask of its image and gets that GT's
  obj_id, then COCO mask AP (`toolsight.eval.detection_ap`). "oracle_ap" applies per-class
  greedy mask NMS (IoU > 0.5, `toolsight.detection.scoring.nms`) to the oracle-scored masklets
  first, as the scorer does; "oracle_ap_raw" does not (duplicates count as FPs);
- masklets per view and milliseconds per view.

Usage (tuning seeds 1-99 only; held-out seeds >= 1000 for final figures):

    .venv/bin/python benchmarks/bench_proposals.py --seeds 7 9 11 13 --hard-seeds 8 10 12 14 \
        --recordings 4 --frames 1 [--proposer classical] [--out benchmarks/results/x.json]

Timing: wall and CPU (process) time of `propose` per 640x480 view; the CPU figure is the one to
compare on a shared machine.

Datasets are generated once under --cache (default /tmp/ts_bench_proposals) and reused.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from _procs import machine_info

from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.frameset import View
from toolsight.detection.oracle import oracle_scores
from toolsight.detection.proposals import Proposer, create_proposer
from toolsight.detection.scoring import mask_iou_matrix, nms
from toolsight.detection.types import Masklet
from toolsight.eval.coco_results import Detection, bbox_from_mask
from toolsight.eval.detection_ap import GtObject, detection_ap


@dataclass
class _Gt:
    obj_id: int
    mask: np.ndarray
    visib_fract: float
    bbox_obj: tuple[float, float, float, float]


class DepthCCProposer:
    """Reference baseline (issue 3): support-plane removal + connected components of the
    pixels more than `min_height_mm` above the plane; nothing without depth."""

    name = "depth_cc"

    def __init__(self, min_height_mm: float = 6.0, min_area_px: int = 20) -> None:
        self.min_height_mm = min_height_mm
        self.min_area_px = min_area_px

    def propose(self, view: View) -> list[Masklet]:
        import cv2

        from toolsight.detection.proposals.classical import fit_plane_ransac

        if view.depth is None:
            return []
        d = np.asarray(view.depth, np.float32)
        valid = d > 0
        K = view.camera.K
        vs, us = np.nonzero(valid[::4, ::4])
        z = d[::4, ::4][vs, us]
        pts = np.stack([(us * 4 - K[0, 2]) * z / K[0, 0], (vs * 4 - K[1, 2]) * z / K[1, 1], z], 1)
        plane = fit_plane_ransac(pts.astype(np.float64), np.random.default_rng(0))
        if plane is None:
            return []
        h, w = d.shape
        u = (np.arange(w) - K[0, 2]) / K[0, 0]
        v = (np.arange(h) - K[1, 2]) / K[1, 1]
        height = d * (plane[0] * u[None, :] + plane[1] * v[:, None] + plane[2]) + plane[3]
        fg = (valid & (height > self.min_height_mm) & (height < 400.0)).astype(np.uint8)
        fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
        out = []
        for i in range(1, n):
            if stats[i, cv2.CC_STAT_AREA] >= self.min_area_px:
                out.append(Masklet.from_mask(view.cam_id, labels == i, 1.0))
        return out


def _detection(key: tuple[int, int], obj_id: int, score: float, m: Masklet) -> Detection:
    return Detection(key[0], key[1], obj_id, score, bbox_from_mask(m.mask), m.mask)


def _ensure_dataset(cache: Path, seed: int, hard: bool, recordings: int, frames: int) -> Path:
    from toolsight.data.synth import SynthConfig, generate_dataset

    root = cache / f"{'h' if hard else 'n'}{seed}_r{recordings}_f{frames}"
    if not (root / "test" / "done").is_file():
        generate_dataset(
            root, SynthConfig(recordings=recordings, frames=frames, seed=seed, hard=hard)
        )
        (root / "test" / "done").write_text("ok")
    return root


def evaluate(
    proposer: Proposer, roots: list[Path], depth: bool, nms_iou: float = 0.5
) -> dict[str, float]:
    """Recall / oracle AP / timing of `proposer` over the images of the datasets in `roots`."""
    gts_ap: dict[tuple[int, int], list[GtObject]] = {}
    dets: list[Detection] = []
    dets_raw: list[Detection] = []
    hit50 = hit75 = n_gt = 0
    n_masklets: list[int] = []
    times: list[float] = []
    cpu: list[float] = []
    for k, root in enumerate(roots):
        ds = BopMultiViewDataset(root)
        for sid in ds.scene_ids():
            for im in ds.image_ids(sid):
                key = (k * 1_000_000 + sid, im)
                cam = ds.camera(sid, im)
                rgb = ds.load_rgb(sid, im)
                d = ds.load_depth(sid, im) if depth else None
                view = View(sid % 1000, cam, rgb, d)
                gts: list[_Gt] = []
                for g in ds.gt(sid, im):
                    m = ds.load_mask(sid, im, g.gt_idx, visible=True)
                    if m is None or g.info is None:
                        continue
                    bb = tuple(float(v) for v in g.info.bbox_obj)
                    gts.append(_Gt(g.obj_id, m, g.info.visib_fract, bb))  # type: ignore[arg-type]
                gts_ap[key] = [GtObject(g.obj_id, g.bbox_obj, g.mask, g.visib_fract) for g in gts]
                t0, c0 = time.perf_counter(), time.process_time()
                masklets = proposer.propose(view)
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                n_masklets.append(len(masklets))
                iou = (
                    mask_iou_matrix([m.mask for m in masklets], [g.mask for g in gts])
                    if masklets and gts
                    else np.zeros((len(masklets), len(gts)))
                )
                for j, g in enumerate(gts):
                    if g.visib_fract < 0.1:
                        continue
                    n_gt += 1
                    best = float(iou[:, j].max()) if len(masklets) else 0.0
                    hit50 += best >= 0.5
                    hit75 += best >= 0.75
                scored = oracle_scores(masklets, [g.mask for g in gts], [g.obj_id for g in gts])
                by_class: dict[int, list[Masklet]] = {}
                for m in scored:
                    ((obj_id, score),) = m.class_scores.items()
                    dets_raw.append(_detection(key, obj_id, score, m))
                    by_class.setdefault(obj_id, []).append(m)
                for obj_id, ms in by_class.items():  # per-class mask NMS, as the scorer does
                    sc = np.array([m.class_scores[obj_id] for m in ms])
                    for q in nms(ms, sc, nms_iou, "mask"):
                        dets.append(_detection(key, obj_id, float(sc[q]), ms[q]))
    ap = detection_ap(gts_ap, dets, "segm")
    ap_raw = detection_ap(gts_ap, dets_raw, "segm")
    t = np.asarray(times) * 1000.0
    return {
        "images": float(len(times)),
        "gts": float(n_gt),
        "recall50": hit50 / max(n_gt, 1),
        "recall75": hit75 / max(n_gt, 1),
        "oracle_ap": ap.ap,
        "oracle_ap50": ap.ap50,
        "oracle_ap_raw": ap_raw.ap,
        **{f"ap_obj{k}": v for k, v in sorted(ap.per_class_ap.items())},
        "masklets_mean": float(np.mean(n_masklets)) if n_masklets else 0.0,
        "masklets_max": float(np.max(n_masklets)) if n_masklets else 0.0,
        "ms_median": float(np.median(t)) if t.size else float("nan"),
        "ms_p90": float(np.percentile(t, 90)) if t.size else float("nan"),
        "cpu_ms_median": float(np.median(cpu) * 1000.0) if cpu else float("nan"),
        "cpu_ms_p90": float(np.percentile(cpu, 90) * 1000.0) if cpu else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="*", default=[7, 9, 11, 13])
    p.add_argument("--hard-seeds", type=int, nargs="*", default=[8, 10, 12, 14])
    p.add_argument("--recordings", type=int, default=4)
    p.add_argument("--frames", type=int, default=1)
    p.add_argument(
        "--proposer", default="classical", help="a registered backend, or depth_cc (baseline)"
    )
    p.add_argument("--cache", type=Path, default=Path("/tmp/ts_bench_proposals"))
    p.add_argument(
        "--normal-roots",
        type=Path,
        nargs="*",
        default=[],
        help="existing normal-mode datasets (instead of --seeds)",
    )
    p.add_argument(
        "--hard-roots",
        type=Path,
        nargs="*",
        default=[],
        help="existing hard-mode datasets (instead of --hard-seeds)",
    )
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    proposer: Proposer = (
        DepthCCProposer() if args.proposer == "depth_cc" else create_proposer(args.proposer)
    )
    rows: dict[str, dict[str, float]] = {}
    for hard, seeds, given in (
        (False, args.seeds, args.normal_roots),
        (True, args.hard_seeds, args.hard_roots),
    ):
        roots = list(given) or [
            _ensure_dataset(args.cache, s, hard, args.recordings, args.frames) for s in seeds
        ]
        if not roots:
            continue
        for depth in (True, False):
            name = f"{'hard' if hard else 'normal'} {'RGB-D' if depth else 'RGB'}"
            rows[name] = evaluate(proposer, roots, depth)
    cols = [
        "recall50",
        "recall75",
        "oracle_ap",
        "oracle_ap50",
        "oracle_ap_raw",
        "masklets_mean",
        "masklets_max",
        "ms_median",
        "ms_p90",
    ]
    print(
        f"proposer={args.proposer} seeds={args.seeds} hard_seeds={args.hard_seeds} "
        f"recordings={args.recordings} frames={args.frames}"
    )
    print(f"{'':14s} " + " ".join(f"{c:>13s}" for c in ["gts", *cols]))
    for name, r in rows.items():
        print(f"{name:14s} " + " ".join(f"{r[c]:13.3f}" for c in ["gts", *cols]))
    for name, r in rows.items():
        per = " ".join(f"{k[6:]}:{v:.2f}" for k, v in r.items() if k.startswith("ap_obj"))
        print(f"{name:14s} per-object oracle AP {per}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args_ = {k: str(v) for k, v in vars(args).items()}
        report = {"machine": machine_info(), "args": args_, "rows": rows}
        args.out.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
