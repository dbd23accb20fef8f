"""`predict_dataset` `on_sample` callbacks of `toolsight predict` and `toolsight demo`: overlay
images, the rerun 3D view."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from toolsight.cli.common import CliError

if TYPE_CHECKING:
    from toolsight.data.bop import BopMultiViewDataset
    from toolsight.pose.pipeline import PipelineConfig


class OverlayWriter:
    """`predict_dataset` `on_sample` callback: overlays of each sample into a directory
    (`sample_RRR_III.png` mosaic + `sample_RRR_III_camC.png` per view), drawn with the contour
    settings and the smallest mask of the pipeline's `config`."""

    def __init__(
        self,
        dataset: BopMultiViewDataset,
        renderer: Any,
        out_dir: Path,
        config: PipelineConfig,
        names: dict[int, str] | None = None,
        coarse: bool = False,
    ) -> None:
        from toolsight.predict import load_dataset_instruments

        instruments = load_dataset_instruments(dataset)
        self.keys = {ins.obj_id: ins.render_key for ins in instruments}
        self.infos = {ins.obj_id: ins.info for ins in instruments}
        self.renderer = renderer
        self.out_dir = out_dir
        self.contour_config = config.contour
        self.names = names
        self.coarse = coarse
        self.min_mask_px = config.min_mask_px
        self.written: list[Path] = []

    def __call__(self, result: Any, frameset: Any, instances: Any) -> None:
        from toolsight.viz import draw_calibration_warning, sample_overlays, write_sample_overlays

        overlays = sample_overlays(
            frameset,
            self.renderer,
            result.poses,
            instances,
            self.keys,
            self.infos,
            self.names,
            self.contour_config,
            coarse=self.coarse,
            min_mask_px=self.min_mask_px,
        )
        for c, check in getattr(result, "calibration_check", {}).items():
            if check.flagged and c in overlays:
                draw_calibration_warning(overlays[c], check.residual_px, check.others_px)
        stem = f"sample_{result.sample.recording:03d}_{result.sample.index:03d}"
        self.written += write_sample_overlays(self.out_dir, stem, overlays)


def rerun_recorder(
    dataset: BopMultiViewDataset, path: Path, names: dict[int, str] | None = None
) -> Any:
    """The `--rerun` recorder of a dataset's samples (`toolsight.rerun_view`)."""
    from toolsight.predict import load_dataset_instruments

    try:
        from toolsight.rerun_view import PredictRecorder

        return PredictRecorder(path, load_dataset_instruments(dataset), names)
    except ImportError as exc:
        raise CliError(f"--rerun: {exc}") from None


@contextmanager
def rerun_recording(
    dataset: BopMultiViewDataset,
    path: str | None,
    wrote: str,
    names: dict[int, str] | None = None,
) -> Iterator[Any]:
    """The `--rerun` recorder of `path` (None without one), closed on exit; once the block has
    run, `wrote` printed with the frame sets recorded (`{frames}`) and the file (`{path}`)."""
    recorder = rerun_recorder(dataset, Path(path), names) if path else None
    try:
        yield recorder
    finally:
        if recorder is not None:
            recorder.close()
    if recorder is not None:
        print(wrote.format(frames=recorder.recording.frames, path=path))


def each(*callbacks: Any) -> Any:
    """One `on_sample` callback calling every given one (None: none given)."""
    given = [c for c in callbacks if c is not None]
    if not given:
        return None

    def call(*a: Any) -> None:
        for c in given:
            c(*a)

    return call
