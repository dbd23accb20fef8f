"""What the commands share: the user-facing error (and `user_errors`, which turns library
errors into it), progress bars, the EGL renderer, opening a dataset, the template prebuild, the
keyword arguments of the shared options, the prologue of the dataset commands, `predict_dataset`
with a bar."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from toolsight.data.bop import BopMultiViewDataset
    from toolsight.predict import PredictionRun


class CliError(Exception):
    """A user-facing error: printed as `toolsight: error: ...`, exit code 2."""


@contextmanager
def user_errors(*kinds: type[Exception]) -> Iterator[None]:
    """An exception of `kinds` raised inside becomes a CliError with the same text."""
    try:
        yield
    except kinds as exc:
        raise CliError(str(exc)) from None


@contextmanager
def egl_renderer() -> Iterator[Any]:
    """An EGL renderer (`create_renderer("egl")`), released on exit."""
    from toolsight.render import create_renderer

    renderer = create_renderer("egl")
    try:
        yield renderer
    finally:
        renderer.release()


def progress_bar(desc: str, total: int | None = None, quiet: bool = False) -> Any:
    """A tqdm bar on stderr (returned as Any: tqdm's stubs are optional); disabled with
    `--quiet` and when stderr is not a terminal (logs, pipes, tests)."""
    from tqdm import tqdm

    disable = quiet or not (hasattr(sys.stderr, "isatty") and sys.stderr.isatty())
    return tqdm(
        total=total,
        desc=desc,
        unit="it",
        dynamic_ncols=True,
        file=sys.stderr,
        disable=disable,
        leave=False,
    )


def bar_callback(bar: Any) -> Callable[[int, int], None]:
    """A `progress(done, total)` callback that drives `bar`."""

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    return progress


@contextmanager
def bar_progress(desc: str, quiet: bool) -> Iterator[Callable[[int, int], None]]:
    """A `progress(done, total)` callback driving a `progress_bar(desc)`, closed on exit."""
    bar = progress_bar(desc, quiet=quiet)
    try:
        yield bar_callback(bar)
    finally:
        bar.close()


def open_dataset(root: str, split: str, rig: str | None = None) -> BopMultiViewDataset:
    """The dataset's split; with `rig` (a rig.json), its cameras replace scene_camera.json's."""
    from toolsight.data.bop import BopMultiViewDataset

    with user_errors(FileNotFoundError, ValueError):
        cameras = None
        if rig is not None:
            from toolsight.rig import read_rig

            cameras = read_rig(rig).cameras
        return BopMultiViewDataset(Path(root), split, rig=cameras)


def grouping_line(dataset: BopMultiViewDataset, args: argparse.Namespace) -> str:
    """The dataset's multi-view grouping for --cams/--min-views as one line (CliError on a bad
    camera or --min-views)."""
    with user_errors(ValueError):
        return dataset.multiview_grouping(args.cams, min_views=args.min_views).summary()


def prebuild_templates(
    dataset: BopMultiViewDataset, renderer: Any, args: argparse.Namespace
) -> None:
    """With `--masks pipeline`: build (or load) every instrument's detection templates into the
    --template-cache with a progress bar (none with --quiet), so that the detector then only
    loads them. No-op with GT masks or without a cache."""
    if args.masks != "pipeline" or args.template_cache is None:
        return
    from toolsight.detection.descriptors import create_descriptor
    from toolsight.detection.pipeline import DetectionConfig
    from toolsight.detection.templates import TemplateCache
    from toolsight.predict import load_dataset_instruments

    cfg = DetectionConfig()
    descriptor = create_descriptor(cfg.descriptor, **cfg.backend_kwargs.get(cfg.descriptor, {}))
    cache = TemplateCache(args.template_cache)
    instruments = load_dataset_instruments(dataset)
    bar = progress_bar("templates", total=len(instruments), quiet=args.quiet)
    try:
        for ins in instruments:
            cache.get_or_build(ins, renderer, cfg.templates, descriptor)
            bar.update(1)
    finally:
        bar.close()


@contextmanager
def sample_session(args: argparse.Namespace) -> Iterator[tuple[BopMultiViewDataset, Any]]:
    """The prologue of `predict` and `track`: the dataset of --dataset/--split/--rig (its
    multi-view grouping printed) and an EGL renderer, with the detection templates prebuilt for
    `--masks pipeline`; a library ValueError inside becomes a CliError."""
    dataset = open_dataset(args.dataset, args.split, args.rig)
    print(grouping_line(dataset, args))
    with egl_renderer() as renderer, user_errors(ValueError):
        prebuild_templates(dataset, renderer, args)
        yield dataset, renderer


def sample_options(args: argparse.Namespace) -> dict[str, Any]:
    """The `predict_dataset` / `track_dataset` keyword arguments that the options of
    `options.add_sample_options` give."""
    return {
        "cams": args.cams,
        "min_views": args.min_views,
        "masks": args.masks,
        "use_depth": not args.no_depth,
        "limit": args.limit,
        "cache_dir": args.template_cache,
    }


def predict_with_bar(
    dataset: BopMultiViewDataset, renderer: Any, quiet: bool, **kwargs: Any
) -> PredictionRun:
    """`predict_dataset(dataset, renderer, **kwargs)` with a "predict samples" progress bar."""
    from toolsight.predict import predict_dataset

    with bar_progress("predict samples", quiet) as progress:
        return predict_dataset(dataset, renderer, progress=progress, **kwargs)
