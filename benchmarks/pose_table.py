"""Evaluate the CSVs of `run_pose_heldout.sh` and print the pose table of issue 4 (markdown).

Each CSV in OUT is named `{data}_v{views}_{input}_{masks}_{stage}.csv` (data: n = normal, h =
hard; views: 5 = cameras 0-4, 2 = cameras 1,2; input: rgbd / rgb; masks: gt / pipeline;
stage: coarse / contour). A `{name}.limit` file holds the number of multi-view samples the run
was limited to (`predict --limit`): only those samples are evaluated. The predict log
`{name}.log` gives the median seconds per instance.

    .venv/bin/python benchmarks/pose_table.py OUT [--json benchmarks/results/pose_heldout.json]
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from _procs import machine_info

from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.bop_types import MultiViewSample
from toolsight.eval.evaluate import evaluate_poses, report_to_dict

NAME = re.compile(
    r"^(?P<data>[nh])_v(?P<views>[25])_(?P<input>rgbd|rgb)_(?P<masks>gt|pipeline)_"
    r"(?P<stage>coarse|contour)$"
)
CAMS = {"5": (0, 1, 2, 3, 4), "2": (1, 2)}


class _FirstSamples:
    """A dataset view whose multi-view samples are the first `limit` of the dataset's (the
    samples `predict --limit` processed)."""

    def __init__(self, dataset: BopMultiViewDataset, limit: int) -> None:
        self._ds = dataset
        self._limit = limit

    def multiview_samples(
        self, cams: Sequence[int] | None = None, tol_us: int = 8000
    ) -> list[MultiViewSample]:
        return list(self._ds.multiview_samples(cams, tol_us=tol_us))[: self._limit]

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ds, name)


def _seconds_per_instance(log: Path) -> float | None:
    if not log.exists():
        return None
    m = re.search(r"median ([0-9.]+) s per instance", log.read_text(errors="replace"))
    return float(m.group(1)) if m else None


def evaluate_all(out: Path) -> list[dict[str, Any]]:
    rows = []
    datasets: dict[str, BopMultiViewDataset] = {}
    for csv in sorted(out.glob("*.csv")):
        m = NAME.match(csv.stem)
        if m is None:
            continue
        key = m.groupdict()
        ds = datasets.setdefault(key["data"], BopMultiViewDataset(out / key["data"]))
        limit_file = csv.with_suffix(".limit")
        limit = int(limit_file.read_text()) if limit_file.exists() else None
        target = ds if limit is None else _FirstSamples(ds, limit)
        report = evaluate_poses(target, csv, cams=CAMS[key["views"]])
        d = report_to_dict(report)
        rows.append(
            {
                "name": csv.stem,
                **key,
                "samples": limit
                if limit is not None
                else len(ds.multiview_samples(CAMS[key["views"]])),
                "seconds_per_instance": _seconds_per_instance(csv.with_suffix(".log")),
                "overall": d["overall"],
                "per_object": d["per_object"],
            }
        )
    return rows


def _f(v: float | None, fmt: str = ".2f") -> str:
    return "–" if v is None else format(v, fmt)


def markdown(rows: list[dict[str, Any]]) -> str:
    order = {
        "n": 0,
        "h": 1,
        "5": 0,
        "2": 1,
        "rgbd": 0,
        "rgb": 1,
        "gt": 0,
        "pipeline": 1,
        "coarse": 0,
        "contour": 1,
    }
    rows = sorted(
        rows, key=lambda r: tuple(order[r[k]] for k in ("data", "masks", "views", "input", "stage"))
    )
    lines = [
        "| data | masks | views | input | stage | samples | targets (missing)"
        " | ADD(-S) mean ± std mm | median mm | Δt mean ± std mm | median"
        " | ΔR mean ± std ° | median | recall 0.1·d"
        " | recall 5 mm/5° | s/instance |",
        "|" + "---|" * 16,
    ]
    for r in rows:
        o = r["overall"]
        a, t, d = o["add_s_mm"], o["dt_mm"], o["dr_deg"]
        lines.append(
            f"| {'normal' if r['data'] == 'n' else 'hard'} | {r['masks']} | {r['views']} "
            f"| {'RGB-D' if r['input'] == 'rgbd' else 'RGB'} | {r['stage']} | {r['samples']} "
            f"| {o['n_targets']} ({o['n_missing']}) "
            f"| {_f(a['mean'])} ± {_f(a['std'])} | {_f(a['median'])} "
            f"| {_f(t['mean'])} ± {_f(t['std'])} | {_f(t['median'])} "
            f"| {_f(d['mean'])} ± {_f(d['std'])} | {_f(d['median'])} "
            f"| {_f(o['recall_add'], '.3f')} | {_f(o['recall_mm_deg'], '.3f')} "
            f"| {_f(r['seconds_per_instance'])} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("out", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rows = evaluate_all(args.out)
    print(markdown(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        doc = {"machine": machine_info(), "rows": rows}  # the predict runs' machine (same venv)
        args.json.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
