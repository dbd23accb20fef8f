"""Image verification of final poses: does the rendered model agree with what the cameras see?

The contour refinement judges a pose against the masklet it was refined to; a masklet on the
wrong object is explained just as well by a wrong instrument. Verification asks the images
instead, in every view of the frame set that should see the model (not only the views that
detected it), with the other posed instances as occluders:

- edges: the rendered silhouette boundary lies on image edges of the same orientation (Canny
  on the undistorted image), corrected for chance so that textured backgrounds (edges
  everywhere) do not pass;
- depth (where the view has depth): at the model's visible pixels the observed surface is
  at the rendered depth, or in front of it (an occluder) — never clearly behind it (the camera
  sees through where the model would be); pixels with something in front are left out of
  every figure (an unmodelled occluder such as a hand shows itself, not the model);
- masks: the rendered visible part against the instance's masklet (IoU), where it has one.

All figures are computed on renders at `VerificationConfig.scale` of the image size (cheap:
one crop-free render per instance and view, depth and mask only).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from toolsight.config_checks import check_positive, check_range
from toolsight.data.frameset import FrameSet, View
from toolsight.geometry.camera import Camera
from toolsight.render.base import Renderer, RenderItem, RenderOutput


@dataclass(frozen=True)
class VerificationConfig:
    """Settings of `verify_poses` (image evidence; no threshold on the answer lives here).

    Attributes:
        scale: render and compare at this fraction of the image size, but never below
            `min_width_px` pixels of width (a thin instrument must stay a few pixels wide: at
            320x240 the figures are computed at full size). Pixel figures below are at the
            scale used.
        min_visible_px: a view "should see" the model when at least this many of its rendered
            pixels (at `scale`) are visible (not hidden by another posed instance).
        edge_tol_px: a rendered boundary pixel is supported by an image edge within this
            distance (pixels at `scale`).
        canny_low, canny_high: Canny thresholds on the undistorted 8-bit grey image (after a
            3x3 Gaussian blur).
        depth_tol_mm, depth_tol_rel: observed depth within max(tol_mm, tol_rel * z) of the
            rendered depth agrees; more than that behind it argues against the pose.
        see_through_mm: observed depth more than this behind the rendered surface is a
            contradiction no sensor bias explains (multipath on steel biases ToF depth by
            millimetres, not centimetres): the camera sees through where the model would be.
        max_occluder_overlap: another pose occludes this one only when their renders overlap
            by at most this (`Verification.overlap`); more, and the two are alternatives for
            one object (e.g. two classes on one masklet), which must not hide each other.
    """

    scale: float = 0.5
    min_width_px: int = 320
    min_visible_px: int = 30
    edge_tol_px: float = 1.5
    canny_low: int = 40
    canny_high: int = 100
    depth_tol_mm: float = 4.0
    depth_tol_rel: float = 0.004
    see_through_mm: float = 20.0
    max_occluder_overlap: float = 0.5

    def __post_init__(self) -> None:
        check_range(self, "scale", lo=0, hi=1, lo_open=True)
        check_positive(self, "edge_tol_px", "depth_tol_mm")


@dataclass(frozen=True)
class ViewEvidence:
    """Image evidence for one pose in one view.

    Attributes:
        cam_id: the view.
        visible_px: rendered pixels of the model not hidden by other posed instances (at scale).
        edge_support: fraction of the visible boundary on image edges (nan: no boundary).
        edge_peak: `edge_support` corrected for chance: (s - p0) / (1 - p0), p0 the support
            an arbitrary pixel near the boundary would have (nan: no boundary).
        depth_agree: of the visible pixels with observed depth, the fraction at the rendered
            depth among those at or behind it (occluders in front are neutral; nan: no depth).
        depth_valid: fraction of the visible pixels with observed depth.
        see_through: of the visible pixels with observed depth, the fraction where it is more
            than `see_through_mm` behind the rendered surface (nan: no depth).
        mask_iou: IoU of the visible render and the instance's masklet in this view (nan: no
            masklet).
        appearance: normalised cross-correlation of the rendered (textured, default light) and
            the observed grey levels inside the visible render (nan: flat or too small).
    """

    cam_id: int
    visible_px: int
    edge_support: float
    edge_peak: float
    depth_agree: float
    depth_valid: float
    see_through: float
    mask_iou: float
    appearance: float = float("nan")


@dataclass(frozen=True)
class PoseEvidence:
    """Image evidence for one pose over the views that should see it.

    `edge_peak`, `depth_agree` and `mask_iou` are medians over the seeing views (nan when none
    has the figure); `views` holds every view the model projects into.
    """

    n_seeing: int
    edge_peak: float
    edge_support: float
    depth_agree: float
    depth_valid: float
    see_through: float
    mask_iou: float
    appearance: float = float("nan")
    views: dict[int, ViewEvidence] = field(default_factory=dict)

    def as_dict(self) -> dict[str, float | int]:
        """The summary figures (no per-view data), JSON-ready."""
        return {
            "n_seeing": self.n_seeing,
            "edge_peak": self.edge_peak,
            "edge_support": self.edge_support,
            "depth_agree": self.depth_agree,
            "depth_valid": self.depth_valid,
            "see_through": self.see_through,
            "mask_iou": self.mask_iou,
            "appearance": self.appearance,
        }


@dataclass(frozen=True)
class PosedInstance:
    """A pose to verify: the render key of its instrument, T_world_from_obj (4, 4) mm, its
    masklets per cam_id ((H, W) bool, image grid; may be empty), and whether the model has a
    texture worth comparing (`toolsight.instruments.appearance.is_textured`; False: the
    appearance figure is nan)."""

    mesh_key: str
    T_world_from_obj: np.ndarray
    masks: Mapping[int, np.ndarray] = field(default_factory=dict)
    textured: bool = True


@dataclass
class _ObservedView:
    camera: Camera  # ideal camera at `scale`
    edge_dist: np.ndarray  # (_N_BINS, h, w) float32 distance to the nearest edge per bin, px
    grey: np.ndarray  # (h, w) uint8 undistorted grey image at scale
    depth: np.ndarray | None  # (h, w) float32 mm at scale, 0 = missing


_N_BINS = 4  # edge orientations, mod 180 degrees
_NEIGHBOURHOOD_PX = 12  # chance level of the edge support: the boundary's box grown by this


def _orientation_bin(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Orientation bin (0 .. _N_BINS - 1) of gradients, mod 180 degrees."""
    ang = np.mod(np.arctan2(gy, gx), np.pi)
    return (np.floor(ang / (np.pi / _N_BINS) + 0.5).astype(np.intp)) % _N_BINS


def _small_camera(cam: Camera, scale: float) -> Camera:
    w, h = max(int(round(cam.width * scale)), 1), max(int(round(cam.height * scale)), 1)
    return cam.undistorted().crop(0.0, 0.0, w, h, scale=w / cam.width)


def _observe(view: View, cfg: VerificationConfig) -> _ObservedView:
    cam = view.camera
    small = _small_camera(cam, max(cfg.scale, min(1.0, cfg.min_width_px / cam.width)))
    size = (small.width, small.height)
    grey = cv2.cvtColor(cam.undistort_image(view.rgb), cv2.COLOR_RGB2GRAY)
    grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    blur = cv2.GaussianBlur(grey, (3, 3), 0)
    edges = cv2.Canny(blur, cfg.canny_low, cfg.canny_high) > 0
    bins = _orientation_bin(
        cv2.Sobel(blur, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(blur, cv2.CV_32F, 0, 1, ksize=3)
    )
    edge_dist = np.stack(
        [
            cv2.distanceTransform((~(edges & (bins == b))).astype(np.uint8), cv2.DIST_L2, 3)
            for b in range(_N_BINS)
        ]
    )
    depth = None
    if view.depth is not None:
        d = cam.undistort_image(np.asarray(view.depth, np.float32), cv2.INTER_NEAREST)
        depth = cv2.resize(d, size, interpolation=cv2.INTER_NEAREST)
    return _ObservedView(small, edge_dist, grey, depth)


def _resize_mask(mask: np.ndarray, view: View, small: Camera) -> np.ndarray:
    """A full-size image-grid mask on the ideal grid at `small`'s size (area-averaged: a small
    pixel is set when at least half of the pixels it covers are)."""
    m = view.camera.undistort_image(mask.astype(np.float32), cv2.INTER_LINEAR)
    return cv2.resize(m, (small.width, small.height), interpolation=cv2.INTER_AREA) >= 0.5


def _boundary(visible: np.ndarray) -> np.ndarray:
    """(N, 2) int x, y of the visible region's pixels that touch a non-visible pixel."""
    er = cv2.erode(visible.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0)
    ys, xs = np.nonzero(visible & (er == 0))
    return np.stack([xs, ys], axis=1)


def _edge_figures(
    visible: np.ndarray, pts: np.ndarray, ov: _ObservedView, cfg: VerificationConfig
) -> tuple[float, float]:
    """(support, kappa) of the boundary `pts` (N, 2) x, y: the fraction of boundary pixels with
    an image edge of the same orientation (one of `_N_BINS` bins of the silhouette normal, mod
    180 degrees) within `edge_tol_px`, and that support corrected for chance, (s - p0) /
    (1 - p0), p0 the same fraction for every pixel of the boundary's neighbourhood."""
    if len(pts) == 0:
        return float("nan"), float("nan")
    h, w = visible.shape
    m = cv2.GaussianBlur(visible.astype(np.float32), (5, 5), 0)
    gx = cv2.Sobel(m, cv2.CV_32F, 1, 0, ksize=3)[pts[:, 1], pts[:, 0]]
    gy = cv2.Sobel(m, cv2.CV_32F, 0, 1, ksize=3)[pts[:, 1], pts[:, 0]]
    bins = _orientation_bin(gx, gy)
    near = ov.edge_dist[bins, pts[:, 1], pts[:, 0]] <= cfg.edge_tol_px
    s = float(np.mean(near))
    x0, y0 = (
        max(int(pts[:, 0].min()) - _NEIGHBOURHOOD_PX, 0),
        max(int(pts[:, 1].min()) - _NEIGHBOURHOOD_PX, 0),
    )
    x1, y1 = (
        min(int(pts[:, 0].max()) + _NEIGHBOURHOOD_PX + 1, w),
        min(int(pts[:, 1].max()) + _NEIGHBOURHOOD_PX + 1, h),
    )
    frac = (ov.edge_dist[:, y0:y1, x0:x1] <= cfg.edge_tol_px).mean(axis=(1, 2))
    p0 = float(np.mean(frac[bins]))
    return s, (s - p0) / (1.0 - p0) if p0 < 1.0 else 0.0


def _depth_figures(
    visible: np.ndarray, rdepth: np.ndarray, ov: _ObservedView, cfg: VerificationConfig
) -> tuple[float, float, float]:
    """(depth_agree, depth_valid, see_through) of one view, see `ViewEvidence`."""
    nan = float("nan")
    if ov.depth is None:
        return nan, nan, nan
    z_obs = ov.depth[visible]
    z_ren = rdepth[visible]
    valid = z_obs > 0
    n = int(visible.sum())
    if not valid.any():
        return nan, 0.0, nan
    r = z_obs[valid] - z_ren[valid]
    tol = np.maximum(cfg.depth_tol_mm, cfg.depth_tol_rel * z_ren[valid])
    agree = int(np.count_nonzero(np.abs(r) <= tol))
    behind = int(np.count_nonzero(r > tol))
    frac = agree / (agree + behind) if agree + behind else nan
    see_through = float(np.count_nonzero(r > cfg.see_through_mm)) / len(r)
    return frac, float(valid.sum()) / max(n, 1), see_through


def _appearance(rgb: np.ndarray | None, region: np.ndarray, ov: _ObservedView) -> float:
    """Zero-mean normalised cross-correlation of the rendered and the observed grey levels over
    `region` (nan when either is flat or the region has under 20 pixels): gain and offset of
    light and camera cancel, the model's light/dark pattern (grips, blades) must match."""
    if rgb is None or int(np.count_nonzero(region)) < 20:
        return float("nan")
    a = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[region].astype(np.float64)
    b = ov.grey[region].astype(np.float64)
    a -= a.mean()
    b -= b.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 1e-6 else float("nan")


def _median(vals: Sequence[float]) -> float:
    v = [x for x in vals if np.isfinite(x)]
    return float(np.median(v)) if v else float("nan")


@dataclass(frozen=True)
class Verification:
    """What `verify_poses` found.

    Attributes:
        evidence: one `PoseEvidence` per pose, in order.
        overlap: (P, P) float64, for each pair of poses the median over the views that see
            both of |render_i & render_j| / min(|render_i|, |render_j|) (full renders, not
            only the visible parts; 0 when no view sees both, 0 on the diagonal).
    """

    evidence: list[PoseEvidence]
    overlap: np.ndarray


@dataclass(frozen=True, eq=False)
class FrameSetObservation:
    """The pose-independent part of `verify_poses` on one frame set: each view's undistorted
    grey image, edge-distance maps and depth at the verification scale (`observe_frameset`).
    Several `verify_poses` calls on the same frame set and config can share one.

    Attributes:
        cam_ids: the frame set's views, in order.
        config: the settings it was made with.
    """

    cam_ids: tuple[int, ...]
    config: VerificationConfig
    views: tuple[_ObservedView, ...]


def observe_frameset(
    frameset: FrameSet, config: VerificationConfig | None = None
) -> FrameSetObservation:
    """What `verify_poses` needs of `frameset`'s images, whatever the poses."""
    cfg = config or VerificationConfig()
    return FrameSetObservation(
        tuple(v.cam_id for v in frameset.views),
        cfg,
        tuple(_observe(v, cfg) for v in frameset.views),
    )


def verify_poses(
    renderer: Renderer,
    frameset: FrameSet,
    poses: Sequence[PosedInstance],
    config: VerificationConfig | None = None,
    observation: FrameSetObservation | None = None,
) -> Verification:
    """Image evidence for each of `poses` (every one an occluder of the others), in order, and
    how much their renders overlap.

    Renders each pose once per view at `config.scale` (depth and mask only); a pose whose model
    projects into no view gets `n_seeing` 0 and nan figures. `observation`: `observe_frameset`
    of this frame set with this config, when the caller verifies it more than once (made here
    otherwise).

    Raises:
        ValueError: `observation` was made of other views or with another config.
    """
    cfg = config or VerificationConfig()
    if observation is None:
        observation = observe_frameset(frameset, cfg)
    elif observation.cam_ids != tuple(v.cam_id for v in frameset.views) or (
        observation.config != cfg
    ):
        raise ValueError("observation: made of other views or with another config")
    n = len(poses)
    observed = list(observation.views)
    renders, overlap = _render_all(renderer, frameset, observed, poses, cfg)
    # poses at one place are alternatives, not objects in front of each other: only the
    # others occlude
    occluders = [
        [j for j in range(n) if j != i and overlap[i, j] <= cfg.max_occluder_overlap]
        for i in range(n)
    ]
    out: list[dict[int, ViewEvidence]] = [{} for _ in poses]
    for view, ov, rs in zip(frameset.views, observed, renders, strict=True):
        depths = [np.where(r.mask, r.depth, np.inf) for r in rs]
        for i, (p, r) in enumerate(zip(poses, rs, strict=True)):
            if not r.mask.any():
                continue
            front = np.full(r.mask.shape, np.inf, np.float32)
            for j in occluders[i]:
                np.minimum(front, depths[j], out=front)
            out[i][view.cam_id] = _view_evidence(view, ov, p, r, front, cfg)
    return Verification([_pose_evidence(views, cfg) for views in out], overlap)


def _render_all(
    renderer: Renderer,
    frameset: FrameSet,
    observed: Sequence[_ObservedView],
    poses: Sequence[PosedInstance],
    cfg: VerificationConfig,
) -> tuple[list[list[RenderOutput]], np.ndarray]:
    """Each pose's render in each view (at its observation's camera, `cfg.scale`), and the
    (P, P) median render overlap of every pair of poses (see `Verification.overlap`)."""
    n = len(poses)
    renders = []
    pair_overlaps: dict[tuple[int, int], list[float]] = {}
    for view, ov in zip(frameset.views, observed, strict=True):
        T_cw = view.camera.T_cam_from_world
        rs = [
            renderer.render(
                # colour only where the appearance figure is computed
                [RenderItem(p.mesh_key, T_cw @ p.T_world_from_obj)],
                ov.camera,
                rgb=p.textured,
            )
            for p in poses
        ]
        areas = [int(np.count_nonzero(r.mask)) for r in rs]
        for i in range(n):
            for j in range(i + 1, n):
                if areas[i] >= cfg.min_visible_px and areas[j] >= cfg.min_visible_px:
                    inter = int(np.count_nonzero(rs[i].mask & rs[j].mask))
                    pair_overlaps.setdefault((i, j), []).append(inter / min(areas[i], areas[j]))
        renders.append(rs)
    overlap = np.zeros((n, n))
    for (i, j), vals in pair_overlaps.items():
        overlap[i, j] = overlap[j, i] = float(np.median(vals))
    return renders, overlap


def _view_evidence(
    view: View,
    ov: _ObservedView,
    p: PosedInstance,
    r: RenderOutput,
    front: np.ndarray,
    cfg: VerificationConfig,
) -> ViewEvidence:
    """The figures of pose `p` in one view from its render `r` and the nearest depth `front`
    (H, W) float32 mm of its occluders' renders (inf where none)."""
    visible = r.mask & (r.depth <= front + 1.0)
    if ov.depth is not None:
        # something the poses do not model is in front (a hand, a drape fold): those
        # pixels show the occluder, not the model
        tol = np.maximum(cfg.depth_tol_mm, cfg.depth_tol_rel * r.depth)
        visible &= ~((ov.depth > 0) & (ov.depth < r.depth - tol))
    n_vis = int(visible.sum())
    pts = _boundary(visible)
    support, peak = _edge_figures(visible, pts, ov, cfg)
    # depth away from the silhouette: a resampled boundary pixel mixes both sides
    interior = cv2.erode(visible.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    agree, valid, through = _depth_figures(
        interior if interior.any() else visible, r.depth, ov, cfg
    )
    iou = float("nan")
    m = p.masks.get(view.cam_id)
    if m is not None:
        ms = _resize_mask(m, view, ov.camera)
        union = int(np.count_nonzero(ms | visible))
        iou = int(np.count_nonzero(ms & visible)) / union if union else 0.0
    return ViewEvidence(
        view.cam_id,
        n_vis,
        support,
        peak,
        agree,
        valid,
        through,
        iou,
        _appearance(r.rgb, interior if interior.any() else visible, ov),
    )


def _pose_evidence(views: dict[int, ViewEvidence], cfg: VerificationConfig) -> PoseEvidence:
    """Medians over the views that should see the pose (`min_visible_px`)."""
    seeing = [v for v in views.values() if v.visible_px >= cfg.min_visible_px]
    return PoseEvidence(
        n_seeing=len(seeing),
        edge_peak=_median([v.edge_peak for v in seeing]),
        edge_support=_median([v.edge_support for v in seeing]),
        depth_agree=_median([v.depth_agree for v in seeing]),
        depth_valid=_median([v.depth_valid for v in seeing]),
        see_through=_median([v.see_through for v in seeing]),
        mask_iou=_median([v.mask_iou for v in seeing]),
        appearance=_median([v.appearance for v in seeing]),
        views=views,
    )


__all__ = [
    "FrameSetObservation",
    "PoseEvidence",
    "PosedInstance",
    "VerificationConfig",
    "Verification",
    "ViewEvidence",
    "observe_frameset",
    "verify_poses",
]
