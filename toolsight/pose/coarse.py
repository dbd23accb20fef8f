"""Multi-view coarse pose of one 3D instance (docs/architecture.md step 5).

Rotation hypotheses from an icosphere (42 x 6 = 252 by default), deduplicated under the
instrument's symmetries, placed at the instance centre (world frame; with `recenter`, at the
point triangulated from the masks' centroids, since bbox-centre rays miss the object centre).
A backend chosen by name (`toolsight.pose.backends`) then works on them:

1. pre-score every hypothesis in every view cheaply (when the backend can), keep the best
   `top_k` and improve them by a pattern search on that score (`local_search`); merge seeds
   that reached the same pose and keep `refine_k`;
2. `iterations` times: refine every hypothesis in each view's camera frame, map back to the
   world and make the views agree - SVD rotation averaging + weighted mean translation, or
   information-weighted averaging when the backend reports per-view information matrices
   (each view then decides only what it observes);
3. score all (hypothesis, view) pairs of up to `score_k` mutually different candidates in one
   backend call, average per hypothesis; the best wins, and the margin to the best candidate
   that differs from it modulo symmetry is reported.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from toolsight.config_checks import check_at_least, check_choice, check_positive
from toolsight.geometry.rotations import average_rotations
from toolsight.geometry.se3 import rotation_exp, rotation_log
from toolsight.instruments.instrument import Instrument
from toolsight.pose.axis_center import AxisCenterConfig, axis_line_center
from toolsight.pose.backends import (
    CoarseBackend,
    CoarseSession,
    RefineOutput,
    SessionInputs,
    check_coarse_backend,
    create_coarse_backend,
)
from toolsight.pose.hypotheses import (
    pose_hypotheses_world,
    rotation_hypotheses_dedup,
    symmetric_angle_matrix_deg,
)
from toolsight.pose.types import PoseView
from toolsight.render.base import Renderer

_FUSIONS = ("information", "svd")


@dataclass(frozen=True)
class CoarsePoseConfig:
    """Coarse-pose settings.

    Attributes:
        n_views: icosphere viewing directions of the rotation hypotheses (12, 42, 162, ...).
        n_inplane: in-plane rotations per direction.
        dedup_deg: hypotheses closer than this modulo symmetry are merged (0 = keep all).
        symmetry_step: discretisation of continuous symmetries for deduplication and the
            runner-up test (`Instrument.symmetries(max_step)`).
        backend: backend name (`toolsight.pose.backends.available_coarse_backends()`).
        iterations: refine-in-every-view / fuse rounds.
        top_k: best pre-scored hypotheses that seed the local search (0 = all).
        refine_k: most hypotheses refined per view after the search (0 = all), taken best
            first among poses that differ by `merge_deg` (modulo symmetry) or
            `merge_frac` * diameter.
        search_steps_deg, search_steps_mm: rounds of the pattern search on the pre-score
            (`local_search`): rotation and translation steps per round.
        score_k: distinct refined hypotheses passed to the final multi-view score (0 = all).
        recenter: move each hypothesis so that the model's centroid sits at the point
            triangulated from the masks' centroids (and masked depth), instead of the
            association's centre (bbox-centre rays miss the object centre by 10-20 mm).
        axis_center: with `recenter`, for thin straight instruments seen in 2 views (up to
            `axis_center.max_views`), the point on the 3D axis line spanned by the masks'
            long axes (or, where those planes are nearly parallel, by the pooled masked
            depth) that the visible extents allow (`toolsight.pose.axis_center`; None = off)
        backend_kwargs: extra keyword arguments per backend name for `create_coarse_backend`
            (e.g. {"foundationpose": {"models_dir": "models"}}).
            replaces the mask-centroid point when the two differ by more than `switch_frac`
            * diameter: centroids of partially occluded masks are images of different 3D
            points (a half-occluded scalpel seen in 2 views: 25-48 mm off, the axis-line
            point 7-11 mm).
        fusion: "information" (views weighted by the backend's per-view information matrices,
            falls back to "svd" when a backend reports none) or "svd" (SVD rotation averaging +
            weighted mean translation).
        runner_up_deg: a hypothesis counts as different from the best when its rotation is
            at least this far from it modulo symmetry (or its translation differs by more than
            a tenth of the diameter).
        min_mask_px: views whose mask has fewer pixels are ignored.
        model_points: surface points used for centring (deterministic sample).
    """

    n_views: int = 42
    n_inplane: int = 6
    dedup_deg: float = 10.0
    symmetry_step: float = 0.04
    backend: str = "classical"
    iterations: int = 3
    top_k: int = 10
    refine_k: int = 6
    merge_deg: float = 5.0
    merge_frac: float = 0.05
    score_k: int = 3
    recenter: bool = True
    axis_center: AxisCenterConfig | None = field(default_factory=AxisCenterConfig)
    backend_kwargs: dict[str, dict[str, object]] = field(default_factory=dict)
    fusion: str = "information"
    search_steps_deg: tuple[float, ...] = (16.0, 8.0, 8.0, 4.0, 4.0)
    search_steps_mm: tuple[float, ...] = (0.0, 4.0, 0.0, 2.0, 0.0)
    runner_up_deg: float = 15.0
    min_mask_px: int = 10
    model_points: int = 500

    def __post_init__(self) -> None:
        check_at_least(self, 1, "n_inplane")
        check_at_least(self, 0, "iterations", "top_k", "refine_k", "score_k")
        check_choice(self, "fusion", _FUSIONS)
        check_at_least(self, 0, "dedup_deg", "runner_up_deg")
        check_positive(self, "symmetry_step")
        if len(self.search_steps_deg) != len(self.search_steps_mm):
            raise ValueError("search_steps_deg and search_steps_mm must have the same length")
        check_at_least(self, 1, "model_points")


@dataclass
class CoarsePoseResult:
    """Coarse pose of one instance.

    Attributes:
        T_world_from_obj: (4, 4) float64, mm, the best hypothesis.
        score: its final multi-view score (mean over views; backend scale, higher is better).
        runner_up_margin: score minus the score of the best hypothesis that differs from it
            modulo symmetry (= score when no scored hypothesis differs).
        n_hypotheses: rotation hypotheses after symmetry deduplication.
        per_view_scores: cam_id -> final score of the best hypothesis in that view.
        T_cam_from_obj: cam_id -> (4, 4) the best pose in that camera's frame.
        candidates_T_world_from_obj: (C, 4, 4) scored candidates, best first.
        candidate_scores: (C,) their scores.
        timings_s: stage -> seconds ("prepare", "prescore", "refine", "score", "total").
        cam_ids: the views used (views with too small masks are dropped).
    """

    T_world_from_obj: np.ndarray
    score: float
    runner_up_margin: float
    n_hypotheses: int
    per_view_scores: dict[int, float]
    T_cam_from_obj: dict[int, np.ndarray]
    candidates_T_world_from_obj: np.ndarray
    candidate_scores: np.ndarray
    timings_s: dict[str, float] = field(default_factory=dict)
    cam_ids: list[int] = field(default_factory=list)


def fuse_view_estimates(
    T_world_from_obj: np.ndarray,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Make per-view estimates agree: SVD rotation averaging + weighted mean translation.

    Args:
        T_world_from_obj: (N, V, 4, 4) per-view estimates of N hypotheses, mm.
        weights: (N, V) non-negative weights or None (equal).
    Returns:
        (N, 4, 4) fused poses.
    """
    T = np.asarray(T_world_from_obj, dtype=np.float64)
    if T.ndim != 4 or T.shape[2:] != (4, 4):
        raise ValueError(f"T_world_from_obj must have shape (N, V, 4, 4), got {T.shape}")
    n, V = T.shape[:2]
    w = np.ones((n, V)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (n, V) or np.any(w < 0):
        raise ValueError(f"weights must be non-negative with shape {(n, V)}, got {w.shape}")
    w = np.where(w.sum(axis=1, keepdims=True) > 0, w, 1.0)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = average_rotations(T[:, :, :3, :3], w)
    out[:, :3, 3] = np.einsum("nv,nvi->ni", w, T[:, :, :3, 3]) / w.sum(axis=1, keepdims=True)
    return out


def fuse_view_estimates_information(
    T_ref: np.ndarray,
    T_world_from_obj: np.ndarray,
    information: np.ndarray,
    R_world_from_cam: np.ndarray,
) -> np.ndarray:
    """Information-weighted fusion of per-view estimates around a reference pose.

    Each view's estimate is expressed as a perturbation of `T_ref` (rotation vector about the
    object origin in world axes, translation in mm) and the perturbations are averaged with
    the views' information matrices (their Gauss-Newton matrices rotated to world axes):
    delta = (sum_v H_v)^-1 sum_v H_v delta_v. With equal isotropic information this is the
    plain mean (what SVD averaging gives to first order); with anisotropic information each
    view decides only what it observes (a silhouette barely constrains depth along its ray).

    Args:
        T_ref: (N, 4, 4) current world poses.
        T_world_from_obj: (N, V, 4, 4) per-view refined poses in the world frame.
        information: (N, V, 6, 6) per-view information in each camera's frame.
        R_world_from_cam: (V, 3, 3) camera orientations.
    Returns:
        (N, 4, 4) fused poses.
    """
    T0 = np.asarray(T_ref, dtype=np.float64)
    T = np.asarray(T_world_from_obj, dtype=np.float64)
    Hc = np.asarray(information, dtype=np.float64)
    n, V = T.shape[:2]
    R_rel = np.einsum("nvij,nkj->nvik", T[:, :, :3, :3], T0[:, :3, :3])  # R_v R_0^T
    dw = rotation_log(R_rel)  # (n, V, 3) world axes
    dt = T[:, :, :3, 3] - T0[:, None, :3, 3]
    delta = np.concatenate([dw, dt], axis=-1)  # (n, V, 6)
    # camera perturbation xi_c = blockdiag(R_cw, R_cw) xi_w -> H_w = A^T H_c A
    A = np.zeros((V, 6, 6))
    R_cw = np.swapaxes(np.asarray(R_world_from_cam, dtype=np.float64), 1, 2)
    A[:, :3, :3] = R_cw
    A[:, 3:, 3:] = R_cw
    Hw = np.matmul(np.matmul(np.swapaxes(A, 1, 2)[None], Hc), A[None])
    Hs = Hw.sum(axis=1)
    scale = np.maximum(np.einsum("nii->n", Hs) / 6.0, 1e-12)
    Hs = Hs + 1e-6 * scale[:, None, None] * np.eye(6)
    b = np.einsum("nvij,nvj->ni", Hw, delta)
    d = np.linalg.solve(Hs, b[..., None])[..., 0]
    out = T0.copy()
    out[:, :3, :3] = np.einsum("nij,njk->nik", rotation_exp(d[:, :3]), T0[:, :3, :3])
    out[:, :3, 3] = T0[:, :3, 3] + d[:, 3:]
    return out


def local_search(
    prescore: Callable[[np.ndarray], np.ndarray],
    T_world_from_obj: np.ndarray,
    centroid: np.ndarray,
    steps_deg: Sequence[float],
    step_mm: Sequence[float],
    scores: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Pattern search on a cheap multi-view score, one round per entry of `steps_deg`.

    Every round tries, for each pose, rotations by +-step about the three object axes (about
    the model centroid, so the projected centre stays put) and translations by +-step_mm along
    the three world axes, and moves each pose to its best neighbour when that scores higher.

    Args:
        prescore: (N, 4, 4) world poses -> (N,) scores, higher is better.
        T_world_from_obj: (N, 4, 4) start poses, mm.
        centroid: (3,) rotation centre in the object frame, mm.
        steps_deg, step_mm: rotation (deg) and translation (mm) step of each round.
        scores: (N,) scores of the start poses when already known.
    Returns:
        ((N, 4, 4) improved poses, (N,) their scores).
    """
    T = np.array(T_world_from_obj, dtype=np.float64)
    n = len(T)
    s = prescore(T) if scores is None else np.asarray(scores, dtype=np.float64).copy()
    c = np.asarray(centroid, dtype=np.float64)
    eye = np.eye(3)
    for deg, mm in zip(steps_deg, step_mm, strict=True):
        moves = []
        if deg > 0:
            dR = rotation_exp(np.concatenate([eye, -eye]) * np.radians(deg))  # (6, 3, 3)
            R_new = np.matmul(T[:, None, :3, :3], dR[None])  # (n, 6, 3, 3) object-axis turns
            Tn = np.tile(np.eye(4), (n, 6, 1, 1))
            Tn[..., :3, :3] = R_new
            # keep the centroid fixed: R c + t = R' c + t'
            Tn[..., :3, 3] = (T[:, None, :3, :3] @ c + T[:, None, :3, 3]) - R_new @ c
            moves.append(Tn)
        if mm > 0:
            Tn = np.repeat(T[:, None], 6, axis=1)
            Tn[..., :3, 3] += np.concatenate([eye, -eye])[None] * mm
            moves.append(Tn)
        if not moves:
            continue
        cand = np.concatenate(moves, axis=1)  # (n, m, 4, 4)
        m = cand.shape[1]
        sc = prescore(cand.reshape(-1, 4, 4)).reshape(n, m)
        j = np.argmax(sc, axis=1)
        better = sc[np.arange(n), j] > s
        T[better] = cand[np.arange(n), j][better]
        s = np.where(better, sc[np.arange(n), j], s)
    return T, s


def _check_views(views: Sequence[PoseView], min_px: int) -> list[PoseView]:
    if len(views) == 0:
        raise ValueError("views must contain at least one PoseView")
    used = []
    for v in views:
        m = np.asarray(v.mask)
        if m.shape != (v.camera.height, v.camera.width):
            raise ValueError(
                f"view {v.cam_id}: mask shape {m.shape} != image size "
                f"{(v.camera.height, v.camera.width)}"
            )
        if v.depth is not None and np.asarray(v.depth).shape != m.shape:
            raise ValueError(
                f"view {v.cam_id}: depth shape {np.asarray(v.depth).shape} != {m.shape}"
            )
        if int(np.count_nonzero(m)) >= min_px:
            used.append(v)
    if not used:
        raise ValueError(
            f"no view has a mask with at least {min_px} pixels (views: {[v.cam_id for v in views]})"
        )
    return used


def _touches_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def _triangulate_mask_centroids(
    views: Sequence[PoseView], x0: np.ndarray, use_depth: bool
) -> np.ndarray | None:
    """3D point (3,) mm whose projections best match the masks' centroids (plus, with depth,
    whose camera depths match the masked depths' medians); Gauss-Newton from `x0`."""
    rows: list[tuple[PoseView, np.ndarray, float | None]] = []
    # a mask cut by the image border has a biased centroid: leave such views out if possible
    inside = [v for v in views if not _touches_border(np.asarray(v.mask, dtype=bool))]
    views = inside if len(inside) >= 2 else views
    for v in views:
        mask = np.asarray(v.mask, dtype=bool)
        mom = cv2.moments(mask.view(np.uint8), binaryImage=True)
        m = np.array([[mom["m10"] / mom["m00"], mom["m01"] / mom["m00"]]])
        z_med = None
        # the median depth sees the visible surface, not the centroid: use it only when the
        # masks alone cannot triangulate (one view)
        if use_depth and v.depth is not None and len(views) == 1:
            dz = np.asarray(v.depth)[mask]
            dz = dz[dz > 0]
            if dz.size >= 10:
                z_med = float(np.median(dz))
        rows.append((v, v.camera.undistort_points(m)[0], z_med))
    if len(rows) < 2 and rows[0][2] is None:
        return None
    X = np.asarray(x0, dtype=np.float64).copy()
    for _ in range(5):
        H = np.zeros((3, 3))
        g = np.zeros(3)
        for v, m, z_med in rows:
            K = v.camera.K
            R = v.camera.T_cam_from_world[:3, :3]
            Xc = R @ X + v.camera.T_cam_from_world[:3, 3]
            if Xc[2] <= 1.0:
                return None
            uv = K[:2, :2] @ (Xc[:2] / Xc[2]) + K[:2, 2]
            J = (
                np.array(
                    [
                        [K[0, 0] / Xc[2], 0.0, -K[0, 0] * Xc[0] / Xc[2] ** 2],
                        [0.0, K[1, 1] / Xc[2], -K[1, 1] * Xc[1] / Xc[2] ** 2],
                    ]
                )
                @ R
            )
            r = uv - m
            H += J.T @ J
            g += J.T @ r
            if z_med is not None:
                s = K[0, 0] / Xc[2]  # mm -> px
                Jz = s * R[2]
                H += 0.25 * np.outer(Jz, Jz)
                g += 0.25 * Jz * s * (Xc[2] - z_med)
        if np.linalg.cond(H) > 1e10:
            return None
        step = np.linalg.solve(H, -g)
        X = X + step
        if np.linalg.norm(step) < 1e-3:
            break
    return X


def _to_cams(T_cam_from_world: np.ndarray, T_world_from_obj: np.ndarray) -> np.ndarray:
    """(V, 4, 4) cameras and (n, 4, 4) poses -> (n, V, 4, 4) T_cam_from_obj."""
    return np.matmul(T_cam_from_world[None], T_world_from_obj[:, None])


class CoarsePoseEstimator:
    """Coarse-pose estimator holding the backend and per-instrument caches (hypotheses,
    centroids); one per thread, like the renderer it uses. `use_depth`: use depth where views
    have it (False: RGB / masks only; `PosePipeline` passes `PipelineConfig.use_depth`)."""

    def __init__(
        self,
        renderer: Renderer,
        config: CoarsePoseConfig | None = None,
        backend: CoarseBackend | None = None,
        *,
        use_depth: bool = True,
    ) -> None:
        self.renderer = renderer
        self.config = config or CoarsePoseConfig()
        self.use_depth = use_depth
        if backend is None:
            check_coarse_backend(self.config.backend)
        self._backend = backend
        self._cache: OrderedDict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = (
            OrderedDict()
        )

    @property
    def backend(self) -> CoarseBackend:
        """The coarse backend (`config.backend`), created on first use: a process that only
        refines coarse poses made elsewhere (the refinement service) never loads it, e.g. a
        FoundationPose backend configured for the coarse-pose service's GPU."""
        if self._backend is None:
            cfg = self.config
            self._backend = create_coarse_backend(
                cfg.backend, **cfg.backend_kwargs.get(cfg.backend, {})
            )
        return self._backend

    def prepare(self, instrument: Instrument) -> None:
        """Build the per-instrument caches now (deduplicated hypotheses; for the classical
        backend the model distance field, ~0.3-3 s), e.g. when a service starts."""
        self._instrument_data(instrument)
        model = getattr(self.backend, "model", None)
        if callable(model):
            model(instrument)

    def _instrument_data(
        self, instrument: Instrument
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(R_ref_from_obj hypotheses (M, 3, 3), symmetries (K, 4, 4), centroid (3,), model
        points (P, 3)), object frame, mm."""
        cfg = self.config
        key = instrument.mesh_hash
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        syms = instrument.symmetries(cfg.symmetry_step)
        R = rotation_hypotheses_dedup(cfg.n_views, cfg.n_inplane, syms, cfg.dedup_deg)
        pts = instrument.points(cfg.model_points, np.random.default_rng(0))
        data = (R, syms, pts.mean(axis=0), pts)
        self._cache[key] = data
        while len(self._cache) > 32:
            self._cache.popitem(last=False)
        return data

    def estimate(
        self,
        mesh_key: str,
        instrument: Instrument,
        views: Sequence[PoseView],
        center_world: np.ndarray,
    ) -> CoarsePoseResult:
        """Coarse pose of one instance; see `estimate_coarse_pose`."""
        cfg = self.config
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        used = _check_views(views, cfg.min_mask_px)
        c = np.asarray(center_world, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"center_world must be a finite (3,) vector, got {center_world}")
        R_hyp, syms, centroid, model_pts = self._instrument_data(instrument)
        T_cw = np.stack([v.camera.T_cam_from_world for v in used])  # (V, 4, 4)
        T_wc = np.linalg.inv(T_cw)
        T_hyp = pose_hypotheses_world(R_hyp, T_wc[0], c)
        if cfg.recenter:
            self._recenter(T_hyp, used, c, instrument, centroid, model_pts)
        session = self.backend.open_session(
            SessionInputs(self.renderer, mesh_key, instrument, used, self.use_depth)
        )
        t1 = time.perf_counter()
        timings["prepare"] = t1 - t_start
        pre = session.prescore(_to_cams(T_cw, T_hyp))
        T_cur = self._search(session, T_cw, T_hyp, pre, syms, centroid, instrument.diameter)
        t2 = time.perf_counter()
        timings["prescore"] = t2 - t1
        for _ in range(cfg.iterations):
            T_cur = self._refine_and_fuse(session, T_cw, T_wc, T_cur)
        t3 = time.perf_counter()
        timings["refine"] = t3 - t2
        T_cand, scores, scores_nv = self._score_candidates(
            session, T_cw, T_cur, pre is not None, syms, instrument.diameter
        )
        t4 = time.perf_counter()
        timings["score"] = t4 - t3
        different = self._different_from(T_cand[0], T_cand[1:], syms, instrument.diameter)
        runner = float(scores[1:][different].max()) if different.any() else 0.0
        best = T_cand[0]
        timings["total"] = time.perf_counter() - t_start
        return CoarsePoseResult(
            T_world_from_obj=best,
            score=float(scores[0]),
            runner_up_margin=float(scores[0]) - runner,
            n_hypotheses=len(R_hyp),
            per_view_scores={v.cam_id: float(scores_nv[0, i]) for i, v in enumerate(used)},
            T_cam_from_obj={v.cam_id: T_cw[i] @ best for i, v in enumerate(used)},
            candidates_T_world_from_obj=T_cand,
            candidate_scores=scores,
            timings_s=timings,
            cam_ids=[v.cam_id for v in used],
        )

    def _recenter(
        self,
        T_hyp: np.ndarray,
        used: Sequence[PoseView],
        c: np.ndarray,
        instrument: Instrument,
        centroid: np.ndarray,
        model_pts: np.ndarray,
    ) -> None:
        """Move the hypotheses' (N, 4, 4) model centroid, in place, to the triangulated mask
        centroids or the axis-line centre (`CoarsePoseConfig.recenter`, `axis_center`)."""
        cfg = self.config
        X = _triangulate_mask_centroids(used, c, self.use_depth)
        if cfg.axis_center is not None and 2 <= len(used) <= cfg.axis_center.max_views:
            x0 = c if X is None else X
            Xa = axis_line_center(used, model_pts, x0, cfg.axis_center, use_depth=self.use_depth)
            if Xa is not None and (
                X is None
                or np.linalg.norm(Xa - X) > cfg.axis_center.switch_frac * instrument.diameter
            ):
                X = Xa
        if X is not None and np.linalg.norm(X - c) <= instrument.diameter:
            T_hyp[:, :3, 3] = X[None] - np.einsum("nij,j->ni", T_hyp[:, :3, :3], centroid)

    def _search(
        self,
        session: CoarseSession,
        T_cw: np.ndarray,
        T_hyp: np.ndarray,
        pre: np.ndarray | None,
        syms: np.ndarray,
        centroid: np.ndarray,
        diameter: float,
    ) -> np.ndarray:
        """The hypotheses to refine: the `top_k` by prescore `pre` (N, V), then (with
        `search_steps_deg`) climbed by local search and merged modulo symmetry."""
        cfg = self.config
        if pre is not None and 0 < cfg.top_k < len(T_hyp):
            order = np.argsort(-pre.mean(axis=1), kind="stable")[: cfg.top_k]
        else:
            order = np.arange(len(T_hyp))
        T_cur = T_hyp[order]
        if pre is None or not cfg.search_steps_deg:
            return T_cur

        def cheap(Tw: np.ndarray) -> np.ndarray:
            p = session.prescore(_to_cams(T_cw, Tw))
            return np.zeros(len(Tw)) if p is None else p.mean(axis=1)

        T_cur, s_cur = local_search(
            cheap,
            T_cur,
            centroid,
            cfg.search_steps_deg,
            cfg.search_steps_mm,
            pre[order].mean(axis=1),
        )
        # seeds that climbed to the same pose are refined once
        order = np.argsort(-s_cur, kind="stable")
        keep = _distinct_poses(
            T_cur[order], syms, cfg.merge_deg, cfg.merge_frac * diameter, cfg.refine_k
        )
        return T_cur[order][keep]

    def _refine_and_fuse(
        self, session: CoarseSession, T_cw: np.ndarray, T_wc: np.ndarray, T_cur: np.ndarray
    ) -> np.ndarray:
        """One iteration: refine the poses T_cur (n, 4, 4) in every view, fuse the per-view
        estimates (`CoarsePoseConfig.fusion`)."""
        Tc = _to_cams(T_cw, T_cur)
        refine_all = getattr(session, "refine_all", None)  # optional batched form
        if callable(refine_all):
            outs: list[RefineOutput] = refine_all(Tc)
        else:
            outs = [session.refine(v, Tc[:, v]) for v in range(len(T_cw))]
        Tc_v = np.stack([o.T_cam_from_obj for o in outs], axis=1)  # (n, V, 4, 4)
        Tw_v = np.matmul(T_wc[None], Tc_v)
        infos = [o.information for o in outs]
        if self.config.fusion == "information" and all(i is not None for i in infos):
            H = np.stack([np.asarray(i) for i in infos], axis=1)
            return fuse_view_estimates_information(T_cur, Tw_v, H, T_wc[:, :3, :3])
        w = np.stack([np.ones(len(T_cur)) if o.weight is None else o.weight for o in outs], axis=1)
        return fuse_view_estimates(Tw_v, w)

    def _score_candidates(
        self,
        session: CoarseSession,
        T_cw: np.ndarray,
        T_cur: np.ndarray,
        prescored: bool,
        syms: np.ndarray,
        diameter: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distinct candidates (NMS modulo symmetry on the cheap score), best first: poses
        (C, 4, 4), mean scores (C,), per-view scores (C, V)."""
        cfg = self.config
        post = session.prescore(_to_cams(T_cw, T_cur)) if prescored else None
        if post is not None:
            order = np.argsort(-post.mean(axis=1), kind="stable")
        else:
            order = np.arange(len(T_cur))
        cand = _distinct_poses(T_cur[order], syms, cfg.runner_up_deg, 0.1 * diameter, cfg.score_k)
        T_cand = T_cur[order][cand]
        scores_nv = session.score(_to_cams(T_cw, T_cand))
        scores = scores_nv.mean(axis=1)
        best_order = np.argsort(-scores, kind="stable")
        return T_cand[best_order], scores[best_order], scores_nv[best_order]

    def _different_from(
        self, T: np.ndarray, others: np.ndarray, syms: np.ndarray, diameter: float
    ) -> np.ndarray:
        return _different(T, others, syms, self.config.runner_up_deg, 0.1 * diameter)


def _different(
    T: np.ndarray, others: np.ndarray, syms: np.ndarray, min_deg: float, min_mm: float
) -> np.ndarray:
    """(M,) bool: which of `others` (M, 4, 4) differ from T (4, 4) by at least `min_deg`
    modulo symmetry or by more than `min_mm` in translation."""
    if len(others) == 0:
        return np.zeros(0, dtype=bool)
    ang = symmetric_angle_matrix_deg(T[None, :3, :3], others[:, :3, :3], syms)[0]
    dt = np.linalg.norm(others[:, :3, 3] - T[:3, 3], axis=1)
    return (ang >= min_deg) | (dt > min_mm)


def _distinct_poses(
    T_sorted: np.ndarray, syms: np.ndarray, min_deg: float, min_mm: float, k: int
) -> np.ndarray:
    """Indices of up to k (0 = all) mutually different poses, greedily in the given order."""
    limit = len(T_sorted) if k <= 0 else k
    kept: list[int] = []
    for i in range(len(T_sorted)):
        if len(kept) >= limit:
            break
        if not kept or _different(T_sorted[i], T_sorted[kept], syms, min_deg, min_mm).all():
            kept.append(i)
    return np.asarray(kept, dtype=np.int64)


def estimate_coarse_pose(
    renderer: Renderer,
    mesh_key: str,
    instrument: Instrument,
    views: Sequence[PoseView],
    center_world: np.ndarray,
    config: CoarsePoseConfig | None = None,
    *,
    backend: CoarseBackend | None = None,
    use_depth: bool = True,
) -> CoarsePoseResult:
    """Coarse pose of one 3D instance from its masklets in several views.

    Args:
        renderer: renderer of this thread; `mesh_key` is registered with
            `instrument.render_mesh` when missing.
        mesh_key: renderer key of the instrument's mesh.
        instrument: the instrument (mesh mm, BOP-centred; symmetries; diameter).
        views: one `PoseView` per supporting camera (mask; RGB and depth optional).
        center_world: (3,) mm, the triangulated instance centre.
        config: settings (default `CoarsePoseConfig()`).
        backend: a ready backend instance (e.g. one holding loaded ONNX sessions); default:
            created from `config.backend`. For many instances use one `CoarsePoseEstimator`,
            which caches per-instrument hypotheses.
        use_depth: use depth where views have it (False: RGB / masks only).
    Returns:
        `CoarsePoseResult` (best `T_world_from_obj`, score, runner-up margin, timings).
    Raises:
        ValueError: no view with a usable mask, inconsistent shapes, unknown backend.
    """
    return CoarsePoseEstimator(renderer, config, backend, use_depth=use_depth).estimate(
        mesh_key, instrument, views, center_world
    )


__all__ = [
    "CoarsePoseConfig",
    "CoarsePoseEstimator",
    "CoarsePoseResult",
    "estimate_coarse_pose",
    "fuse_view_estimates",
    "fuse_view_estimates_information",
]
