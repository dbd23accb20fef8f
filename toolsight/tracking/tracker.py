"""Tracking mode: refine each instrument from its previous pose instead of detecting it again.

Two methods (`TrackingConfig.method`):

* "sparse" (default; after ICG / M3T, Stoiber et al.): no rendering in the loop. Each
  instrument's sparse viewpoint model (`toolsight.tracking.sparse_model`, built once per mesh and
  cached) gives per camera the contour and surface points of the viewpoint nearest to the
  predicted pose; `toolsight.tracking.sparse_tracking.track_sparse` refines the constant-velocity
  prediction with correspondence lines (colour posteriors from per-track, per-camera
  histograms learnt on the lines of accepted poses) and depth points, all cameras in one
  Gauss-Newton system; line samples hidden by another track (its predicted points) or by
  anything the depth shows in front are left out. A result that fails `SparseAcceptance` is
  retried once from a coarse translation search (`coarse_translation`); then the fallback runs
  as below. Starting a track learns the colour models on the lines of the start pose (and
  the given masks).
* "render": the steps below.

Per frame set and track (one instrument instance with a previous pose `T_world_from_obj`):

1. Predict the pose: the previous one, or constant velocity (the last frame-to-frame motion in
   the object frame, scaled by `TrackingConfig.velocity_gain`).
2. Render the predicted silhouette in every view (all tracks and views in one `render_many`
   pass) and segment the object from the image in a band around it: a per-track, per-camera
   colour model (RGB histograms of the object and of its surroundings, learnt at the previous
   accepted pose and blended over time) classifies the pixels within `search_mm` (projected)
   of the predicted silhouette; with depth, pixels whose depth lies outside the predicted
   object's depth range +- `depth_tol_mm` are background. Small blobs are dropped. No ground
   truth is used: the masks come from the image alone.
3. Refine the pose with the occlusion-aware multi-view contour refinement
   (`toolsight.pose.contour.refine_contour`) against those masks, starting at the prediction;
   with `second_pass`, segment again around the refined silhouette (a narrower band) and refine
   once more. With `reuse_renders` (default) the refinement's own last render serves the
   second segmentation, the second refinement's first round (when made at its start pose)
   and the colour models, instead of rendering the silhouette again; with
   `reuse_prediction_render` too, the prediction's render (drawn with normals in the
   refinement's crop windows) is the first refinement's first round.
4. Judge the result (`TrackAcceptance`: mask coverage, matched contour fraction, residual,
   views, and the jump from the prediction). Accepted: the track's pose and colour models are
   updated (`TrackPath.TRACKED`). Otherwise the instrument is lost and the `fallback` (the
   caller's full estimation: detection or labelled masks + `PosePipeline`) runs for all lost
   instruments of the frame together (`TrackPath.FULL`); when it gives no acceptable pose the
   update is `TrackPath.LOST` (no pose reported; the track keeps its last pose and is tried
   again, through the fallback, on the next frame).

`Tracker.start` begins a track from a pose (e.g. the first frame's full estimation) and, when
given, the masks of that frame (which make the first colour models cleaner).

Limits: silhouettes are rendered with the ideal pinhole camera and compared with the image as
it is, so strongly distorted cameras should be undistorted first (`Camera.undistort_image`);
instruments that were never started are not picked up (run the full pipeline for them); the
colour model cannot tell an instrument from an unregistered one of the same colours lying
against it (the contour refinement's occlusion filter and the acceptance test limit the harm).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from toolsight.config_checks import (
    check_at_least,
    check_choice,
    check_fraction,
    check_positive,
    check_range,
)
from toolsight.data.frameset import FrameSet, View
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, make_T, rotation_exp, rotation_log, transform_points
from toolsight.instruments.instrument import Instrument
from toolsight.pose.contour import (
    ContourRefineConfig,
    ContourRefineResult,
    ContourRender,
    refine_contour,
)
from toolsight.pose.types import PoseStatus, PoseView
from toolsight.presets import TRACKING_CONTOUR, TRACKING_FIRST_PASS_CONTOUR
from toolsight.render.base import Renderer, RenderItem, RenderOutput
from toolsight.tracking.sparse_model import SparseModel, SparseModelConfig, SparseModelStore
from toolsight.tracking.sparse_tracking import (
    FrameStack,
    LineSamples,
    SparseTrackConfig,
    SparseTrackResult,
    TrackInputs,
    coarse_translation,
    frameset_stack,
    histograms,
    learn_histograms,
    occluder_maps,
    track_sparse_many,
)
from toolsight.tracking.step import (
    Fallback,
    FullEstimate,
    TrackPath,
    TrackUpdate,
    full_path_objs,
    refusal,
    restarts_track,
    serve_from_full,
    start_update,
)

__all__ = [
    "TRACKING_METHODS",
    "SparseAcceptance",
    "TrackAcceptance",
    "TrackState",
    "Tracker",
    "TrackingConfig",
    "TrackingError",
]


class TrackingError(ValueError):
    """Bad input to the tracker (the message names the argument)."""


@dataclass(frozen=True)
class TrackAcceptance:
    """When a tracked pose is kept (all must hold), else the instrument counts as lost.

    Attributes:
        min_coverage: mean fraction of the segmented masks within 1 px of the render.
        min_matched_fraction: matched over considered observed contour points.
        max_residual_px: median (over views) of the median contour residual, pixels.
        min_views: views with a usable segmented mask.
        max_jump_mm, max_jump_deg: largest move of the refined pose away from the prediction
            (object centre, mm; rotation, degrees): a refinement that runs off is not trusted.
    """

    min_coverage: float = 0.85
    min_matched_fraction: float = 0.6
    max_residual_px: float = 1.5
    min_views: int = 1
    max_jump_mm: float = 40.0
    max_jump_deg: float = 25.0

    def __post_init__(self) -> None:
        err = TrackingError
        check_fraction(self, "min_coverage", "min_matched_fraction", error=err)
        check_positive(self, "max_residual_px", "max_jump_mm", "max_jump_deg", error=err)
        check_at_least(self, 1, "min_views", error=err)


@dataclass(frozen=True)
class SparseAcceptance:
    """When a sparse-model tracked pose is kept (all must hold), else the instrument is lost.

    Attributes:
        min_region_score: `SparseTrackResult.region_score` (0.5 = chance, 1 = perfect).
        min_line_fraction: usable correspondence lines over projected contour points.
        min_lines: usable lines over all cameras.
        min_depth_agree: with at least `min_depth_points` measured depth points, the fraction
            that agrees with the model ...
        max_see_through: ... and at most this fraction lies behind it.
        min_depth_points: below this many measured depth points the depth figures are not
            judged (metal without depth).
        min_view_score: a camera whose region score is below this is inconsistent ...
        max_bad_views: ... and at most this many such cameras are accepted.
        max_jump_mm, max_jump_deg: largest move away from the prediction.
    """

    min_region_score: float = 0.72
    min_line_fraction: float = 0.3
    min_lines: int = 40
    min_depth_agree: float = 0.6
    max_see_through: float = 0.15
    min_depth_points: int = 30
    min_view_score: float = 0.6
    max_bad_views: int = 1
    max_jump_mm: float = 40.0
    max_jump_deg: float = 25.0

    def __post_init__(self) -> None:
        err = TrackingError
        fractions = (
            "min_region_score",
            "min_line_fraction",
            "min_depth_agree",
            "max_see_through",
            "min_view_score",
        )
        check_fraction(self, *fractions, error=err)
        check_positive(self, "max_jump_mm", "max_jump_deg", error=err)
        check_at_least(self, 0, "min_lines", "min_depth_points", "max_bad_views", error=err)


#: "sparse": sparse viewpoint models, no rendering in the loop (default); "render": the
#: colour segmentation + rendered contour refinement.
TRACKING_METHODS = ("sparse", "render")


@dataclass(frozen=True)
class TrackingConfig:
    """Tracking-mode settings (frozen; defaults tuned on tuning seeds < 100 only).

    Attributes:
        method: one of `TRACKING_METHODS`; the settings below up to `acceptance` are the
            "render" method's (colour models: `color_bins`, `model_update` serve both).
        sparse: the "sparse" method's tracking step; sparse_model: how its models are built;
        sparse_acceptance: when its tracked pose is kept.
        velocity_gain: constant-velocity prediction, as a fraction of the last frame-to-frame
            motion (object frame); 0 = start from the previous pose.
        search_mm: the segmentation looks this far (projected at the object's distance) beyond
            the predicted silhouette: the largest expected error of the prediction, mm ...
        search_min_px, search_max_px: ... clipped to this range, pixels.
        second_pass: segment again around the refined pose and refine once more ...
        second_search_px: ... within this band, pixels.
        color_bins: histogram bins per RGB channel (a power of 2 <= 64).
        bg_ring_px: (inner, outer) ring around the accepted silhouette whose pixels teach the
            background model, pixels.
        model_update: weight of the current frame in the blended colour models (0 = keep the
            first frame's, 1 = only the current frame's).
        fg_threshold: a pixel is object when P(object | colour) exceeds this.
        use_depth: use depth where the frame set has it (segmentation gate only).
        depth_tol_mm: the depth gate's tolerance around the predicted depth range, mm.
        min_blob_px: segmented blobs smaller than this are dropped ...
        min_blob_frac: ... and so are those smaller than this fraction of the largest.
        min_mask_px: a view whose segmented mask has fewer pixels is not used.
        crop_align_px: render crop sizes are rounded up to a multiple of this.
        reuse_renders: reuse the contour refinement's own renders instead of rendering again:
            the first pass's last render serves the second pass's segmentation and its first
            round (when it was made at the first pass's final pose), the second pass's last
            render the colour models (views the first pass did not use are rendered anew).
        reuse_prediction_render: with `reuse_renders`, render the prediction with normals in
            the first refinement's crop windows and use it as that refinement's first round.
        contour: the contour refinement's settings (the second pass's with `second_pass`;
            default `toolsight.presets.TRACKING_CONTOUR`).
        first_contour: the first pass's settings when `second_pass` is on (default
            `toolsight.presets.TRACKING_FIRST_PASS_CONTOUR`).
        acceptance: when a tracked pose is kept.
    """

    method: str = "sparse"
    sparse: SparseTrackConfig = field(default_factory=SparseTrackConfig)
    sparse_model: SparseModelConfig = field(default_factory=SparseModelConfig)
    sparse_acceptance: SparseAcceptance = field(default_factory=SparseAcceptance)
    velocity_gain: float = 0.5
    search_mm: float = 25.0
    search_min_px: int = 6
    search_max_px: int = 48
    second_pass: bool = True
    second_search_px: int = 4
    color_bins: int = 16
    bg_ring_px: tuple[int, int] = (2, 24)
    model_update: float = 0.3
    fg_threshold: float = 0.5
    use_depth: bool = True
    depth_tol_mm: float = 30.0
    min_blob_px: int = 6
    min_blob_frac: float = 0.03
    min_mask_px: int = 20
    crop_align_px: int = 16
    reuse_renders: bool = True
    reuse_prediction_render: bool = True
    contour: ContourRefineConfig = TRACKING_CONTOUR
    first_contour: ContourRefineConfig = TRACKING_FIRST_PASS_CONTOUR
    acceptance: TrackAcceptance = field(default_factory=TrackAcceptance)

    def __post_init__(self) -> None:
        err = TrackingError
        check_choice(self, "method", TRACKING_METHODS, error=err)
        check_range(self, "velocity_gain", lo=0, hi=1.5, error=err)
        check_positive(self, "search_mm", error=err)
        if not 1 <= self.search_min_px <= self.search_max_px:
            raise TrackingError(
                "search_min_px / search_max_px must satisfy 1 <= min <= max, got "
                f"{self.search_min_px}, {self.search_max_px}"
            )
        check_at_least(self, 1, "second_search_px", error=err)
        b = self.color_bins
        if b < 2 or b > 64 or b & (b - 1):
            raise TrackingError(f"color_bins must be a power of 2 in [2, 64], got {b}")
        lo, hi = self.bg_ring_px
        if not 0 <= lo < hi:
            raise TrackingError(
                f"bg_ring_px must be (inner, outer) with 0 <= inner < outer, got {(lo, hi)}"
            )
        check_fraction(self, "model_update", "fg_threshold", "min_blob_frac", error=err)
        check_positive(self, "depth_tol_mm", error=err)
        check_at_least(self, 1, "min_blob_px", "min_mask_px", "crop_align_px", error=err)


@dataclass
class _ColourModel:
    """(B,) normalised RGB histograms of the object and its surroundings in one camera."""

    fg: np.ndarray
    bg: np.ndarray


@dataclass(frozen=True)
class TrackState:
    """One track's state as `Tracker.export_tracks` gives it and `restore_tracks` takes it
    (e.g. to keep tracks between stateless service calls).

    Attributes:
        track_id, obj_id: the track and its instrument.
        T_world_from_obj: (4, 4) float64 mm, the last accepted pose.
        T_before: (4, 4) float64 mm, the accepted pose before it (for the velocity); None
            after a start.
        models: cam_id -> (fg, bg): (color_bins**3,) float64 normalised RGB histograms of
            the object and of its surroundings.
    """

    track_id: str
    obj_id: int
    T_world_from_obj: np.ndarray
    T_before: np.ndarray | None
    models: dict[int, tuple[np.ndarray, np.ndarray]]


@dataclass
class _Track:
    track_id: str
    obj_id: int
    T: np.ndarray  # (4, 4) last accepted pose, mm
    T_before: np.ndarray | None  # the accepted pose of the frame before, for the velocity
    models: dict[int, _ColourModel] = field(default_factory=dict)
    coarse_first: bool = False  # "sparse": the last step came from a coarse search: start there


@dataclass
class _Render:
    """A crop render of one track in one view: (h, w) bool mask, float32 depth mm, origin;
    `crop`: the renderer's output with normals and its crop origin (`ContourRender.rendered`
    entry) when rendered for the contour refinement, else None."""

    mask: np.ndarray
    depth: np.ndarray
    left: int
    top: int
    crop: tuple[RenderOutput, int, int] | None = None


class Tracker:
    """Frame-to-frame tracking of registered instruments (see the module docstring).

    Holds one renderer (one GL context: one tracker per thread) with every instrument's render
    mesh uploaded once (the same keys as `PosePipeline`, so both can share a renderer).
    """

    def __init__(
        self,
        instruments: Sequence[Instrument],
        renderer: Renderer,
        config: TrackingConfig | None = None,
        fallback: Fallback | None = None,
        models: SparseModelStore | None = None,
    ) -> None:
        """Args:
        instruments: the registered instruments (unique obj_ids).
        renderer: offscreen renderer (`render_many` draws all crops in one pass; the
            "sparse" method renders only to build its models and never while tracking).
        config: settings; default `TrackingConfig()`.
        fallback: full estimation for lost instruments; None = lost instruments stay lost.
        models: sparse viewpoint models (shared between trackers, e.g. a service's requests;
            its `config` must equal `config.sparse_model`); default: a store of this tracker's
            own, built on first use.
        """
        self.config = config or TrackingConfig()
        if models is not None and models.config != self.config.sparse_model:
            raise TrackingError("models: its config differs from config.sparse_model")
        self.models = models or SparseModelStore(config=self.config.sparse_model)
        self.renderer = renderer
        self.fallback = fallback
        self.instruments = {ins.obj_id: ins for ins in instruments}
        if len(self.instruments) != len(instruments):
            raise TrackingError("instruments: obj_ids must be unique")
        for ins in instruments:
            key = ins.render_key
            if not renderer.has_mesh(key):
                renderer.add_mesh(key, ins.render_mesh)
        self._tracks: dict[str, _Track] = {}

    # --- track management ---

    @property
    def track_ids(self) -> list[str]:
        return list(self._tracks)

    def pose_of(self, track_id: str) -> np.ndarray:
        """(4, 4) last accepted pose of a track, mm."""
        return self._track(track_id).T.copy()

    def _track(self, track_id: str) -> _Track:
        tr = self._tracks.get(track_id)
        if tr is None:
            raise TrackingError(f"track_id {track_id!r} is not tracked (known: {self.track_ids})")
        return tr

    def start(
        self,
        frameset: FrameSet,
        obj_id: int,
        T_world_from_obj: np.ndarray,
        track_id: str | None = None,
        masks: Mapping[int, np.ndarray] | None = None,
    ) -> str:
        """Begin (or restart) a track at a known pose in `frameset`, learning its colour models.

        Args:
            frameset: the frame set the pose belongs to.
            obj_id: a registered instrument.
            T_world_from_obj: (4, 4) finite pose, mm.
            track_id: the track's id (default: `str(obj_id)`); an existing track is replaced.
            masks: cam_id -> (H, W) bool modal masks of the instrument in this frame set
                (optional; without them the rendered silhouette teaches the object model).

        Returns:
            the track id.
        """
        if obj_id not in self.instruments:
            raise TrackingError(
                f"obj_id {obj_id} is not a registered instrument "
                f"(known: {sorted(self.instruments)})"
            )
        T = np.asarray(T_world_from_obj, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise TrackingError(f"T_world_from_obj must be a finite (4, 4) array, got {T.shape}")
        _check_frameset(frameset)
        tid = str(obj_id) if track_id is None else str(track_id)
        tr = _Track(tid, int(obj_id), T.copy(), None)
        own: dict[int, np.ndarray] = {}
        for v in frameset.views:
            m = None if masks is None else masks.get(v.cam_id)
            if m is not None:
                m = np.asarray(m, dtype=bool)
                if m.shape != (v.camera.height, v.camera.width):
                    raise TrackingError(
                        f"masks[{v.cam_id}] must have shape "
                        f"{(v.camera.height, v.camera.width)}, got {m.shape}"
                    )
                own[v.cam_id] = m
        if self.config.method == "sparse":
            self._learn_sparse(tr, self._stack(frameset), T, own, first=True)
        else:
            renders = self._render([(tr, T)], frameset)[0]
            self._learn(tr, frameset, renders, own, first=True)
        self._tracks[tid] = tr
        return tid

    def start_from(
        self, frameset: FrameSet, estimates: Mapping[int, FullEstimate]
    ) -> list[TrackUpdate]:
        """Start a track (id `str(obj_id)`) from each full estimate of `frameset` (obj_id ->
        estimate) whose pose `restarts_track`; one update per estimate, by obj_id
        (`toolsight.tracking.step.start_update`: FULL, or LOST for a rejected / non-finite
        pose)."""
        updates = []
        for obj_id, fe in sorted(estimates.items()):
            if restarts_track(fe.pose):
                self.start(frameset, obj_id, fe.pose.T_world_from_obj, masks=fe.masks)
            updates.append(start_update(obj_id, fe.pose))
        return updates

    def stop(self, track_id: str) -> None:
        """Forget a track."""
        self._track(track_id)
        del self._tracks[track_id]

    # --- one frame ---

    def update(self, frameset: FrameSet) -> list[TrackUpdate]:
        """Track every started track into `frameset` (one update per track, start order).

        Tracks whose refinement is not accepted go to the fallback together (one call); the
        update says which path ran (`TrackUpdate.path`) and how confident it is.
        """
        if not self._tracks:
            raise TrackingError("no track started: call Tracker.start first")
        _check_frameset(frameset)
        if self.config.method == "sparse":
            return self._update_sparse(frameset)
        t0 = time.perf_counter()
        tracks = list(self._tracks.values())
        preds = [self._predict(tr) for tr in tracks]
        cfg = self.config
        contour_crops = cfg.reuse_renders and cfg.reuse_prediction_render
        renders = self._render(list(zip(tracks, preds, strict=True)), frameset, contour_crops)
        t_render = time.perf_counter() - t0
        out: list[TrackUpdate] = []
        lost: list[int] = []
        for k, (tr, T_pred) in enumerate(zip(tracks, preds, strict=True)):
            t1 = time.perf_counter()
            others = [renders[j] for j in range(len(tracks)) if j != k]
            upd, seg, near = self._track_one(tr, T_pred, renders[k], others, frameset)
            upd.timings_s["predict_render"] = t_render / len(tracks)
            if upd.path == TrackPath.TRACKED:
                t2 = time.perf_counter()
                # the second pass's render (at its start, within tolerance of the final pose)
                # serves the colour models; else render the final pose
                final = near or self._render([(tr, upd.T_world_from_obj)], frameset)[0]
                tr.T_before, tr.T = tr.T, upd.T_world_from_obj.copy()
                self._learn(tr, frameset, final, seg, first=False)
                upd.timings_s["update"] = time.perf_counter() - t2
            else:
                lost.append(k)
            upd.timings_s["total"] = t_render / len(tracks) + time.perf_counter() - t1
            out.append(upd)
        if lost:
            self._run_fallback(frameset, [out[k] for k in lost], [tracks[k] for k in lost])
        return out

    # --- the "sparse" method: sparse viewpoint models, no rendering in the loop ---

    def model_of(self, obj_id: int) -> SparseModel:
        """The instrument's sparse viewpoint model (built with the renderer on first use)."""
        ins = self.instruments[obj_id]
        return self.models.get(self.renderer, ins.render_key, ins)

    def _stack(self, frameset: FrameSet) -> FrameStack:
        return frameset_stack(frameset, self.config.use_depth)

    def _inputs(self, tr: _Track, fs: FrameStack, occluder_z: np.ndarray | None) -> TrackInputs:
        """The track's colour posteriors per camera of `fs` (0.5 without a model)."""
        nb = self.config.color_bins**3
        eps = 1e-5
        p = np.full((len(fs.cam_ids), nb), 0.5)
        has = np.zeros(len(fs.cam_ids), bool)
        for k, cam_id in enumerate(fs.cam_ids):
            m = tr.models.get(cam_id)
            if m is not None:
                p[k] = (m.fg + eps) / (m.fg + m.bg + 2 * eps)
                has[k] = True
        return TrackInputs(p, has, occluder_z, self.config.sparse.occluder_cell_px)

    def _learn_sparse(
        self,
        tr: _Track,
        fs: FrameStack,
        T: np.ndarray,
        masks: Mapping[int, np.ndarray],
        first: bool,
        samples: LineSamples | None = None,
    ) -> None:
        """Update the track's colour models from the correspondence lines at pose `T` (or
        from `samples`: those of the tracking step's last round)."""
        cfg = self.config
        if samples is not None:
            hf, hb, ok = histograms(samples, len(fs.cam_ids), cfg.color_bins)
        else:
            tin = self._inputs(tr, fs, None)
            ms = [masks.get(c) for c in fs.cam_ids]
            hf, hb, ok = learn_histograms(
                self.model_of(tr.obj_id), fs, tin, T, cfg.color_bins, cfg.sparse, ms
            )
        u = cfg.model_update
        for k, cam_id in enumerate(fs.cam_ids):
            if not ok[k]:
                continue
            old = tr.models.get(cam_id)
            if old is None or first:
                tr.models[cam_id] = _ColourModel(hf[k], hb[k])
            else:
                tr.models[cam_id] = _ColourModel(
                    (1 - u) * old.fg + u * hf[k], (1 - u) * old.bg + u * hb[k]
                )

    def _update_sparse(self, frameset: FrameSet) -> list[TrackUpdate]:
        cfg = self.config
        t0 = time.perf_counter()
        tracks = list(self._tracks.values())
        preds = [self._predict(tr) for tr in tracks]
        models = [self.model_of(tr.obj_id) for tr in tracks]
        fs = self._stack(frameset)
        # per track: the other tracks' nearest depth at their predicted poses
        occ = occluder_maps(models, fs, preds, cfg.sparse.occluder_cell_px)
        t_pred = (time.perf_counter() - t0) / len(tracks)
        sc = cfg.sparse
        tins = [self._inputs(tr, fs, occ[k]) for k, tr in enumerate(tracks)]
        # a track that the last frame found only by a coarse search starts from one
        coarse = [sc.coarse_always or tr.coarse_first for tr in tracks]
        starts = list(preds)
        for k in [i for i, c in enumerate(coarse) if c]:
            T_c = coarse_translation(
                models[k], fs, tins[k], preds[k], cfg.color_bins, sc.coarse_radius_px
            )
            coarse[k] = T_c is not None
            starts[k] = preds[k] if T_c is None else T_c
        # all tracks' correspondence lines and depth points in one vectorised pass
        results = track_sparse_many(models, fs, tins, starts, sc, cfg.color_bins)
        ups = [
            self._judge_sparse(tr, res, T_pred, frameset)
            for tr, res, T_pred in zip(tracks, results, preds, strict=True)
        ]
        if not sc.coarse_always:
            self._retry_sparse(tracks, models, fs, tins, preds, coarse, results, ups, frameset)
        t_refine = (time.perf_counter() - t0) / len(tracks) - t_pred
        lost: list[int] = []
        for k, (tr, upd, res) in enumerate(zip(tracks, ups, results, strict=True)):
            t2 = time.perf_counter()
            upd.timings_s = {"predict": t_pred, "refine": t_refine}
            if upd.path == TrackPath.TRACKED:
                tr.T_before, tr.T = tr.T, upd.T_world_from_obj.copy()
                self._learn_sparse(tr, fs, tr.T, {}, first=False, samples=res.samples)
                upd.timings_s["update"] = time.perf_counter() - t2
            else:
                lost.append(k)
            upd.timings_s["total"] = t_pred + t_refine + time.perf_counter() - t2
        if lost:
            self._run_fallback(frameset, [ups[k] for k in lost], [tracks[k] for k in lost])
        return ups

    def _retry_sparse(
        self,
        tracks: Sequence[_Track],
        models: Sequence[SparseModel],
        fs: FrameStack,
        tins: Sequence[TrackInputs],
        preds: Sequence[np.ndarray],
        coarse: Sequence[bool],
        results: list[SparseTrackResult],
        ups: list[TrackUpdate],
        frameset: FrameSet,
    ) -> None:
        """Step once more the tracks whose step was not accepted, all in one pass, from the
        other start: beyond the correspondence lines' reach, the coarse search's
        (`coarse_translation`); after a coarse start (`coarse[k]`), the prediction. An
        accepted retry replaces the track's result and update in place; each track's
        `coarse_first` follows where its accepted step started."""
        cfg, sc = self.config, self.config.sparse
        retry, starts = [], []
        for k, upd in enumerate(ups):
            if upd.path == TrackPath.TRACKED:
                tracks[k].coarse_first = coarse[k]
                continue
            tracks[k].coarse_first = False
            T_c = (
                preds[k]
                if coarse[k]
                else coarse_translation(
                    models[k], fs, tins[k], preds[k], cfg.color_bins, sc.coarse_radius_px
                )
            )
            if T_c is not None:
                retry.append(k)
                starts.append(T_c)
        if not retry:
            return
        again = track_sparse_many(
            [models[k] for k in retry], fs, [tins[k] for k in retry], starts, sc, cfg.color_bins
        )
        for k, res2 in zip(retry, again, strict=True):
            upd2 = self._judge_sparse(tracks[k], res2, preds[k], frameset)
            if upd2.path == TrackPath.TRACKED:
                ups[k], results[k] = upd2, res2
                tracks[k].coarse_first = not coarse[k]
            else:
                search = "the prediction" if coarse[k] else "a coarse search"
                ups[k].message += f"; after {search}: {upd2.message}"

    def _judge_sparse(
        self, tr: _Track, res: SparseTrackResult, T_pred: np.ndarray, frameset: FrameSet
    ) -> TrackUpdate:
        acc = self.config.sparse_acceptance
        ins = self.instruments[tr.obj_id]
        T = res.T_world_from_obj
        jump_mm, jump_deg = _jump(ins, T, T_pred)
        why = []
        if res.n_lines < acc.min_lines or res.line_fraction < acc.min_line_fraction:
            why.append(
                f"{res.n_lines} usable contour lines ({res.line_fraction:.2f} of projected; "
                f"min {acc.min_lines}, {acc.min_line_fraction})"
            )
        if res.region_score < acc.min_region_score:
            why.append(f"region score {res.region_score:.2f} < {acc.min_region_score}")
        bad = [c for c, sc in res.per_view_score.items() if not sc >= acc.min_view_score]
        if len(bad) > acc.max_bad_views:
            why.append(f"region score < {acc.min_view_score} in cameras {sorted(bad)}")
        if res.n_depth >= acc.min_depth_points:
            if res.depth_agree < acc.min_depth_agree:
                why.append(f"depth agreement {res.depth_agree:.2f} < {acc.min_depth_agree}")
            if res.see_through > acc.max_see_through:
                why.append(f"see-through depth {res.see_through:.2f} > {acc.max_see_through}")
        if not np.all(np.isfinite(T)):
            why.append("non-finite pose")
        elif jump_mm > acc.max_jump_mm or jump_deg > acc.max_jump_deg:
            why.append(f"jump {jump_mm:.1f} mm / {jump_deg:.1f} deg from the prediction")
        ok = not why
        # region score 0.5 (chance) -> 0, 0.9 (the best of a real contour) -> 1
        conf = float(np.clip((res.region_score - 0.5) / 0.4, 0.0, 1.0))
        if res.n_depth >= acc.min_depth_points and np.isfinite(res.depth_agree):
            conf *= res.depth_agree
        return TrackUpdate(
            track_id=tr.track_id,
            obj_id=tr.obj_id,
            path=TrackPath.TRACKED if ok else TrackPath.LOST,
            T_world_from_obj=T.copy() if ok else np.full((4, 4), np.nan),
            T_cam_from_obj=(
                {v.cam_id: v.camera.T_cam_from_world @ T for v in frameset.views} if ok else {}
            ),
            confidence=conf if ok else 0.0,
            status=PoseStatus.OK if ok else PoseStatus.REJECTED,
            message="; ".join(why),
            coverage=float(res.region_score),
            matched_fraction=float(res.line_fraction),
            residual_px=float(res.residual_px),
            n_views=res.n_views,
        )

    def _run_fallback(
        self, frameset: FrameSet, updates: Sequence[TrackUpdate], tracks: Sequence[_Track]
    ) -> None:
        """The fallback for the lost tracks' instruments (one call); each accepted pose
        restarts its track and serves the update (`toolsight.tracking.step`)."""
        if self.fallback is None:
            for u in updates:
                u.message += "; no fallback"
            return
        t0 = time.perf_counter()
        found = self.fallback(frameset, full_path_objs(updates))
        dt = time.perf_counter() - t0
        for u, tr in zip(updates, tracks, strict=True):
            u.timings_s["fallback"] = dt / len(updates)
            u.timings_s["total"] = u.timings_s.get("total", 0.0) + dt / len(updates)
            fe = found.get(tr.obj_id)
            why = refusal(fe)
            if fe is None or why:
                u.message += f"; fallback: {why}"
                continue
            T = np.asarray(fe.pose.T_world_from_obj, dtype=np.float64)
            self.start(frameset, tr.obj_id, T, tr.track_id, fe.masks)
            T_cam = {v.cam_id: v.camera.T_cam_from_world @ T for v in frameset.views}
            serve_from_full(u, fe.pose, T_cam)

    def _predict(self, tr: _Track) -> np.ndarray:
        """Constant-velocity prediction (object-frame motion of the last frame, scaled)."""
        g = self.config.velocity_gain
        if tr.T_before is None or g == 0:
            return tr.T.copy()
        D = inverse(tr.T_before) @ tr.T
        Dg = make_T(rotation_exp(g * rotation_log(D[:3, :3])), g * D[:3, 3])
        return tr.T @ Dg

    def _track_one(
        self,
        tr: _Track,
        T_pred: np.ndarray,
        renders: Mapping[int, _Render],
        others: Sequence[Mapping[int, _Render]],
        frameset: FrameSet,
    ) -> tuple[TrackUpdate, dict[int, np.ndarray], dict[int, _Render] | None]:
        """(update, segmented masks, render near the final pose or None) of one track."""
        cfg = self.config
        ins = self.instruments[tr.obj_id]
        t0 = time.perf_counter()
        seg = self._segment(tr, frameset, renders, None, others)
        t_seg = time.perf_counter() - t0
        nan4 = np.full((4, 4), np.nan)
        lost = TrackUpdate(
            tr.track_id, tr.obj_id, TrackPath.LOST, nan4, {}, 0.0, PoseStatus.REJECTED
        )
        views = self._pose_views(frameset, seg)
        if len(views) < cfg.acceptance.min_views:
            lost.message = f"segmented in {len(views)} view(s) (min {cfg.acceptance.min_views})"
            lost.timings_s = {"segment": t_seg}
            return lost, seg, None
        t1 = time.perf_counter()
        key = ins.render_key
        first = cfg.first_contour if cfg.second_pass else cfg.contour
        pred_render = None
        if cfg.reuse_renders and cfg.reuse_prediction_render:
            crops = [renders.get(pv.cam_id) for pv in views]
            pred_render = ContourRender(
                T_pred,
                tuple(pv.cam_id for pv in views),
                [None if c is None else c.crop for c in crops],
                first.crop_margin_px,
                first.crop_align_px,
            )
        ref = refine_contour(
            self.renderer, key, ins.info, views, T_pred, first, initial_render=pred_render
        )
        t_ref = time.perf_counter() - t1
        r2: dict[int, _Render] | None = None
        if cfg.second_pass:
            t2 = time.perf_counter()
            if cfg.reuse_renders and ref.final_render is not None:
                r2 = self._from_contour_render(tr, ref.T_world_from_obj, ref.final_render, frameset)
            else:
                r2 = self._render([(tr, ref.T_world_from_obj)], frameset)[0]
            seg = self._segment(tr, frameset, r2, cfg.second_search_px, others)
            views2 = self._pose_views(frameset, seg)
            t_seg += time.perf_counter() - t2
            if len(views2) >= cfg.acceptance.min_views:
                t3 = time.perf_counter()
                ref = refine_contour(
                    self.renderer,
                    key,
                    ins.info,
                    views2,
                    ref.T_world_from_obj,
                    cfg.contour,
                    initial_render=ref.final_render if cfg.reuse_renders else None,
                )
                views = views2
                t_ref += time.perf_counter() - t3
                if cfg.reuse_renders and ref.final_render is not None:
                    r2 = self._from_contour_render(
                        tr, ref.T_world_from_obj, ref.final_render, frameset
                    )
        upd = self._judge(tr, ins, ref, T_pred, len(views), frameset)
        upd.timings_s = {"segment": t_seg, "refine": t_ref}
        return upd, seg, r2

    def _judge(
        self,
        tr: _Track,
        ins: Instrument,
        ref: ContourRefineResult,
        T_pred: np.ndarray,
        n_views: int,
        frameset: FrameSet,
    ) -> TrackUpdate:
        acc = self.config.acceptance
        cov, matched, res = ref.mean_mask_coverage, ref.matched_fraction, ref.median_residual_px
        T = ref.T_world_from_obj
        jump_mm, jump_deg = _jump(ins, T, T_pred)
        why = []
        if cov < acc.min_coverage:
            why.append(f"coverage {cov:.2f} < {acc.min_coverage}")
        if matched < acc.min_matched_fraction:
            why.append(f"matched {matched:.2f} < {acc.min_matched_fraction}")
        if not (np.isfinite(res) and res <= acc.max_residual_px):
            why.append(f"residual {res:.2f} px > {acc.max_residual_px}")
        if jump_mm > acc.max_jump_mm or jump_deg > acc.max_jump_deg:
            why.append(f"jump {jump_mm:.1f} mm / {jump_deg:.1f} deg from the prediction")
        ok = not why
        return TrackUpdate(
            track_id=tr.track_id,
            obj_id=tr.obj_id,
            path=TrackPath.TRACKED if ok else TrackPath.LOST,
            T_world_from_obj=T.copy() if ok else np.full((4, 4), np.nan),
            T_cam_from_obj=(
                {v.cam_id: v.camera.T_cam_from_world @ T for v in frameset.views} if ok else {}
            ),
            confidence=float(cov * matched) if ok else 0.0,
            status=PoseStatus.OK if ok else PoseStatus.REJECTED,
            message="; ".join(why),
            coverage=float(cov),
            matched_fraction=float(matched),
            residual_px=float(res),
            n_views=n_views,
        )

    def _pose_views(self, frameset: FrameSet, seg: Mapping[int, np.ndarray]) -> list[PoseView]:
        cfg = self.config
        out = []
        for v in frameset.views:
            m = seg.get(v.cam_id)
            if m is None or int(np.count_nonzero(m)) < cfg.min_mask_px:
                continue
            out.append(PoseView(v.cam_id, v.camera, m, v.rgb, v.depth if cfg.use_depth else None))
        return out

    # --- rendering and segmentation ---

    def _render(
        self,
        poses: Sequence[tuple[_Track, np.ndarray]],
        frameset: FrameSet,
        contour_crops: bool = False,
    ) -> list[dict[int, _Render]]:
        """Per (track, pose): cam_id -> crop render of the silhouette (one `render_many`).

        Rendered in a tight window around the projected bounding box, returned padded to the
        window the segmentation and the colour models need (band + ring): the renderer only
        draws and reads back the object's own pixels. With `contour_crops` the tight window
        is the first contour refinement's crop window (its `crop_margin_px`) and normals are
        rendered too, so the render can serve as that refinement's first round
        (`_Render.crop`)."""
        cfg = self.config
        tight_margin = cfg.first_contour.crop_margin_px if contour_crops else 2
        # (pose index, cam_id, padded window (l, t, r, b), tight window, T_cam_from_obj, key)
        jobs: list[
            tuple[int, int, tuple[int, int, int, int], tuple[int, int, int, int], np.ndarray, str]
        ] = []
        ideal: dict[int, Camera] = {}
        for k, (tr, T) in enumerate(poses):
            ins = self.instruments[tr.obj_id]
            corners = _bbox_corners(ins)
            for v in frameset.views:
                cam = v.camera
                T_co = cam.T_cam_from_world @ T
                C = transform_points(T_co, corners)
                if np.any(C[:, 2] <= 1e-3):
                    continue
                K = cam.K
                uv = (C / C[:, 2:3]) @ K.T
                f_over_z = float(K[0, 0]) / float(np.min(C[:, 2]))
                band = np.clip(
                    np.ceil(cfg.search_mm * f_over_z), cfg.search_min_px, cfg.search_max_px
                )
                lo = np.floor(uv[:, :2].min(axis=0)).astype(int)
                hi = np.ceil(uv[:, :2].max(axis=0)).astype(int) + 1
                wins = []
                for m in (int(band) + cfg.bg_ring_px[1] + 2, tight_margin):
                    wins.append(
                        (
                            max(int(lo[0]) - m, 0),
                            max(int(lo[1]) - m, 0),
                            min(int(hi[0]) + m, cam.width),
                            min(int(hi[1]) + m, cam.height),
                        )
                    )
                pad, tight = wins
                if tight[2] - tight[0] < 3 or tight[3] - tight[1] < 3:
                    continue
                # the ideal camera: the contour refinement works on ideal pixels too
                ideal.setdefault(v.cam_id, Camera(K, cam.width, cam.height, cam.T_cam_from_world))
                jobs.append((k, v.cam_id, pad, tight, T_co, ins.render_key))
        out: list[dict[int, _Render]] = [{} for _ in poses]
        if not jobs:
            return out
        a = cfg.crop_align_px
        W = -(-max(j[3][2] - j[3][0] for j in jobs) // a) * a
        H = -(-max(j[3][3] - j[3][1] for j in jobs) // a) * a
        cams = [ideal[j[1]].crop(j[3][0], j[3][1], W, H) for j in jobs]
        items = [[RenderItem(j[5], j[4], 1)] for j in jobs]
        rs = list(self.renderer.render_many(items, cams, rgb=False, normals=contour_crops))
        for j, r in zip(jobs, rs, strict=True):
            (pl, pt, pr, pb), (tl, tt, tr_, tb) = j[2], j[3]
            mask = np.zeros((pb - pt, pr - pl), bool)
            depth = np.zeros((pb - pt, pr - pl), np.float32)
            mask[tt - pt : tb - pt, tl - pl : tr_ - pl] = np.asarray(r.mask, bool)[
                : tb - tt, : tr_ - tl
            ]
            depth[tt - pt : tb - pt, tl - pl : tr_ - pl] = np.asarray(r.depth)[
                : tb - tt, : tr_ - tl
            ]
            crop = (r, tl, tt) if contour_crops else None
            out[j[0]][j[1]] = _Render(mask, depth, pl, pt, crop)
        return out

    def _from_contour_render(
        self, tr: _Track, T: np.ndarray, cr: ContourRender, frameset: FrameSet
    ) -> dict[int, _Render]:
        """cam_id -> `_Render` of a contour refinement's crop renders (`cr`), padded with
        background to the window the second segmentation and the colour models need (the
        silhouette lies inside the crop, so the padding is exact); when the refinement left out
        views of the frame set, those are rendered at `T`."""
        cfg = self.config
        m = max(cfg.second_search_px, cfg.bg_ring_px[1]) + 2
        cams = {v.cam_id: v.camera for v in frameset.views}
        out: dict[int, _Render] = {}
        for cam_id, rd in zip(cr.cam_ids, cr.rendered, strict=True):
            cam = cams.get(cam_id)
            if rd is None or cam is None:
                continue
            o, left, top = rd
            mask = np.asarray(o.mask, bool)
            ys, xs = np.nonzero(mask)
            if ys.size == 0:
                continue
            l0, t0 = max(left + int(xs.min()) - m, 0), max(top + int(ys.min()) - m, 0)
            r0 = min(left + int(xs.max()) + 1 + m, cam.width)
            b0 = min(top + int(ys.max()) + 1 + m, cam.height)
            pm = np.zeros((b0 - t0, r0 - l0), bool)
            pd = np.zeros((b0 - t0, r0 - l0), np.float32)
            # the crop's part inside the padded window
            x0, y0 = max(left, l0), max(top, t0)
            x1, y1 = min(left + mask.shape[1], r0), min(top + mask.shape[0], b0)
            pm[y0 - t0 : y1 - t0, x0 - l0 : x1 - l0] = mask[
                y0 - top : y1 - top, x0 - left : x1 - left
            ]
            pd[y0 - t0 : y1 - t0, x0 - l0 : x1 - l0] = np.asarray(o.depth, np.float32)[
                y0 - top : y1 - top, x0 - left : x1 - left
            ]
            out[cam_id] = _Render(pm, pd, l0, t0)
        if any(v.cam_id not in cr.cam_ids for v in frameset.views):
            fresh = self._render([(tr, T)], frameset)[0]
            for cam_id, r in fresh.items():
                out.setdefault(cam_id, r)
        return out

    def _bins(self, rgb: np.ndarray) -> np.ndarray:
        s = 8 - int(np.log2(self.config.color_bins))
        q = (rgb >> s).astype(np.int32)
        b = self.config.color_bins
        return (q[..., 0] * b + q[..., 1]) * b + q[..., 2]

    def _learn(
        self,
        tr: _Track,
        frameset: FrameSet,
        renders: Mapping[int, _Render],
        masks: Mapping[int, np.ndarray],
        first: bool,
    ) -> None:
        """Update the track's colour models from the silhouettes at its accepted pose: object
        = rendered & observed mask (rendered alone without one), background = a ring around
        the silhouette plus rendered pixels the observed mask leaves out (occluders)."""
        cfg = self.config
        nb = cfg.color_bins**3
        lo, hi = cfg.bg_ring_px
        for v in frameset.views:
            r = renders.get(v.cam_id)
            if r is None:
                continue
            h, w = r.mask.shape
            crop = v.rgb[r.top : r.top + h, r.left : r.left + w]
            rm = r.mask[: crop.shape[0], : crop.shape[1]]
            if not rm.any():
                continue
            obs = masks.get(v.cam_id)
            if obs is not None:
                om = obs[r.top : r.top + h, r.left : r.left + w]
                fg_sel = rm & om
                occl = rm & ~om
            else:
                fg_sel, occl = rm, np.zeros_like(rm)
            d_out = _distance_outside(rm)
            ring = (d_out > lo) & (d_out <= hi)
            bins = self._bins(crop)
            if int(fg_sel.sum()) < 5:
                continue
            hf = np.bincount(bins[fg_sel], minlength=nb).astype(np.float64)
            hb = np.bincount(bins[ring | occl], minlength=nb).astype(np.float64)
            hf /= max(hf.sum(), 1.0)
            hb /= max(hb.sum(), 1.0)
            old = tr.models.get(v.cam_id)
            if old is None or first:
                tr.models[v.cam_id] = _ColourModel(hf, hb)
            else:
                u = cfg.model_update
                tr.models[v.cam_id] = _ColourModel(
                    (1 - u) * old.fg + u * hf, (1 - u) * old.bg + u * hb
                )

    def _segment(
        self,
        tr: _Track,
        frameset: FrameSet,
        renders: Mapping[int, _Render],
        search_px: int | None,
        others: Sequence[Mapping[int, _Render]] = (),
    ) -> dict[int, np.ndarray]:
        """cam_id -> (H, W) bool object mask segmented from the image near the silhouette in
        `renders` (`search_px` band, default from `search_mm`); pixels nearer to another
        track's predicted silhouette (`others`) than to this one's belong to that track."""
        cfg = self.config
        out: dict[int, np.ndarray] = {}
        eps = 1e-4
        for v in frameset.views:
            r = renders.get(v.cam_id)
            model = tr.models.get(v.cam_id)
            if r is None or model is None or not r.mask.any():
                continue
            h, w = r.mask.shape
            crop = v.rgb[r.top : r.top + h, r.left : r.left + w]
            rm = r.mask[: crop.shape[0], : crop.shape[1]]
            if search_px is None:
                z = r.depth[rm]
                f_over_z = float(v.camera.K[0, 0]) / max(float(z.min()), 1e-3)
                band = int(
                    np.clip(np.ceil(cfg.search_mm * f_over_z), cfg.search_min_px, cfg.search_max_px)
                )
            else:
                band = search_px
            d_out = _distance_outside(rm)
            region = d_out <= band
            # the pixel tests only within the band's bounding box (x0, y0: its crop origin)
            x0, y0, bw, bh = cv2.boundingRect(region.view(np.uint8))
            win = np.s_[y0 : y0 + bh, x0 : x0 + bw]
            bins = self._bins(crop[win])
            pf, pb = model.fg[bins], model.bg[bins]
            fg = region[win] & (
                (pf + eps) > cfg.fg_threshold / (1 - cfg.fg_threshold + 1e-12) * (pb + eps)
            )
            top, left = r.top + y0, r.left + x0
            if cfg.use_depth and v.depth is not None:
                d = v.depth[top : top + bh, left : left + bw]
                zr = r.depth[: crop.shape[0], : crop.shape[1]][rm]
                zmin, zmax = float(zr.min()) - cfg.depth_tol_mm, float(zr.max()) + cfg.depth_tol_mm
                fg &= (d <= 0) | ((d >= zmin) & (d <= zmax))
            fg &= ~_nearer_to_others(r, d_out, v.cam_id, others)[win]
            n, lab, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
            if n <= 1:
                continue
            areas = stats[1:, cv2.CC_STAT_AREA]
            keep = areas >= max(cfg.min_blob_px, cfg.min_blob_frac * float(areas.max()))
            fg = np.concatenate([[False], keep])[lab]
            full = np.zeros((v.camera.height, v.camera.width), bool)
            full[top : top + bh, left : left + bw] = fg
            out[v.cam_id] = full
        return out

    # --- state export / restore (e.g. to keep tracks between stateless service calls) ---

    def export_tracks(self) -> list[TrackState]:
        """The state of every track, in start order (copies): `restore_tracks` of it on a
        tracker with the same instruments and config continues exactly where this one is."""
        return [
            TrackState(
                tr.track_id,
                int(tr.obj_id),
                tr.T.copy(),
                None if tr.T_before is None else tr.T_before.copy(),
                {int(c): (m.fg.copy(), m.bg.copy()) for c, m in tr.models.items()},
            )
            for tr in self._tracks.values()
        ]

    def restore_tracks(self, tracks: Sequence[TrackState]) -> None:
        """Replace every track by those of `export_tracks` output (validated first: a bad
        entry raises `TrackingError` naming it and leaves the tracker unchanged)."""
        new: dict[str, _Track] = {}
        for i, st in enumerate(tracks):
            tr = self._checked_track(st, f"tracks[{i}]")
            if tr.track_id in new:
                raise TrackingError(f"tracks[{i}].track_id {tr.track_id!r} appears twice")
            new[tr.track_id] = tr
        self._tracks = new

    def _checked_track(self, st: TrackState, where: str) -> _Track:
        """The track of a `TrackState` (copies), or `TrackingError` naming what is wrong."""
        if not isinstance(st, TrackState):
            raise TrackingError(f"{where}: malformed track state (a {type(st).__name__})")
        if st.obj_id not in self.instruments:
            raise TrackingError(f"{where}.obj_id {st.obj_id} is not a registered instrument")
        poses: list[np.ndarray | None] = []
        for name, v in (("T_world_from_obj", st.T_world_from_obj), ("T_before", st.T_before)):
            T = None if v is None and name == "T_before" else np.array(v, dtype=np.float64)
            if T is not None and (T.shape != (4, 4) or not np.all(np.isfinite(T))):
                raise TrackingError(f"{where}.{name} must be a finite (4, 4) array")
            poses.append(T)
        nb = self.config.color_bins**3
        models: dict[int, _ColourModel] = {}
        for cam_id, (fg_in, bg_in) in st.models.items():
            fg, bg = np.array(fg_in, dtype=np.float64), np.array(bg_in, dtype=np.float64)
            if fg.shape != (nb,) or bg.shape != (nb,):
                raise TrackingError(
                    f"{where}.models[{cam_id}]: fg/bg must have shape ({nb},) "
                    f"(color_bins {self.config.color_bins}), got {fg.shape} / {bg.shape}"
                )
            models[int(cam_id)] = _ColourModel(fg, bg)
        T_last, T_prev = poses
        assert T_last is not None
        return _Track(str(st.track_id), int(st.obj_id), T_last, T_prev, models)


def _distance_outside(mask: np.ndarray) -> np.ndarray:
    """(h, w) float32 Euclidean distance (px) of every pixel to the nearest pixel of `mask`
    (0 inside): a dilation by any radius is one threshold of it."""
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)


def _nearer_to_others(
    r: _Render, d_own: np.ndarray, cam_id: int, others: Sequence[Mapping[int, _Render]]
) -> np.ndarray:
    """(h, w) bool: pixels of `r`'s crop at least 1 px nearer to another track's silhouette
    (in the same view) than to `r`'s own (`d_own`: `_distance_outside` of `r.mask`)."""
    h, w = d_own.shape
    other = np.zeros((h, w), bool)
    for o in others:
        ro = o.get(cam_id)
        if ro is None:
            continue
        oh, ow = ro.mask.shape
        x0, y0 = max(ro.left, r.left), max(ro.top, r.top)
        x1, y1 = min(ro.left + ow, r.left + w), min(ro.top + oh, r.top + h)
        if x1 <= x0 or y1 <= y0:
            continue
        other[y0 - r.top : y1 - r.top, x0 - r.left : x1 - r.left] |= ro.mask[
            y0 - ro.top : y1 - ro.top, x0 - ro.left : x1 - ro.left
        ]
    if not other.any():
        return other
    return _distance_outside(other) + 1.0 < d_own


def _jump(ins: Instrument, T: np.ndarray, T_pred: np.ndarray) -> tuple[float, float]:
    """(mm, degrees) move of the object's bounding-box centre and rotation from `T_pred`."""
    c = np.asarray(ins.info.min_xyz) + 0.5 * np.asarray(ins.info.size_xyz)
    jump_mm = float(
        np.linalg.norm(transform_points(T, c[None]) - transform_points(T_pred, c[None]))
    )
    R_rel = T_pred[:3, :3].T @ T[:3, :3]
    jump_deg = float(np.degrees(np.arccos(np.clip((np.trace(R_rel) - 1) / 2, -1, 1))))
    return jump_mm, jump_deg


def _bbox_corners(ins: Instrument) -> np.ndarray:
    lo = np.asarray(ins.info.min_xyz, dtype=np.float64)
    size = np.asarray(ins.info.size_xyz, dtype=np.float64)
    grid = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)
    return lo + grid * size


def _check_frameset(frameset: object) -> None:
    if not isinstance(frameset, FrameSet):
        raise TrackingError(f"frameset must be a FrameSet, got {type(frameset).__name__}")
    if not frameset.views:
        raise TrackingError("frameset has no views")
    for v in frameset.views:
        if not isinstance(v, View):
            raise TrackingError(f"frameset.views must hold View objects, got {type(v).__name__}")
