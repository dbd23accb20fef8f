"""`toolsight track`: tracking mode over a sequence."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from toolsight.cli.common import sample_options, sample_session
from toolsight.cli.options import add_sample_options, command_parser

if TYPE_CHECKING:
    from toolsight.tracking.dataset import TrackedSample


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = command_parser(
        sub,
        common,
        "track",
        run,
        help="tracking mode over a sequence: first frame in full, then refine from the last pose",
    )
    add_sample_options(
        p,
        limit_help="at most N samples per recording",
        rig=True,
        masks_help="detections of the full estimation (first frame, fallback); tracking never "
        "uses GT",
        results_out=True,
    )


def _show(ts: TrackedSample, quiet: bool) -> None:
    """One line per tracked sample (none with --quiet): each instrument's path and confidence,
    the time."""
    if quiet:
        return
    parts = [
        f"obj {u.obj_id} {u.path.value} conf {u.confidence:.2f}"
        + (f" ({u.message})" if u.message and u.path.value != "tracked" else "")
        for u in ts.updates
    ]
    print(
        f"rec {ts.sample.recording} sample {ts.sample.index}: {'; '.join(parts) or '-'} "
        f"[{ts.seconds * 1000:.0f} ms]"
    )


def run(args: argparse.Namespace) -> int:
    from toolsight.eval.bop_results import write_bop_csv
    from toolsight.tracking.dataset import track_dataset

    with sample_session(args) as (dataset, renderer):
        tracked = track_dataset(
            dataset,
            renderer,
            **sample_options(args),
            on_sample=lambda ts: _show(ts, args.quiet),
        )
    write_bop_csv(Path(args.out), tracked.estimates)
    counts = ", ".join(f"{k} {v}" for k, v in tracked.path_counts().items())
    print(
        f"{len(tracked.samples)} multi-view samples; tracking updates: {counts}; "
        f"wrote {len(tracked.estimates)} rows to {args.out}"
    )
    return 0
