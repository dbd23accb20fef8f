"""One instrument's tracking step on sparse viewpoint models: region + depth modalities, all
cameras in one Gauss-Newton system (after ICG, Stoiber et al. 2022, sections 4.2-4.4).

Per correspondence round and camera: the model's viewpoint nearest to the camera direction
gives contour points; each projects to a correspondence line along its image normal. The
pixels on the line are classified with the track's per-camera colour histograms
(P(object | colour)); a step model (object inwards, background outwards) gives a discrete
posterior over the contour's position on the line, whose mean and variance are the
measurement (region modality). The viewpoint's surface points, projected, meet the measured
depth: point-to-plane residuals (depth modality). A few Gauss-Newton steps (Tikhonov-damped)
solve for the 6-DoF object-frame update of `T_world_from_obj` from every camera together.

Robustness: line samples beyond the model's own object / background extent (thin shafts,
gaps), outside the image, in front of which the measured depth shows something nearer
(unmodelled occluders: hands, drapes) or where another tracked instrument lies in front
(`Occluder`) carry no information; depth points without a measurement (missing depth on metal)
or far from the prediction are left out, as are those occluded.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from toolsight.config_checks import check_at_least, check_positive, check_range
from toolsight.tracking.sparse_model import SparseModel

if TYPE_CHECKING:
    from toolsight.data.frameset import FrameSet

__all__ = [
    "FrameStack",
    "SparseRound",
    "SparseTrackConfig",
    "SparseTrackResult",
    "LineSamples",
    "TrackInputs",
    "colour_bins",
    "coarse_translation",
    "histograms",
    "frame_stack",
    "frameset_stack",
    "learn_histograms",
    "occluder_maps",
    "track_sparse",
    "track_sparse_many",
]


@dataclass(frozen=True)
class SparseRound:
    """One correspondence round: line sample spacing (px), samples per side, the depth
    modality's outlier distance (mm) and Gauss-Newton steps on these correspondences."""

    stride_px: float
    half_samples: int
    depth_tol_mm: float
    steps: int = 1


def _default_rounds() -> tuple[SparseRound, ...]:
    # tuning seed 5 (2 x 10 frames): two steps in the coarse rounds lost 3 of 45 updates
    # instead of 8 at a CPU cost of about 10 %; 6 samples per side instead of 8: 6 lost
    # instead of 7, ADD(-S) median 0.53 instead of 0.56 mm. (Also 1 / 2 steps in the second /
    # last round: tuning seeds 5 and 8 lose 4 / 103 instead of 7 / 107 updates at 25 instead
    # of 30 ms CPU per 3-instrument update, but the occluded-forceps test then keeps a 1.001
    # degree pose; a last-round outlier distance of 4 mm with depth_sigma_mm 1 gives ADD(-S)
    # 0.42 / 0.54 mm but lowers the services' tracked confidence below 0.5: not defaults.)
    return (
        SparseRound(4.0, 6, 40.0, 2),
        SparseRound(2.0, 6, 20.0, 2),
        SparseRound(1.0, 6, 10.0, 1),
        SparseRound(1.0, 6, 6.0, 3),
    )


@dataclass(frozen=True)
class SparseTrackConfig:
    """Settings of the sparse tracking step (defaults tuned on tuning seeds < 100).

    Attributes:
        rounds: correspondence rounds, coarse to fine.
        p_clip: P(object | colour) is clipped to [p_clip, 1 - p_clip] (no pixel decides alone).
        line_sigma_px: added to every line's posterior standard deviation, pixels.
        max_line_sigma_px: lines whose posterior is wider are left out, pixels (per stride).
        depth_sigma_mm: standard deviation of a depth point's residual, mm ...
        depth_sigma_frac: ... at least this fraction of the round's `depth_tol_mm`.
        figure_depth_tol_mm: the depth figures (`depth_agree`, `see_through`) count a point
            within / behind this distance, mm (the acceptance's scale; the last round's
            `depth_tol_mm` is the solver's outlier distance).
        occlusion_mm: measured depth this much nearer than the model means an occluder, mm.
        damping_rot, damping_trans: Tikhonov terms of the normal equations (rad^-2, mm^-2),
            relative to the data terms' scale.
        max_lines, max_points: per camera, at most this many contour / surface points.
        occluder_cell_px: cell size of the other instruments' occlusion maps, pixels.
        score_px: the final quality looks this far to either side of the contour, pixels.
        coarse_always: start every step with `coarse_translation` (else only a track that
            the last frame found by a coarse search starts there, and a step that was not
            accepted is retried once from the other start).
        coarse_radius_px: its search radius, pixels.
    """

    rounds: tuple[SparseRound, ...] = field(default_factory=_default_rounds)
    p_clip: float = 0.1
    line_sigma_px: float = 0.5
    max_line_sigma_px: float = 4.0
    depth_sigma_mm: float = 2.0
    figure_depth_tol_mm: float = 6.0
    depth_sigma_frac: float = 0.25
    occlusion_mm: float = 10.0
    damping_rot: float = 1e3
    damping_trans: float = 1.0
    max_lines: int = 100
    max_points: int = 100
    occluder_cell_px: int = 4
    score_px: int = 3
    coarse_always: bool = False
    coarse_radius_px: int = 32

    def __post_init__(self) -> None:
        if not self.rounds:
            raise ValueError("rounds must not be empty")
        for r in self.rounds:
            if not (
                r.stride_px > 0 and r.half_samples >= 2 and r.depth_tol_mm > 0 and r.steps >= 1
            ):
                raise ValueError(f"bad round {r}")
        check_range(self, "p_clip", lo=0, hi=0.5, hi_open=True)
        positive = (
            "line_sigma_px",
            "max_line_sigma_px",
            "depth_sigma_mm",
            "figure_depth_tol_mm",
            "occlusion_mm",
            "damping_rot",
            "damping_trans",
        )
        check_positive(self, *positive)
        check_at_least(self, 1, "max_lines", "max_points", "occluder_cell_px", "score_px")


@dataclass(frozen=True)
class FrameStack:
    """A frame set's cameras for vectorised sampling (C cameras).

    Attributes:
        cam_ids: (C,) camera ids, frame-set order.
        K: (C, 3, 3) ideal pinhole intrinsics; T_cam_from_world: (C, 4, 4) mm.
        size: (C, 2) int64 (width, height).
        rgb: C (H, W, 3) uint8 images.
        depth: C (H, W) float32 mm depth images (0 = missing) or None per camera, or None
            without depth.
    """

    cam_ids: tuple[int, ...]
    K: np.ndarray
    T_cam_from_world: np.ndarray
    size: np.ndarray
    rgb: tuple[np.ndarray, ...]
    depth: tuple[np.ndarray | None, ...] | None

    @property
    def max_size(self) -> tuple[int, int]:
        """(width, height) of the largest image."""
        return int(self.size[:, 0].max()), int(self.size[:, 1].max())


def frame_stack(
    cam_ids: Sequence[int],
    K: Sequence[np.ndarray],
    T_cam_from_world: Sequence[np.ndarray],
    rgb: Sequence[np.ndarray],
    depth: Sequence[np.ndarray | None] | None,
) -> FrameStack:
    """One frame set's views (depth None, or a camera's None: no depth there)."""
    size = np.array([[im.shape[1], im.shape[0]] for im in rgb], np.int64)
    dep = None
    if depth is not None and any(d is not None for d in depth):
        dep = tuple(depth)
    return FrameStack(
        tuple(int(c) for c in cam_ids),
        np.stack([np.asarray(k, np.float64) for k in K]),
        np.stack([np.asarray(t, np.float64) for t in T_cam_from_world]),
        size,
        tuple(rgb),
        dep,
    )


def frameset_stack(frameset: FrameSet, use_depth: bool = True) -> FrameStack:
    """`frame_stack` of a frame set's views (`use_depth` False: without their depth)."""
    vs = frameset.views
    return frame_stack(
        [v.cam_id for v in vs],
        [v.camera.K for v in vs],
        [v.camera.T_cam_from_world for v in vs],
        [v.rgb for v in vs],
        [v.depth for v in vs] if use_depth else None,
    )


def _gather(
    images: Sequence[np.ndarray | None],
    ci: np.ndarray,
    C: int,
    flat: np.ndarray,
    fill: float,
) -> np.ndarray:
    """images[ci % C].flat-pixel[flat] for rows sorted by virtual camera `ci` (N,); `flat`:
    (N, ...) clipped flat pixel indices (y W + x); `fill` where a camera has no image."""
    first = next(im for im in images if im is not None)
    out = np.empty(flat.shape + first.shape[2:], first.dtype)
    bounds = np.searchsorted(ci, np.arange(int(ci[-1]) + 2)) if len(ci) else [0]
    for v in range(len(bounds) - 1):
        a, b = bounds[v], bounds[v + 1]
        if b == a:
            continue
        im = images[v % C]
        if im is None:
            out[a:b] = fill
        else:
            out[a:b] = np.take(im.reshape((-1,) + im.shape[2:]), flat[a:b], axis=0)
    return out


@dataclass
class TrackInputs:
    """What one track brings to a frame (C cameras of the `FrameStack`).

    Attributes:
        p_object: (C, B) P(object | colour bin) per camera (B = bins**3).
        has_colour: (C,) bool: cameras with a colour model (region modality).
        occluder_z: (C, h, w) float32 nearest depth of the other tracks per cell of
            `occluder_cell` pixels (inf = none), or None.
    """

    p_object: np.ndarray
    has_colour: np.ndarray
    occluder_z: np.ndarray | None = None
    occluder_cell: int = 4


def _stack_inputs(tins: Sequence[TrackInputs], fs: FrameStack) -> TrackInputs:
    """Several tracks' inputs as one over K * C virtual cameras (track k, camera c at k C + c)."""
    if len(tins) == 1:
        return tins[0]
    oz = None
    if any(t.occluder_z is not None for t in tins):
        shape = next(t.occluder_z.shape for t in tins if t.occluder_z is not None)
        oz = np.concatenate(
            [
                np.full(shape, np.inf, np.float32) if t.occluder_z is None else t.occluder_z
                for t in tins
            ]
        )
    return TrackInputs(
        np.concatenate([t.p_object for t in tins]),
        np.concatenate([t.has_colour for t in tins]),
        oz,
        tins[0].occluder_cell,
    )


@dataclass
class SparseTrackResult:
    """The refined pose and the figures loss detection uses.

    Attributes:
        T_world_from_obj: (4, 4) mm.
        region_score: mean over usable lines of P(object) just inside and P(background) just
            outside the projected contour (0.5 = chance; at most 1 - p_clip).
        line_fraction: usable lines over projected contour points (visibility).
        n_lines: usable lines (all cameras).
        residual_px: median |posterior mean| of the last round's lines, pixels.
        depth_agree: of the surface points with a measured depth that is not occluded, the
            fraction within `figure_depth_tol_mm` (nan without depth).
        see_through: of those, the fraction whose measured depth lies behind the model by
            more than the tolerance (the model floats in front of what the camera sees).
        n_depth: surface points with a measured, unoccluded depth.
        n_views: cameras with usable lines.
        per_view_score: cam_id -> that camera's region score.
    """

    T_world_from_obj: np.ndarray
    region_score: float
    line_fraction: float
    n_lines: int
    residual_px: float
    depth_agree: float
    see_through: float
    n_depth: int
    n_views: int
    per_view_score: dict[int, float]
    samples: LineSamples | None = None


@dataclass(frozen=True)
class LineSamples:
    """Colour bins of correspondence-line pixels near a pose (for learning the histograms).

    Attributes:
        ci: (N,) camera index per line; bins: (N, S) colour bin per sample;
        inside, outside: (N, S) bool: informative samples inside / outside the contour.
    """

    ci: np.ndarray
    bins: np.ndarray
    inside: np.ndarray
    outside: np.ndarray


def histograms(
    samples: LineSamples, n_cams: int, bins: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per camera (C, B) normalised object / background histograms of `samples` and (C,)
    bool: enough pixels of both."""
    nb = bins**3
    idx = samples.ci[:, None] * nb + samples.bins
    hf = np.bincount(idx[samples.inside], minlength=n_cams * nb).astype(np.float64)
    hb = np.bincount(idx[samples.outside], minlength=n_cams * nb).astype(np.float64)
    hf, hb = hf.reshape(n_cams, nb), hb.reshape(n_cams, nb)
    nf, nbk = hf.sum(axis=1), hb.sum(axis=1)
    ok = (nf >= 10) & (nbk >= 10)
    hf /= np.maximum(nf, 1.0)[:, None]
    hb /= np.maximum(nbk, 1.0)[:, None]
    return hf, hb, ok


def _learn_samples(c: _Contour, p: np.ndarray, b: np.ndarray, offs: np.ndarray) -> LineSamples:
    info = ~np.isnan(p)
    return LineSamples(c.cam, b, info & (offs[None, :] < -0.6), info & (offs[None, :] > 0.6))


def colour_bins(rgb: np.ndarray, bins: int) -> np.ndarray:
    """Histogram bin of uint8 RGB values (..., 3) -> (...) int64, `bins` per channel."""
    s = 8 - int(np.log2(bins))
    q = (rgb >> s).astype(np.intp)
    return (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]


def _sample_offsets(stride: float, half: int) -> np.ndarray:
    """(2 half,) sample offsets along a line, px (none at the origin; inside < 0)."""
    return stride * (np.arange(2 * half) + 0.5 - half)


def _view_indices(model: SparseModel, T_co: np.ndarray) -> np.ndarray:
    """(C,) nearest viewpoint per camera pose `T_co` (C, 4, 4)."""
    R, t = T_co[:, :3, :3], T_co[:, :3, 3]
    cam_in_obj = -np.einsum("cji,cj->ci", R, t)
    return np.argmax((cam_in_obj - model.center) @ model.directions.T, axis=1)


def _views_many(models: Sequence[SparseModel], T_co: np.ndarray) -> np.ndarray:
    """(K C,) nearest viewpoint per virtual camera (track k, camera c at k C + c)."""
    C = len(T_co) // len(models)
    return np.concatenate(
        [_view_indices(m, T_co[k * C : (k + 1) * C]) for k, m in enumerate(models)]
    )


def _to_cam(T_co: np.ndarray, ci: np.ndarray, P: np.ndarray) -> np.ndarray:
    return np.einsum("nij,nj->ni", T_co[ci, :3, :3], P) + T_co[ci, :3, 3]


def _project(K: np.ndarray, ci: np.ndarray, X: np.ndarray) -> np.ndarray:
    z = np.maximum(X[:, 2], 1e-3)
    k = K[ci]
    u = k[:, 0, 0] * X[:, 0] / z + k[:, 0, 1] * X[:, 1] / z + k[:, 0, 2]
    v = k[:, 1, 1] * X[:, 1] / z + k[:, 1, 2]
    return np.stack([u, v], axis=1)


@dataclass
class _Contour:
    """Projected contour points of all (virtual) cameras (N points, sorted by `ci`)."""

    ci: np.ndarray  # (N,) virtual camera index: track k, camera c at k C + c
    cam: np.ndarray  # (N,) camera index (ci % C)
    P: np.ndarray  # (N, 3) object frame
    uv: np.ndarray  # (N, 2) px
    n: np.ndarray  # (N, 2) unit outward image normal
    X: np.ndarray  # (N, 3) camera frame, mm (at the pose the points were projected at)
    fg_px: np.ndarray  # (N,) object extent inwards, px
    bg_px: np.ndarray  # (N,) background extent outwards, px

    def take(self, sel: np.ndarray) -> _Contour:
        return _Contour(
            self.ci[sel],
            self.cam[sel],
            self.P[sel],
            self.uv[sel],
            self.n[sel],
            self.X[sel],
            self.fg_px[sel],
            self.bg_px[sel],
        )


def _model_rows(
    models: Sequence[SparseModel],
    views: np.ndarray,
    use: np.ndarray,
    n_max: int,
    surface: bool,
    cache: dict[tuple[bool, int, bytes], tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Virtual camera index (M,) and the models' packed rows (M, 8) (or (M, 6) of surface
    points; `SparseModel.rows`) of the valid points of each virtual camera's viewpoint, at
    most `n_max` each. `cache` (one step's: the same models, `use` and `n_max`) keeps each
    track's by its viewpoints: the rounds of a step mostly keep them."""
    C = len(views) // len(models)
    cis: list[np.ndarray] = []
    rows: list[np.ndarray] = []
    for k, m in enumerate(models):
        vk = views[k * C : (k + 1) * C]
        key = (surface, k, vk.tobytes())
        got = None if cache is None else cache.get(key)
        if got is None:
            packed, valid_all = m.rows(surface, n_max)
            valid = valid_all[vk] & use[k * C : (k + 1) * C, None]
            got = (np.nonzero(valid)[0] + k * C, packed[vk][valid])
            if cache is not None:
                cache[key] = got
        cis.append(got[0])
        rows.append(got[1])
    if len(models) == 1:
        return cis[0], rows[0]
    return np.concatenate(cis), np.concatenate(rows)


def _contour(
    models: Sequence[SparseModel],
    fs: FrameStack,
    T_co: np.ndarray,
    views: np.ndarray,
    use: np.ndarray,
    max_lines: int,
    cache: dict[tuple[bool, int, bytes], tuple[np.ndarray, np.ndarray]] | None = None,
) -> _Contour:
    """Contour points of the K tracks' viewpoints (`T_co`, `views`, `use`: per virtual camera,
    (K C, 4, 4) / (K C,) / (K C,) bool; `cache`: `_model_rows`')."""
    ci, rows = _model_rows(models, views, use, max_lines, False, cache)
    cam = ci % len(fs.cam_ids)
    P, N, fg, bg = rows[:, :3], rows[:, 3:6], rows[:, 6], rows[:, 7]
    X = _to_cam(T_co, ci, P)
    n3 = np.einsum("nij,nj->ni", T_co[ci, :3, :3], N)
    n2 = n3[:, :2]
    nn = np.linalg.norm(n2, axis=1)
    k = (nn > 0.3) & (X[:, 2] > 1e-3)
    uv = _project(fs.K, cam, X)
    f_over_z = fs.K[cam, 0, 0] / np.maximum(X[:, 2], 1e-3)
    return _Contour(
        ci[k],
        cam[k],
        P[k],
        uv[k],
        n2[k] / nn[k, None],
        X[k],
        (fg * f_over_z)[k],
        (bg * f_over_z)[k],
    )


def _line_samples(
    fs: FrameStack,
    tin: TrackInputs,
    c: _Contour,
    offs: np.ndarray,
    cfg: SparseTrackConfig,
    bins: int,
) -> tuple[np.ndarray, np.ndarray]:
    """(N, S) P(object) per line sample (nan = no information) and (N, S) colour bins."""
    x = np.rint(c.uv[:, 0, None] + offs[None, :] * c.n[:, 0, None]).astype(np.int64)
    y = np.rint(c.uv[:, 1, None] + offs[None, :] * c.n[:, 1, None]).astype(np.int64)
    w, h = fs.size[c.cam, 0][:, None], fs.size[c.cam, 1][:, None]
    xc, yc = np.clip(x, 0, w - 1), np.clip(y, 0, h - 1)
    info = (xc == x) & (yc == y)  # inside the image
    info &= (offs[None, :] >= -c.fg_px[:, None]) & (offs[None, :] <= c.bg_px[:, None])
    C = len(fs.cam_ids)
    flat = yc * w + xc
    b = colour_bins(_gather(fs.rgb, c.ci, C, flat, 0), bins)
    nb = tin.p_object.shape[1]
    p = np.take(tin.p_object, c.ci[:, None] * nb + b)
    if fs.depth is not None:
        d = _gather(fs.depth, c.ci, C, flat, 0.0)
        info &= ~((d > 0) & (d < c.X[:, 2, None] - cfg.occlusion_mm))
    if tin.occluder_z is not None:
        oz, cell = tin.occluder_z, tin.occluder_cell
        _, oh, ow = oz.shape
        cells = (c.ci[:, None] * oh + np.minimum(yc // cell, oh - 1)) * ow + np.minimum(
            xc // cell, ow - 1
        )
        info &= ~(np.take(oz, cells) < c.X[:, 2, None] - 0.5 * cfg.occlusion_mm)
    p[~info] = np.nan
    return p, b


def _posterior(
    p: np.ndarray, stride: float, half: int, cfg: SparseTrackConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per line (N,): posterior mean and variance of the contour offset (px) under the step
    model (object inwards, background outwards), and whether the line is usable (information
    on both sides near the origin, a posterior narrow enough)."""
    known = ~np.isnan(p)
    pc = np.clip(np.where(known, p, 0.5), cfg.p_clip, 1.0 - cfg.p_clip)
    n, S = p.shape
    # log-likelihood of the contour before sample s: the object samples' log P(object) before
    # it plus the background's log P(background) from it on; up to a constant per line, the
    # sum of the log-odds log(P / (1 - P)) before s (0 where unknown: P = 0.5)
    ll = np.zeros((n, S + 1))
    np.cumsum(np.log(pc / (1.0 - pc)), axis=1, out=ll[:, 1:])
    ll -= ll.max(axis=1, keepdims=True)
    post = np.exp(ll)
    post /= post.sum(axis=1, keepdims=True)
    cand = stride * (np.arange(S + 1) - half)
    mu = post @ cand
    var = np.maximum(post @ (cand**2) - mu**2, 0.0)
    var += (cfg.line_sigma_px + stride / np.sqrt(12.0)) ** 2
    usable = known[:, half - 2 : half].any(axis=1) & known[:, half : half + 2].any(axis=1)
    usable &= var < (cfg.max_line_sigma_px * max(stride, 1.0)) ** 2
    return mu, var, usable


def _near_score(p: np.ndarray, offs: np.ndarray, within: float) -> np.ndarray:
    """(N,) mean of P(object) inside and P(background) outside within `within` px (nan where a
    side has no information)."""
    known = ~np.isnan(p)
    pz = np.where(known, p, 0.0)
    inside = known & ((offs < 0) & (offs >= -within))[None, :]
    outside = known & ((offs > 0) & (offs <= within))[None, :]
    ni, no = inside.sum(axis=1), outside.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        si = (pz * inside).sum(axis=1) / ni
        so = ((1.0 - pz) * outside).sum(axis=1) / no
    return 0.5 * (si + so)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (N, 3) arrays (`np.cross` without its axis handling)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _jacobian(
    R_co: np.ndarray,
    K: np.ndarray,
    cam: np.ndarray,
    P: np.ndarray,
    n: np.ndarray,
    X: np.ndarray,
) -> np.ndarray:
    """(N, 6) d(n . uv) / d(omega, v) for object-frame perturbations exp(omega, v) of the
    contour points P (R_co: (N, 3, 3) their cameras' rotations, X = their camera-frame
    positions, `cam` real camera index)."""
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    fx, fy = K[cam, 0, 0], K[cam, 1, 1]
    a = np.stack(
        [n[:, 0] * fx / z, n[:, 1] * fy / z, -(n[:, 0] * fx * x + n[:, 1] * fy * y) / (z * z)],
        axis=1,
    )
    b = np.einsum("nji,nj->ni", R_co, a)  # R_co^T a
    return np.concatenate([_cross(P, b), b], axis=1)


@dataclass
class _Depth:
    ci: np.ndarray  # (M,) virtual camera index
    Q: np.ndarray  # (M, 3) object-frame surface points used
    QN: np.ndarray  # (M, 3) their object-frame normals
    q: np.ndarray  # (M, 3) measured points, camera frame
    X: np.ndarray  # (M, 3) the surface points, camera frame (at the round's start)
    J: np.ndarray  # (M, 6) d(residual) / d(omega, v): (Q x QN, QN)
    # per track (K,), at `figure_depth_tol_mm`: points with a measured, unoccluded depth; of
    # those, measured behind the model; within the tolerance
    n_seen: np.ndarray
    n_behind: np.ndarray
    n_agree: np.ndarray


def _depth_points(
    models: Sequence[SparseModel],
    fs: FrameStack,
    tin: TrackInputs,
    T_co: np.ndarray,
    views: np.ndarray,
    tol_mm: float,
    cfg: SparseTrackConfig,
    cache: dict[tuple[bool, int, bytes], tuple[np.ndarray, np.ndarray]] | None = None,
) -> _Depth:
    assert fs.depth is not None
    C = len(fs.cam_ids)
    use = np.ones(len(views), bool)
    ci, rows = _model_rows(models, views, use, cfg.max_points, True, cache)
    cam = ci % C
    Q, QN = rows[:, :3], rows[:, 3:]
    X = _to_cam(T_co, ci, Q)
    uv = _project(fs.K, cam, X)
    xi, yi = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    w, h = fs.size[cam, 0], fs.size[cam, 1]
    ok = (X[:, 2] > 1e-3) & (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    xi, yi = np.clip(xi, 0, w - 1), np.clip(yi, 0, h - 1)
    d = np.where(ok, _gather(fs.depth, ci, C, yi * w + xi, 0.0), 0.0)
    z = X[:, 2]
    has = d > 0
    occluded = has & (d < z - tol_mm)
    # the figures' own tolerance (acceptance), independent of the solver's outlier distance
    ftol = cfg.figure_depth_tol_mm
    f_occluded = has & (d < z - ftol)
    if tin.occluder_z is not None:
        oz, cell = tin.occluder_z, tin.occluder_cell
        zo = oz[
            ci, np.minimum(yi // cell, oz.shape[1] - 1), np.minimum(xi // cell, oz.shape[2] - 1)
        ]
        occluded |= has & (zo < z - 0.5 * cfg.occlusion_mm)
        f_occluded |= has & (zo < z - 0.5 * cfg.occlusion_mm)
    behind = has & ~occluded & (d > z + tol_mm)
    use = has & ~occluded & ~behind
    f_seen = has & ~f_occluded
    f_behind = f_seen & (d > z + ftol)
    k = fs.K[cam]
    qx = (xi - k[:, 0, 2]) / k[:, 0, 0] * d
    qy = (yi - k[:, 1, 2]) / k[:, 1, 1] * d
    q = np.stack([qx, qy, d], axis=1)
    inst = ci // C
    Qu, QNu = Q[use], QN[use]
    return _Depth(
        ci[use],
        Qu,
        QNu,
        q[use],
        X[use],
        np.concatenate([_cross(Qu, QNu), QNu], axis=1),
        np.bincount(inst[f_seen], minlength=len(models)),
        np.bincount(inst[f_behind], minlength=len(models)),
        np.bincount(inst[f_seen & ~f_behind], minlength=len(models)),
    )


def _camera_poses(fs: FrameStack, T: np.ndarray) -> np.ndarray:
    """(C, 4, 4) T_cam_from_obj of one pose (4, 4), or (K C, 4, 4) of K poses (K, 4, 4)."""
    if T.ndim == 2:
        return fs.T_cam_from_world @ T
    return (fs.T_cam_from_world[None] @ T[:, None]).reshape(-1, 4, 4)


def _accumulate(
    H: np.ndarray, g: np.ndarray, bounds: np.ndarray, J: np.ndarray, w: np.ndarray, r: np.ndarray
) -> None:
    """H[k] += J_k^T W J_k, g[k] -= J_k^T W r_k over the rows bounds[k]:bounds[k + 1]."""
    Jw = J * w[:, None]
    for k in range(len(H)):
        a, b = bounds[k], bounds[k + 1]
        if b > a:
            H[k] += Jw[a:b].T @ J[a:b]
            g[k] -= Jw[a:b].T @ r[a:b]


def _se3_steps(delta: np.ndarray) -> np.ndarray:
    """(A, 4, 4) transforms of (A, 6) steps (omega rad, v mm): Rodrigues' rotation of omega
    (`rotation_exp` without scipy's per-call cost, 8 calls per step), translation v."""
    w = delta[:, :3]
    theta = np.linalg.norm(w, axis=1)
    small = theta < 1e-12
    a = np.where(small, 1.0, np.sin(theta) / np.where(small, 1.0, theta))
    b = np.where(small, 0.5, (1.0 - np.cos(theta)) / np.where(small, 1.0, theta) ** 2)
    W = np.zeros((len(w), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    out = np.zeros((len(w), 4, 4))
    out[:, :3, :3] = np.eye(3) + a[:, None, None] * W + b[:, None, None] * (W @ W)
    out[:, :3, 3] = delta[:, 3:]
    out[:, 3, 3] = 1.0
    return out


def _normal_equations(
    fs: FrameStack,
    T: np.ndarray,
    c: _Contour,
    mu: np.ndarray,
    w_line: np.ndarray,
    lb: np.ndarray,
    dep: _Depth | None,
    db: np.ndarray,
    wd: float,
    fresh: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Per track (K, 6, 6) / (K, 6) Gauss-Newton system at the poses `T` (K, 4, 4): the
    lines' region residuals (weights `w_line`, rows of track k: lb[k]:lb[k + 1]) and the
    depth points' point-to-plane residuals (weight `wd`, Huber at 2 sigma; rows db[k]:...).
    `fresh`: `T` are the poses `c` and `dep` were projected at (their camera points hold)."""
    K = len(T)
    T_co = _camera_poses(fs, T)
    H = np.zeros((K, 6, 6))
    g = np.zeros((K, 6))
    if len(c.P):
        R = T_co[c.ci, :3, :3]
        if fresh:
            X, r = c.X, -mu
        else:
            X = np.einsum("nij,nj->ni", R, c.P) + T_co[c.ci, :3, 3]
            r = np.sum((_project(fs.K, c.cam, X) - c.uv) * c.n, axis=1) - mu
        J = _jacobian(R, fs.K, c.cam, c.P, c.n, X)
        _accumulate(H, g, lb, J, w_line, r)
    if dep is not None and len(dep.Q):
        R = T_co[dep.ci, :3, :3]
        X = dep.X if fresh else np.einsum("nij,nj->ni", R, dep.Q) + T_co[dep.ci, :3, 3]
        nc = np.einsum("nij,nj->ni", R, dep.QN)
        r = np.sum(nc * (X - dep.q), axis=1)
        a = np.abs(r) * np.sqrt(wd)
        w = wd * np.where(a > 2.0, 2.0 / np.maximum(a, 1e-9), 1.0)
        _accumulate(H, g, db, dep.J, w, r)
    return H, g


def track_sparse(
    model: SparseModel,
    fs: FrameStack,
    tin: TrackInputs,
    T_world_from_obj: np.ndarray,
    config: SparseTrackConfig,
    bins: int,
    history: list[np.ndarray] | None = None,
) -> SparseTrackResult:
    """Refine `T_world_from_obj` ((4, 4) mm) against the frame (see the module docstring);
    `history`, when given, receives the pose after every Gauss-Newton step."""
    return track_sparse_many([model], fs, [tin], [T_world_from_obj], config, bins, history)[0]


def track_sparse_many(
    models: Sequence[SparseModel],
    fs: FrameStack,
    tins: Sequence[TrackInputs],
    T_world_from_obj: Sequence[np.ndarray],
    config: SparseTrackConfig,
    bins: int,
    history: list[np.ndarray] | None = None,
) -> list[SparseTrackResult]:
    """`track_sparse` for K tracks at once: every array op runs once over all tracks' lines
    and points (track k's camera c is virtual camera k C + c), each track keeps its own 6-DoF
    system; the same result per track as K separate calls. `history` receives the first
    track's pose after every step."""
    cfg = config
    K, C = len(models), len(fs.cam_ids)
    if not (len(tins) == len(T_world_from_obj) == K) or K == 0:
        raise ValueError("models, tins and T_world_from_obj must have one (same) length >= 1")
    tin = _stack_inputs(tins, fs)
    T = np.stack([np.asarray(t, np.float64) for t in T_world_from_obj]).copy()
    damp = np.diag([cfg.damping_rot] * 3 + [cfg.damping_trans] * 3)
    last: tuple[_Contour, np.ndarray, np.ndarray] | None = None
    last_depth: _Depth | None = None
    learn: tuple[_Contour, np.ndarray, np.ndarray, np.ndarray] | None = None
    n_proj = np.zeros(K, np.int64)
    ks = np.arange(K + 1)
    rows: dict[tuple[bool, int, bytes], tuple[np.ndarray, np.ndarray]] = {}
    for i_round, rnd in enumerate(cfg.rounds):
        final = i_round == len(cfg.rounds) - 1
        offs = _sample_offsets(rnd.stride_px, rnd.half_samples)
        T_co = _camera_poses(fs, T)
        views = _views_many(models, T_co)
        c = _contour(models, fs, T_co, views, tin.has_colour, cfg.max_lines, rows)
        n_proj = np.bincount(c.ci // C, minlength=K)
        p, b = _line_samples(fs, tin, c, offs, cfg, bins)
        mu, var, usable = _posterior(p, rnd.stride_px, rnd.half_samples, cfg)
        if final:
            learn = (c, p, b, offs)
        c = c.take(usable)
        mu, w_line = mu[usable], 1.0 / var[usable]
        lb = np.searchsorted(c.ci // C, ks)
        if final:
            last = (c, mu, _near_score(p[usable], offs, max(cfg.score_px, rnd.stride_px)))
        dep, db = None, ks
        if fs.depth is not None:
            dep = _depth_points(models, fs, tin, T_co, views, rnd.depth_tol_mm, cfg, rows)
            last_depth = dep
            db = np.searchsorted(dep.ci // C, ks)
        # coarse rounds trust depth less: projective associations are loose there
        wd = 1.0 / max(cfg.depth_sigma_mm, cfg.depth_sigma_frac * rnd.depth_tol_mm) ** 2
        for i_step in range(rnd.steps):
            H, g = _normal_equations(fs, T, c, mu, w_line, lb, dep, db, wd, i_step == 0)
            active = np.any(H.reshape(K, -1) != 0, axis=1)
            if not active.any():
                break
            try:
                delta = np.linalg.solve(H[active] + damp, g[active][..., None])[..., 0]
            except np.linalg.LinAlgError:
                break
            T[active] = T[active] @ _se3_steps(delta)
            if history is not None:
                history.append(T[0].copy())
    out = []
    for k in range(K):
        lk = None
        if last is not None:
            sel = last[0].ci // C == k
            lk = (last[0].take(sel), last[1][sel], last[2][sel])
        dk = None
        if last_depth is not None:
            sel = last_depth.ci // C == k
            dk = (
                int(np.count_nonzero(sel)),
                int(last_depth.n_seen[k]),
                int(last_depth.n_behind[k]),
            )
        res = _figures(T[k], fs, lk, dk, int(n_proj[k]))
        if learn is not None:
            lc, lp, lbins, loffs = learn
            sel = lc.ci // C == k
            res.samples = _learn_samples(lc.take(sel), lp[sel], lbins[sel], loffs)
        out.append(res)
    return out


def _figures(
    T: np.ndarray,
    fs: FrameStack,
    last: tuple[_Contour, np.ndarray, np.ndarray] | None,
    dep: tuple[int, int, int] | None,
    n_proj: int,
) -> SparseTrackResult:
    """One track's figures (`dep`: its depth points agreeing, seen and behind, or None)."""
    per_view: dict[int, float] = {}
    region, n_lines, resid = 0.0, 0, float("nan")
    if last is not None and len(last[0].P):
        c, mu, score = last
        fin = np.isfinite(score)
        n_lines = len(c.P)
        region = float(score[fin].mean()) if fin.any() else 0.0
        resid = float(np.median(np.abs(mu)))
        for k in np.unique(c.cam):
            s = score[(c.cam == k) & fin]
            per_view[fs.cam_ids[int(k)]] = float(s.mean()) if s.size else float("nan")
    n_agree, n_d, n_behind = (0, 0, 0) if dep is None else dep
    return SparseTrackResult(
        T_world_from_obj=T,
        region_score=region,
        line_fraction=n_lines / n_proj if n_proj else 0.0,
        n_lines=n_lines,
        residual_px=resid,
        depth_agree=n_agree / n_d if dep is not None and n_d else float("nan"),
        see_through=n_behind / n_d if dep is not None and n_d else float("nan"),
        n_depth=n_d,
        n_views=len(per_view),
        per_view_score=per_view,
    )


def occluder_maps(
    models: Sequence[SparseModel],
    fs: FrameStack,
    poses: Sequence[np.ndarray],
    cell: int,
) -> list[np.ndarray | None]:
    """Per track k: (C, h, w) float32 nearest depth of all *other* tracks per cell of `cell`
    pixels (their nearest viewpoints' surface and contour points at `poses`, splatted and
    dilated by one cell; inf = none), or None when there is no other track."""
    if len(models) == 1:
        return [None]
    C = len(fs.cam_ids)
    W, H = fs.max_size
    h, w = -(-H // cell), -(-W // cell)
    own = []
    for m, T in zip(models, poses, strict=True):
        T_co = _camera_poses(fs, T)
        views = _view_indices(m, T_co)
        pts, cis = [], []
        for xyz, val in ((m.surface_xyz, m.surface_valid), (m.contour_xyz, m.contour_valid)):
            v = val[views]
            cis.append(np.nonzero(v)[0])
            pts.append(xyz[views][v].astype(np.float64))
        ci, P = np.concatenate(cis), np.concatenate(pts)
        X = _to_cam(T_co, ci, P)
        uv = _project(fs.K, ci, X)
        cx, cy = (
            np.floor(uv[:, 0] / cell).astype(np.int64),
            np.floor(uv[:, 1] / cell).astype(np.int64),
        )
        ok = (X[:, 2] > 1e-3) & (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
        z = np.full((C, h, w), np.inf, np.float32)
        np.minimum.at(z, (ci[ok], cy[ok], cx[ok]), X[ok, 2].astype(np.float32))
        for k in range(C):
            z[k] = cv2.erode(z[k], np.ones((3, 3), np.uint8))
        own.append(z)
    out: list[np.ndarray | None] = []
    for k in range(len(models)):
        others = [own[j] for j in range(len(models)) if j != k]
        out.append(np.minimum.reduce(others) if others else None)
    return out


def learn_histograms(
    model: SparseModel,
    fs: FrameStack,
    tin: TrackInputs,
    T_world_from_obj: np.ndarray,
    bins: int,
    cfg: SparseTrackConfig,
    masks: Sequence[np.ndarray | None] | None = None,
    reach_px: int = 8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per camera (C, B) normalised colour histograms of the object (line samples inside,
    within the model's object extent) and of the background (outside, within its background
    extent) at a pose, occluded samples left out; with `masks` (per camera (H, W) bool or
    None) only pixels they agree with. Returns (fg, bg, ok (C,) bool: enough pixels)."""
    T_co = _camera_poses(fs, T_world_from_obj)
    views = _view_indices(model, T_co)
    C = len(fs.cam_ids)
    c = _contour([model], fs, T_co, views, np.ones(C, bool), cfg.max_lines)
    offs = _sample_offsets(1.0, reach_px)
    p, b = _line_samples(fs, tin, c, offs, cfg, bins)
    ls = _learn_samples(c, p, b, offs)
    inside, outside = ls.inside.copy(), ls.outside.copy()
    if masks is not None and any(m is not None for m in masks):
        pts = c.uv[:, None, :] + offs[None, :, None] * c.n[:, None, :]
        x = np.rint(pts[..., 0]).astype(np.int64)
        y = np.rint(pts[..., 1]).astype(np.int64)
        for k, m in enumerate(masks):
            if m is None:
                continue
            sel = c.ci == k
            xs = np.clip(x[sel], 0, m.shape[1] - 1)
            ys = np.clip(y[sel], 0, m.shape[0] - 1)
            mm = m[ys, xs]
            inside[sel] &= mm
            outside[sel] &= ~mm
    return histograms(LineSamples(c.ci, b, inside, outside), C, bins)


def coarse_translation(
    model: SparseModel,
    fs: FrameStack,
    tin: TrackInputs,
    T_world_from_obj: np.ndarray,
    bins: int,
    radius_px: int = 32,
    step_px: int = 2,
) -> np.ndarray | None:
    """A translated `T_world_from_obj` ((4, 4) mm) that best lays the model's silhouette on
    the object-coloured pixels, for starts beyond the correspondence lines' reach (a thin
    instrument that moved more than its width): per camera, the projected surface points
    (a sparse silhouette) are matched over shifts within `radius_px` against the colour
    log-odds (`cv2.matchTemplate` on a `step_px` grid); the shifts of all cameras give one
    world translation (least squares on the projected centre). None when fewer than two
    cameras give a clear peak."""
    T_co = _camera_poses(fs, T_world_from_obj)
    views = _view_indices(model, T_co)
    s = step_px
    rows, rhs, wts = [], [], []
    pc = np.clip(tin.p_object, 0.05, 0.95)
    logodds_of_bin = np.log(pc / (1.0 - pc)).astype(np.float32)
    for k in range(len(fs.cam_ids)):
        if not tin.has_colour[k]:
            continue
        v = views[k]
        P = model.surface_xyz[v][model.surface_valid[v]].astype(np.float64)
        if len(P) < 10:
            continue
        R, t = T_co[k, :3, :3], T_co[k, :3, 3]
        X = P @ R.T + t
        if np.any(X[:, 2] <= 1e-3):
            continue
        ci = np.full(len(P), k)
        uv = _project(fs.K, ci, X)
        W, H = int(fs.size[k, 0]), int(fs.size[k, 1])
        lo = np.floor(uv.min(axis=0)).astype(int)
        hi = np.ceil(uv.max(axis=0)).astype(int) + 1
        x0, y0 = lo[0] - radius_px, lo[1] - radius_px
        x1, y1 = hi[0] + radius_px, hi[1] + radius_px
        if x0 < 0 or y0 < 0 or x1 > W or y1 > H:
            continue  # near the border: a shifted template would leave the image
        logodds = logodds_of_bin[k][colour_bins(fs.rgb[k][y0:y1:s, x0:x1:s], bins)]
        th, tw = -(-(hi[1] - lo[1]) // s), -(-(hi[0] - lo[0]) // s)
        tmpl = np.zeros((th, tw), np.float32)
        tx = np.clip(((uv[:, 0] - lo[0]) / s).astype(int), 0, tw - 1)
        ty = np.clip(((uv[:, 1] - lo[1]) / s).astype(int), 0, th - 1)
        tmpl[ty, tx] = 1.0
        tmpl = cv2.dilate(tmpl, np.ones((3, 3), np.uint8))
        if logodds.shape[0] < th or logodds.shape[1] < tw:
            continue
        resp = cv2.matchTemplate(logodds, tmpl, cv2.TM_CCORR)
        _, best, _, (bx, by) = cv2.minMaxLoc(resp)
        mean, std = cv2.meanStdDev(resp)
        spread = float(std[0, 0])
        cy, cx = (resp.shape[0] - 1) / 2, (resp.shape[1] - 1) / 2
        peak = (best - float(mean[0, 0])) / spread if spread > 0 else 0.0
        if peak < 2.0:
            continue
        du, dv = (bx - cx) * s, (by - cy) * s
        # d(uv of the object centre) / d(world translation)
        Xc = R @ model.center + t
        fx, fy = fs.K[k, 0, 0], fs.K[k, 1, 1]
        Jp = np.array(
            [[fx / Xc[2], 0, -fx * Xc[0] / Xc[2] ** 2], [0, fy / Xc[2], -fy * Xc[1] / Xc[2] ** 2]]
        )
        rows.append(Jp @ fs.T_cam_from_world[k, :3, :3])
        rhs.append([du, dv])
        wts.append(peak)
    if len(rows) < 2:
        return None
    A = np.concatenate([r * np.sqrt(w) for r, w in zip(rows, wts, strict=True)])
    b = np.concatenate([np.asarray(v) * np.sqrt(w) for v, w in zip(rhs, wts, strict=True)])
    dt = np.linalg.solve(A.T @ A + 1e-6 * np.eye(3), A.T @ b)
    out = np.asarray(T_world_from_obj, np.float64).copy()
    out[:3, 3] += dt
    return out
