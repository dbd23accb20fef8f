"""Detection stage as one call (docs/architecture.md steps 1-4): registered instruments' templates,
per-view masklet proposals, CNOS scoring, multi-view association -> 3D instances."""

from __future__ import annotations

import multiprocessing
import pickle
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from toolsight.config_checks import check_at_least
from toolsight.data.frameset import FrameSet, View
from toolsight.detection.association import AssociationConfig, associate
from toolsight.detection.descriptors import create_descriptor
from toolsight.detection.descriptors.base import Descriptor
from toolsight.detection.proposals import create_proposer
from toolsight.detection.proposals.base import Proposer
from toolsight.detection.scoring import ScoringConfig, TemplateBank, score_view
from toolsight.detection.templates import TemplateCache, TemplateConfig, build_templates
from toolsight.detection.types import Instance3D, Masklet
from toolsight.instruments.instrument import Instrument
from toolsight.presets import DETECTION_SCORING, ROBUST
from toolsight.render.base import Renderer


@dataclass(frozen=True)
class DetectionConfig:
    """Detection-stage settings.

    Attributes:
        proposer: proposal backend name ("classical", "sam2").
        descriptor: descriptor backend name ("classical", "dinov2").
        backend_kwargs: extra keyword arguments per backend name (e.g. models_dir).
        templates: template rendering settings.
        scoring: CNOS scoring settings (default `toolsight.presets.DETECTION_SCORING`: all
            classes kept for the association's argmax).
        association: association settings (default `toolsight.presets.ROBUST`: gates +
            monocular fallback + support re-scoring; `presets.PAPER`: the paper's).
        use_depth: use depth where the frame set has it.
        view_processes: processes `Detector.detect` runs the views on: this one plus
            view_processes - 1 worker processes (spawned on the first `detect`, holding copies
            of the backends and templates), which get every view_processes-th view. The GIL
            keeps threads from using a second core (the per-proposal work is many small numpy
            calls); processes do. Results equal the sequential ones (same code per view, masks
            sent back cropped to their bbox); 1 = off (default). (Threads were measured and
            dropped: on the 2-core dev machine 2 threads were slower when it was quiet, wall
            1.01 vs 0.89 s per 5-view frame set.) The backends must pickle (the classical ones
            do); `Detector.close` stops the workers (they also stop when the detector is
            garbage-collected).
    """

    proposer: str = "classical"
    descriptor: str = "classical"
    backend_kwargs: dict[str, dict[str, object]] = field(default_factory=dict)
    templates: TemplateConfig = field(default_factory=TemplateConfig)
    scoring: ScoringConfig = DETECTION_SCORING
    association: AssociationConfig = ROBUST
    use_depth: bool = True
    view_processes: int = 1

    def __post_init__(self) -> None:
        check_at_least(self, 1, "view_processes")


@dataclass
class DetectionOutput:
    """What the detection stage found in one frame set."""

    masklets: dict[int, list[Masklet]]
    instances: list[Instance3D]
    timings_s: dict[str, float]


#: A masklet as sent back by a worker process: cam_id, bbox (x, y, w, h), proposal score,
#: class scores, class evidence, the (h, w) bool mask inside the bbox.
_PackedMasklet = tuple[
    int, tuple[int, int, int, int], float, dict[int, float], dict[int, float] | None, np.ndarray
]

#: Per worker process: the backends and settings `_worker_detect_view` uses.
_WORKER: dict[str, object] = {}


def _propose_and_score(
    proposer: Proposer,
    descriptor: Descriptor,
    bank: TemplateBank,
    scoring: ScoringConfig,
    view: View,
) -> tuple[list[Masklet], float, float]:
    """Steps 2-3 of one view (the view's depth already dropped where unused): kept masklets,
    proposal and scoring wall times (s)."""
    ta = time.perf_counter()
    proposals = proposer.propose(view)
    tb = time.perf_counter()
    scored = score_view(proposals, view, descriptor, bank, scoring)
    return scored, tb - ta, time.perf_counter() - tb


def _worker_init(
    proposer: Proposer, descriptor: Descriptor, bank: TemplateBank, scoring: ScoringConfig
) -> None:
    cv2.setNumThreads(1)  # one core per worker: OpenCV's own threads would only compete
    _WORKER.update(proposer=proposer, descriptor=descriptor, bank=bank, scoring=scoring)


def _worker_detect_view(view: View) -> tuple[list[_PackedMasklet], float, float]:
    """`_propose_and_score` in a worker process, masks cropped to their bbox for the trip."""
    ms, dp, ds = _propose_and_score(
        _WORKER["proposer"],  # type: ignore[arg-type]
        _WORKER["descriptor"],  # type: ignore[arg-type]
        _WORKER["bank"],  # type: ignore[arg-type]
        _WORKER["scoring"],  # type: ignore[arg-type]
        view,
    )
    packed = []
    for m in ms:
        x, y, w, h = m.bbox_xywh
        sub = m.mask[y : y + h, x : x + w].copy()
        packed.append((m.cam_id, m.bbox_xywh, m.score, m.class_scores, m.class_evidence, sub))
    return packed, dp, ds


def _unpack(packed: list[_PackedMasklet], shape_hw: tuple[int, int]) -> list[Masklet]:
    out = []
    for cam_id, (x, y, w, h), score, class_scores, evidence, sub in packed:
        full = np.zeros(shape_hw, bool)
        full[y : y + h, x : x + w] = sub
        out.append(Masklet(cam_id, full, (x, y, w, h), score, class_scores, evidence))
    return out


def _check_picklable(backends: Mapping[str, object]) -> None:
    """`view_processes` > 1 sends the backends to worker processes: fail early, naming the
    backend, when one cannot be pickled (e.g. an ONNX Runtime session)."""
    for name, backend in backends.items():
        try:
            pickle.dumps(backend)
        except Exception as exc:  # pickling errors come as TypeError, PicklingError, ...
            raise ValueError(
                f"view_processes > 1 needs backends that can be sent to worker processes; the "
                f"{name!r} backend cannot ({type(exc).__name__}: {exc}): use view_processes=1"
            ) from None


def associate_views(
    scored: Mapping[int, Sequence[Masklet]],
    frameset: FrameSet,
    diameters: Mapping[int, float],
    lengths: Mapping[int, float],
    config: AssociationConfig,
    use_depth: bool,
) -> list[Instance3D]:
    """Step 4 on a frame set: `associate` the scored masklets of its views (cam_id -> that
    view's `Detector.detect_view` output) with the cameras and, when `use_depth`, the depth
    of `frameset`. `diameters` / `lengths`: per obj_id, mm (`Detector.diameters` /
    `Detector.lengths`; the association service reads them from the template cache).

    Raises:
        ValueError: `scored` has a cam_id that is not in the frame set.
    """
    cams = {v.cam_id: v.camera for v in frameset.views}
    missing = [c for c in scored if c not in cams]
    if missing:
        raise ValueError(f"scored has cam_id {missing[0]} that is not in the frame set")
    return associate(
        [m for ms in scored.values() for m in ms],
        cams,
        diameters,
        config,
        depths={v.cam_id: (v.depth if use_depth else None) for v in frameset.views},
        lengths_mm=lengths,
    )


class Detector:
    """Holds the backends and every registered instrument's templates (built or loaded from the
    on-disk cache once); `detect` runs proposals, scoring and association on a frame set."""

    def __init__(
        self,
        instruments: Sequence[Instrument],
        renderer: Renderer,
        config: DetectionConfig | None = None,
        cache_dir: str | Path | None = None,
    ) -> None:
        self.config = cfg = config or DetectionConfig()
        self.instruments = {ins.obj_id: ins for ins in instruments}
        self.proposer = create_proposer(cfg.proposer, **cfg.backend_kwargs.get(cfg.proposer, {}))
        self.descriptor = create_descriptor(
            cfg.descriptor, **cfg.backend_kwargs.get(cfg.descriptor, {})
        )
        if cfg.view_processes > 1:
            _check_picklable({cfg.proposer: self.proposer, cfg.descriptor: self.descriptor})
        cache = TemplateCache(cache_dir) if cache_dir is not None else None
        sets = []
        for ins in instruments:
            if cache is not None:
                sets.append(cache.get_or_build(ins, renderer, cfg.templates, self.descriptor))
            else:
                sets.append(build_templates(ins, renderer, cfg.templates, self.descriptor))
        self.template_sets = {s.obj_id: s for s in sets}
        self.bank = TemplateBank.from_sets(sets)
        self.diameters = {ins.obj_id: ins.diameter for ins in instruments}
        self.lengths = {s.obj_id: s.median_length_mm for s in sets}
        self._pool: ProcessPoolExecutor | None = None

    def _view_input(self, view: View) -> View:
        if self.config.use_depth or view.depth is None:
            return view
        return View(view.cam_id, view.camera, view.rgb, None, view.timestamp_us, view.image_ref)

    def _detect_view_timed(self, view: View) -> tuple[list[Masklet], float, float]:
        return _propose_and_score(
            self.proposer, self.descriptor, self.bank, self.config.scoring, self._view_input(view)
        )

    def _process_pool(self) -> ProcessPoolExecutor:
        """The worker processes of `config.view_processes` (spawned once, on first use)."""
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.config.view_processes - 1,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init,
                initargs=(self.proposer, self.descriptor, self.bank, self.config.scoring),
            )
        return self._pool

    def worker_pids(self) -> list[int]:
        """Process ids of the running `config.view_processes` workers (empty when none), e.g.
        to count their CPU time."""
        if self._pool is None:
            return []
        return [p.pid for p in getattr(self._pool, "_processes", {}).values() if p.pid]

    def close(self) -> None:
        """Stop the worker processes of `config.view_processes`, if any were started."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def _detect_views_in_processes(
        self, views: list[View]
    ) -> list[tuple[list[Masklet], float, float]]:
        """Every view_processes-th view (from the second) on a worker process, the others
        here, concurrently; results in view order."""
        P = self.config.view_processes
        pool = self._process_pool()
        remote: dict[int, Future[tuple[list[_PackedMasklet], float, float]]] = {
            i: pool.submit(_worker_detect_view, self._view_input(v))
            for i, v in enumerate(views)
            if i % P != 0
        }
        local = {i: self._detect_view_timed(v) for i, v in enumerate(views) if i % P == 0}
        out = []
        for i, v in enumerate(views):
            if i in local:
                out.append(local[i])
            else:
                packed, dp, ds = remote[i].result()
                out.append((_unpack(packed, v.rgb.shape[:2]), dp, ds))
        return out

    def detect_view(self, view: View) -> list[Masklet]:
        """Steps 2-3 for one view: masklet proposals, descriptors and CNOS scoring (threshold +
        per-class NMS); the view's depth is ignored when `config.use_depth` is False.

        Returns:
            The view's kept masklets, best first, with `class_scores` filled.
        """
        return self._detect_view_timed(view)[0]

    def associate_views(
        self, scored: Mapping[int, Sequence[Masklet]], frameset: FrameSet
    ) -> list[Instance3D]:
        """Step 4: multi-view association of the scored masklets of `frameset`'s views.

        Args:
            scored: cam_id -> that view's output of `detect_view`.
            frameset: the frame set the masklets come from (cameras; depth when
                `config.use_depth`).
        Returns:
            3D instances, best score first.
        """
        return associate_views(
            scored,
            frameset,
            self.diameters,
            self.lengths,
            self.config.association,
            self.config.use_depth,
        )

    def detect(self, frameset: FrameSet) -> DetectionOutput:
        """Steps 2-4 on a frame set: `detect_view` per view (in `config.view_processes`
        processes), then `associate_views`. `timings_s`: "proposals" and "scoring" sum the
        views' wall times of each (with processes their sum can exceed "total", the wall time
        of the call), "association" its wall time, s."""
        t0 = time.perf_counter()
        views = list(frameset.views)
        if self.config.view_processes > 1 and len(views) > 1:
            results = self._detect_views_in_processes(views)
        else:
            results = [self._detect_view_timed(v) for v in views]
        scored: dict[int, list[Masklet]] = {}
        t_prop = t_score = 0.0
        for view, (ms, dp, ds) in zip(views, results, strict=True):
            scored[view.cam_id] = ms
            t_prop += dp
            t_score += ds
        t1 = time.perf_counter()
        instances = self.associate_views(scored, frameset)
        t2 = time.perf_counter()
        return DetectionOutput(
            scored,
            instances,
            {
                "proposals": t_prop,
                "scoring": t_score,
                "association": t2 - t1,
                "total": t2 - t0,
            },
        )
