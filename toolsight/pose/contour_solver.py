"""Matching and Levenberg-Marquardt pieces of the contour refinement, all views stacked."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from toolsight.geometry.se3 import rotation_exp, transform_points
from toolsight.pose.contour_config import ContourRefineConfig
from toolsight.pose.contour_views import ModelView, ObservedView

_I0 = np.zeros(0, np.int64)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (np.cross is slow on small arrays)."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


class Rig:
    """Stacked camera data of the views and their observed contour points.

    Attributes:
        R_cw: (V, 3, 3), t_cw: (V, 3) extrinsics; K: (V, 3, 3) ideal intrinsics.
        uv: (O, 2) observed contour points of all views, ideal pixels; normal: (O, 2).
        view: (O,) view index of each observed point; start: (V + 1,) offsets into uv.
        weight: (V,) residual weight per view (`PoseView.weight`), None when all are 1.
    """

    def __init__(self, observed: Sequence[ObservedView]) -> None:
        self.R_cw = np.stack([ov.T_cam_from_world[:3, :3] for ov in observed])
        self.t_cw = np.stack([ov.T_cam_from_world[:3, 3] for ov in observed])
        self.K = np.stack([ov.K for ov in observed])
        self.n_views = len(observed)
        self.uv = np.vstack([ov.uv for ov in observed])
        self.normal = np.vstack([ov.normal for ov in observed])
        counts = [ov.uv.shape[0] for ov in observed]
        self.view = np.repeat(np.arange(len(observed)), counts)
        self.start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        w = np.array([ov.weight for ov in observed], np.float64)
        self.weight: np.ndarray | None = None if np.all(w == 1.0) else w

    def project(self, T: np.ndarray, X_obj: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Object points (N, 3) mm, grouped by view (view v is rows start[v]:start[v+1]), at
        pose T -> (N, 2) ideal pixels (nan where behind the camera)."""
        out = np.full((X_obj.shape[0], 2), np.nan)
        X_w = X_obj @ T[:3, :3].T + T[:3, 3]
        for v in range(self.n_views):
            a, b = start[v], start[v + 1]
            if b == a:
                continue
            X_c = X_w[a:b] @ self.R_cw[v].T + self.t_cw[v]
            z = X_c[:, 2]
            front = z > 1e-3
            xn = X_c[front, 0] / z[front]
            yn = X_c[front, 1] / z[front]
            K = self.K[v]
            blk = out[a:b]
            blk[front, 0] = K[0, 0] * xn + K[0, 1] * yn + K[0, 2]
            blk[front, 1] = K[1, 1] * yn + K[1, 2]
        return out


class Round:
    """Model contour points of one render of all views, and their matches to the observed ones.

    Attributes:
        X: (M, 3) model points X_mask of all views, object frame, mm; normal: (M, 2) outward
            silhouette normals; view: (M,); start: (V + 1,) offsets (contour order per view).
        gate0: (V,) initial match gate per view, pixels (0 where the view has no render).
        d_*: depth pairs of all views (see `ModelView`), d_scale: (D,) px per mm.
    """

    def __init__(
        self,
        rig: Rig,
        models: Sequence[ModelView | None],
        cfg: ContourRefineConfig,
    ) -> None:
        self.rig = rig
        self.cfg = cfg
        e3 = np.zeros((0, 3))
        Xs = [mv.X_obj if mv is not None else e3 for mv in models]
        self.X = np.vstack(Xs)
        self.normal = np.vstack(
            [mv.normal2d if mv is not None else np.zeros((0, 2)) for mv in models]
        )
        counts = [x.shape[0] for x in Xs]
        self.view = np.repeat(np.arange(len(models)), counts)
        self.start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.gate0 = np.array([mv.gate_px if mv is not None else 0.0 for mv in models])
        dX = [mv.depth_X_obj if mv is not None else e3 for mv in models]
        d_counts = [x.shape[0] for x in dX]
        self.d_view = np.repeat(np.arange(len(models)), d_counts)
        self.d_X = np.vstack(dX)
        self.d_P = np.vstack([mv.depth_P_cam if mv is not None else e3 for mv in models])
        self.d_N = np.vstack([mv.depth_N_obj if mv is not None else e3 for mv in models])
        fx = rig.K[self.d_view, 0, 0]
        self.d_scale = fx / np.maximum(self.d_P[:, 2], 1e-6) * np.sqrt(cfg.depth_weight)

    def gates(self, gates: np.ndarray) -> np.ndarray:
        """Effective per-view gates: the shrunk `gates` (V,) capped by the initial ones."""
        return np.minimum(gates, self.gate0)

    def match_full(
        self, T: np.ndarray, gates: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest projected model point of every observed point (per-view KD-trees).

        Returns (obs_idx, model_idx, dropped): matched pairs (P,) each, and the observed points
        (Q,) that had model points within the gate but failed the occlusion (normal) test.
        """
        cfg, rig = self.cfg, self.rig
        uv_m = rig.project(T, self.X, self.start)
        g = self.gates(gates)
        obs, mod, drop = [], [], []
        for v in range(rig.n_views):
            m0, m1 = self.start[v], self.start[v + 1]
            o0, o1 = rig.start[v], rig.start[v + 1]
            if m1 - m0 == 0 or o1 - o0 == 0 or not np.all(np.isfinite(uv_m[m0:m1])):
                continue
            dist, nn = cKDTree(uv_m[m0:m1]).query(rig.uv[o0:o1], distance_upper_bound=g[v])
            valid = np.isfinite(dist)
            if cfg.occlusion_filter:
                nn_c = np.where(valid, nn, 0) + m0
                cos = np.einsum("ij,ij->i", self.normal[nn_c], rig.normal[o0:o1])
                admissible = valid & (cos > cfg.occlusion_min_cos)
            else:
                admissible = valid
            o_idx = np.nonzero(admissible)[0]
            obs.append(o_idx + o0)
            mod.append(nn[o_idx].astype(np.int64) + m0)
            drop.append(np.nonzero(valid & ~admissible)[0] + o0)
        if not obs:
            return _I0, _I0, _I0
        return np.concatenate(obs), np.concatenate(mod), np.concatenate(drop)

    def match_local(
        self,
        T: np.ndarray,
        obs_idx: np.ndarray,
        model_idx: np.ndarray,
        gates: np.ndarray,
        window: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Re-match the pairs by searching `window` model points either side of the current
        match along the view's contour order (cheap; no KD-tree). Pairs whose new nearest
        point is outside the gate or fails the normal test are dropped."""
        if obs_idx.size == 0:
            return obs_idx, model_idx
        v = self.view[model_idx]
        cand = model_idx[:, None] + np.arange(-window, window + 1)[None, :]
        cand = np.clip(cand, self.start[v][:, None], self.start[v + 1][:, None] - 1)
        uv_m = self.rig.project(T, self.X, self.start)
        diff = uv_m[cand] - self.rig.uv[obs_idx][:, None]
        # the two squares added elementwise: np.sum over a length-2 axis, ~15x faster
        d2 = diff[..., 0] ** 2 + diff[..., 1] ** 2
        d2 = np.where(np.isfinite(d2), d2, np.inf)
        j = np.argmin(d2, axis=1)
        rows = np.arange(obs_idx.size)
        new = cand[rows, j]
        ok = d2[rows, j] <= self.gates(gates)[v] ** 2
        if self.cfg.occlusion_filter:
            cos = np.einsum("ij,ij->i", self.normal[new], self.rig.normal[obs_idx])
            ok &= cos > self.cfg.occlusion_min_cos
        return obs_idx[ok], new[ok]


class Problem:
    """Residuals and Jacobian of fixed correspondences (all views stacked).

    Contour rows: `n_model . (x_obs - Pi(T X_m))`, pixels. Depth rows: `s * n . (T X_d - P_obs)`
    in the camera frame, pixel-equivalent (s = f / z * sqrt(depth_weight)).
    """

    def __init__(
        self,
        rnd: Round,
        obs_idx: np.ndarray,
        model_idx: np.ndarray,
        center_obj: np.ndarray,
        with_depth: bool = True,
    ) -> None:
        rig = rnd.rig
        self.center_obj = center_obj
        self.X = rnd.X[model_idx]
        self.target = rig.uv[obs_idx]
        self.normal = rnd.normal[model_idx]
        self.view = rnd.view[model_idx]
        v = self.view
        self.R_cw, self.t_cw = rig.R_cw[v], rig.t_cw[v]
        K = rig.K[v]
        self.fx, self.s, self.cx = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2]
        self.fy, self.cy = K[:, 1, 1], K[:, 1, 2]
        n_d = rnd.d_X.shape[0] if with_depth else 0
        self.d_X, self.d_P, self.d_N = rnd.d_X[:n_d], rnd.d_P[:n_d], rnd.d_N[:n_d]
        self.d_scale = rnd.d_scale[:n_d]
        self.d_R_cw, self.d_t_cw = rig.R_cw[rnd.d_view[:n_d]], rig.t_cw[rnd.d_view[:n_d]]
        # per residual row, in the order of __call__'s rows (None: all 1)
        self.row_weights: np.ndarray | None = None
        if rig.weight is not None:
            self.row_weights = np.concatenate([rig.weight[v], rig.weight[rnd.d_view[:n_d]]])

    @property
    def n_contour(self) -> int:
        return int(self.X.shape[0])

    def contour_distance(self, r: np.ndarray) -> np.ndarray:
        """(P,) contour distance per pair, pixels, from residuals r of `__call__`."""
        return np.abs(r[: self.n_contour])

    def __call__(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stacked residuals (R,) px and their Jacobian (R, 6) w.r.t. (omega, upsilon)."""
        r, J = self._evaluate(T, jacobian=True)
        assert J is not None
        return r, J

    def residuals(self, T: np.ndarray) -> np.ndarray:
        """The residuals (R,) of `__call__` alone (the same values; no Jacobian): what a
        trial step's cost needs."""
        return self._evaluate(T, jacobian=False)[0]

    def _evaluate(self, T: np.ndarray, jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
        R, t = T[:3, :3], T[:3, 3]
        c_w = R @ self.center_obj + t
        rs: list[np.ndarray] = []
        Js: list[np.ndarray] = []
        if self.X.shape[0]:
            X_w = self.X @ R.T + t
            X_c = np.einsum("pij,pj->pi", self.R_cw, X_w) + self.t_cw
            iz = 1.0 / X_c[:, 2]
            xn, yn = X_c[:, 0] * iz, X_c[:, 1] * iz
            u = self.fx * xn + self.s * yn + self.cx
            v = self.fy * yn + self.cy
            n = self.normal
            rs.append(n[:, 0] * (self.target[:, 0] - u) + n[:, 1] * (self.target[:, 1] - v))
            if jacobian:
                Js.append(self._contour_jacobian(X_w - c_w, iz, xn, yn))
        if self.d_X.shape[0]:
            X_w = self.d_X @ R.T + t
            X_c = np.einsum("pij,pj->pi", self.d_R_cw, X_w) + self.d_t_cw
            N_c = np.einsum("pij,pj->pi", self.d_R_cw, self.d_N @ R.T)
            rs.append(self.d_scale * np.einsum("ij,ij->i", N_c, X_c - self.d_P))
            if jacobian:
                b = self.d_scale[:, None] * np.einsum("pi,pij->pj", N_c, self.d_R_cw)
                Js.append(np.hstack([_cross(X_w - c_w, b), b]))
        if not rs:
            return np.zeros(0), np.zeros((0, 6))
        return np.concatenate(rs), np.vstack(Js) if jacobian else None

    def _contour_jacobian(
        self, a: np.ndarray, iz: np.ndarray, xn: np.ndarray, yn: np.ndarray
    ) -> np.ndarray:
        """(P, 6) Jacobian of the contour rows from the lever arms a (P, 3) (world points
        minus the world centre) and the projection's 1 / z, x / z, y / z (P,) each."""
        n0, n1 = self.normal[:, 0], self.normal[:, 1]
        # g = n . d(u, v) / dX_cam (du = (fx, s, -(fx x + s y)) / z, dv = (0, fy, -fy y) / z),
        # written column by column (the same products and sums as the stacked form, fewer
        # temporaries)
        g = np.empty((iz.shape[0], 3))
        g[:, 0] = n0 * (self.fx * iz) + n1 * 0.0
        g[:, 1] = n0 * (self.s * iz) + n1 * (self.fy * iz)
        g[:, 2] = n0 * (-(self.fx * xn + self.s * yn) * iz) + n1 * (-self.fy * yn * iz)
        b = -np.einsum("pi,pij->pj", g, self.R_cw)
        return np.hstack([_cross(a, b), b])


def robust(
    r: np.ndarray, cfg: ContourRefineConfig, weights: np.ndarray | None = None
) -> tuple[float, np.ndarray]:
    """Robust cost and IRLS weights (R,) of residuals r (R,) px; `weights` (R,) scale each
    row's cost (None = 1)."""
    c = cfg.l1_smoothing_px
    q = np.sqrt(1.0 + (r / c) ** 2)
    if weights is None:
        return float(np.sum(2.0 * c * c * (q - 1.0))), 1.0 / q
    return float(np.sum(weights * 2.0 * c * c * (q - 1.0))), weights / q


def rho_l1(r: np.ndarray, c: float) -> np.ndarray:
    """Smoothed L1 (pseudo-Huber) 2 c^2 (sqrt(1 + (r/c)^2) - 1), elementwise."""
    return 2.0 * c * c * (np.sqrt(1.0 + (r / c) ** 2) - 1.0)


def apply_update(T: np.ndarray, center_obj: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """T (4, 4) after delta = (omega, upsilon) (6,): rotate by Exp(omega) about the object
    centre and move the centre by upsilon, both in the world frame."""
    R, t = T[:3, :3], T[:3, 3]
    c_w = R @ center_obj + t
    dR = rotation_exp(delta[:3])
    out = np.eye(4)
    out[:3, :3] = dR @ R
    out[:3, 3] = dR @ (t - c_w) + c_w + delta[3:]
    return out


def is_small(
    T_a: np.ndarray,
    T_b: np.ndarray,
    corners: np.ndarray,
    center_obj: np.ndarray,
    cfg: ContourRefineConfig,
    frac: float = 1.0,
) -> bool:
    """Whether T_a -> T_b is below `frac` times the tolerances: every bounding-box corner moves
    less than `convergence_tol_mm`, or the centre does while the rotation is below
    `convergence_tol_deg` (the corner test ignores spins about the axis of a thin or
    symmetric instrument, which its contours barely show)."""
    tol_mm, tol_deg = frac * cfg.convergence_tol_mm, frac * cfg.convergence_tol_deg
    moved = transform_points(T_b, corners) - transform_points(T_a, corners)
    if float(np.max(np.linalg.norm(moved, axis=1))) < tol_mm:
        return True
    ca = T_a[:3, :3] @ center_obj + T_a[:3, 3]
    cb = T_b[:3, :3] @ center_obj + T_b[:3, 3]
    R_rel = T_a[:3, :3].T @ T_b[:3, :3]
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R_rel) - 1.0) / 2.0, -1.0, 1.0))))
    return float(np.linalg.norm(cb - ca)) < tol_mm and ang < tol_deg


def round_score(n_observed: int, dist: np.ndarray, cfg: ContourRefineConfig) -> float:
    """Mean capped robust contour cost per observed point (unmatched points cost the cap)."""
    if n_observed == 0:
        return float("inf")
    c = cfg.l1_smoothing_px
    cap = float(rho_l1(np.array([cfg.score_cap_px]), c)[0])
    cost = np.minimum(rho_l1(dist, c), cap)
    return float((cost.sum() + cap * (n_observed - dist.size)) / n_observed)


def shrunk_gates(
    dist: np.ndarray, view: np.ndarray, n_views: int, cfg: ContourRefineConfig
) -> np.ndarray:
    """Per-view gates (V,) for the next round: `gate_shrink` times the view's median contour
    distance `dist` (P,) of pairs in views `view` (P,), at least `gate_floor_px`; inf (the
    initial gate) for views without pairs."""
    out = np.full(n_views, np.inf)
    for i in range(n_views):
        d = dist[view == i]
        if d.size:
            out[i] = max(cfg.gate_floor_px, cfg.gate_shrink * float(np.median(d)))
    return out
