"""Self-calibration: per-camera extrinsic corrections from the instruments seen
(docs/architecture.md step 8).

Every instrument seen in several views of a frame set is a calibration target. Over the frame
sets of a recording, the instrument poses `T_world_from_obj` (one per target) and one small
world-frame correction `E_c` per camera (`toolsight.calibration.corrections`) are refined
jointly against the masks' contours (and depth where it exists, `depth_weight`), minimising

    sum_targets sum_views sum_points rho( n . (x_obs - Pi(T_cam_from_world_c @ E_c, T_wo X)) )
      + prior(E_c) + gauge(E)

with the contour refinement's own pieces (`toolsight.pose.contour_views` / `contour_solver`:
the same contour samples, occlusion-aware matching, point-to-line residuals, robust loss):

* Round: render every target at its current pose in its corrected views, match (initial gate,
  then each target's shrunk gates), then `iterations` Gauss-Newton/LM steps on the fixed
  matches over all unknowns at once (6 per camera + 6 per target; the Jacobian of a camera's
  correction is the target's own Jacobian moved to the pivot point).
* Gauge: zero mean world-frame twist of the corrected cameras' corrections (`gauge="mean"`),
  or a reference camera whose correction stays identity (`gauge=cam_id`); and the rig's scale
  is kept (`keep_scale`: no mean radial motion of the cameras).
* Each view of a target counts as at most `points_per_view` independent points.
* A camera that sees little (< `min_points` matched contour points over all targets, or fewer
  than `min_targets` targets) gets no correction and stays out of the gauge; a weak prior
  (`prior_deg`, `prior_mm`) keeps weakly observed directions from drifting.
* A correction above `bound_deg` / `bound_mm` is kept but comes with a warning.
* Bad input leaves the calibration unchanged: no targets, or fewer than two cameras with
  enough points, give identity corrections with the reason in `warnings`.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from toolsight.calibration.corrections import (
    angle_deg,
    camera_frame_correction,
    exp_about,
    log_about,
    translation_mm,
    zero_mean_gauge,
)
from toolsight.config_checks import check_at_least, check_positive
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse
from toolsight.instruments.model_info import ModelInfo
from toolsight.pose.contour_config import ContourRefineConfig
from toolsight.pose.contour_solver import Problem, Rig, Round, apply_update, robust, shrunk_gates
from toolsight.pose.contour_views import (
    ObservedView,
    check_views,
    model_view,
    prepare_observed,
    render_all,
)
from toolsight.pose.types import PoseView
from toolsight.render.base import Renderer

CAMERA_STATUSES = ("corrected", "reference", "insufficient")


@dataclass(frozen=True)
class SelfCalibrationConfig:
    """Settings of `self_calibrate`.

    `points_per_view` was chosen on tuning seed 41 (`--real-rig`, 2 recordings x 5 frame sets,
    GT masks; median ADD-S / translation error after the second pass): 5 -> 1.19 / 1.04 mm,
    10 -> 1.08 / 0.94 mm, 30 -> 1.21 / 1.06 mm, 100 -> 1.32 / 1.23 mm (without: 2.66 / 3.31 mm);
    a tighter prior (0.2 deg / 2 mm) stopped the corrections (2.61 / 3.22 mm).

    Attributes:
        rounds: render + match rounds (at most).
        iterations: LM steps per round on fixed matches.
        gauge: "mean" (zero mean correction of the corrected cameras) or a reference cam_id.
        prior_deg, prior_mm: scale of the weak prior on each correction (one pixel-squared of
            cost per prior_deg / prior_mm of correction).
        min_points: matched contour points (all targets) a camera needs to be corrected.
        min_targets: targets (instrument x frame set) a camera must see to be corrected.
        bound_deg, bound_mm: corrections beyond these come with a warning (a camera that moved
            that much needs a new calibration, not a correction).
        tol_deg, tol_mm: a round whose largest correction change is below both ends the loop.
        depth_weight: weight of the depth term where views have depth (0 = contours only).
        points_per_view: a target's contour points in one view count as at most this many
            independent observations (`_Target.row_weights`).
        loose_prior_factor: how much wider the prior of a `loose` camera is.
        keep_scale: keep the rig's scale (no mean radial motion of the cameras): contours
            cannot tell a registered model that is too large from cameras that are too far.
        contour: contour sampling / matching / loss settings (the refinement's).
    """

    rounds: int = 6
    iterations: int = 4
    gauge: str | int = "mean"
    prior_deg: float = 0.5
    prior_mm: float = 5.0
    min_points: int = 150
    min_targets: int = 2
    bound_deg: float = 2.0
    bound_mm: float = 20.0
    tol_deg: float = 0.002
    tol_mm: float = 0.02
    depth_weight: float = 0.0
    points_per_view: int = 10
    keep_scale: bool = True
    loose_prior_factor: float = 10.0
    contour: ContourRefineConfig = field(default_factory=ContourRefineConfig)

    def __post_init__(self) -> None:
        if self.gauge != "mean" and (
            isinstance(self.gauge, bool) or not isinstance(self.gauge, int)
        ):
            raise ValueError(f"gauge must be 'mean' or a cam_id, got {self.gauge!r}")
        check_at_least(self, 1, "rounds", "iterations", "min_targets")
        check_positive(self, "prior_deg", "prior_mm", "bound_deg", "bound_mm")
        check_at_least(self, 0, "depth_weight", "min_points")
        if self.points_per_view < 1 or not self.loose_prior_factor >= 1:
            raise ValueError(
                f"points_per_view must be >= 1 and loose_prior_factor >= 1, got "
                f"{self.points_per_view}, {self.loose_prior_factor}"
            )


@dataclass
class CalibrationTarget:
    """One instrument in one frame set, as the pose stage saw it.

    Attributes:
        frame_set: index of the frame set (targets of one frame set share its capture time).
        obj_id: instrument id.
        mesh_key: key of its render mesh in the renderer.
        model_info: its models_info (bbox, diameter), mm.
        T_world_from_obj: (4, 4) pose from the pose stage, mm, in the written extrinsics.
        views: its views with the rig's written cameras (masks, optional depth).
    """

    frame_set: int
    obj_id: int
    mesh_key: str
    model_info: ModelInfo
    T_world_from_obj: np.ndarray
    views: list[PoseView]


@dataclass
class CameraCalibration:
    """The calibration of one camera.

    Attributes:
        cam_id: camera id.
        E: (4, 4) world-frame correction, `T_corrected = T_written @ E`.
        T_true_from_written: (4, 4) the correction in the camera frame, mm.
        angle_deg, translation_mm: its size.
        residual_px_before, residual_px_after: median |contour residual| of the camera's
            matched points with the pose stage's poses and written extrinsics, and after the
            joint refinement, pixels (nan when it had none).
        n_points: matched contour points after the refinement; n_targets: targets it sees.
        status: "corrected", "reference" (gauge camera) or "insufficient" (sees too little;
            no correction).
        T_written: (4, 4) the camera's written `T_cam_from_world`, None when no target saw it.
    """

    cam_id: int
    E: np.ndarray
    T_true_from_written: np.ndarray
    angle_deg: float
    translation_mm: float
    residual_px_before: float
    residual_px_after: float
    n_points: int
    n_targets: int
    status: str
    T_written: np.ndarray | None = None

    def as_dict(self) -> dict[str, object]:
        """JSON-friendly figures (no matrices but the camera-frame correction)."""
        return {
            "cam_id": self.cam_id,
            "status": self.status,
            "angle_deg": self.angle_deg,
            "translation_mm": self.translation_mm,
            "residual_px_before": _finite_or_none(self.residual_px_before),
            "residual_px_after": _finite_or_none(self.residual_px_after),
            "n_points": self.n_points,
            "n_targets": self.n_targets,
            "T_true_from_written": np.asarray(self.T_true_from_written).tolist(),
        }


@dataclass
class SelfCalibrationResult:
    """Outcome of `self_calibrate`.

    Attributes:
        cameras: cam_id -> its calibration (every camera passed in).
        T_world_from_obj: refined pose per target (same order), mm, corrected world.
        rounds: rounds run; converged: the corrections stopped moving.
        warnings: what a user should know (bad input, corrections beyond the bounds).
    """

    cameras: dict[int, CameraCalibration]
    T_world_from_obj: list[np.ndarray]
    rounds: int
    converged: bool
    warnings: list[str] = field(default_factory=list)

    def corrected_camera(self, camera: Camera, cam_id: int) -> Camera:
        """`camera` (written extrinsics) with this calibration's correction of `cam_id`."""
        c = self.cameras.get(cam_id)
        if c is None:
            return camera
        return replace(camera, T_cam_from_world=camera.T_cam_from_world @ c.E)


def _finite_or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _bbox(info: ModelInfo) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(info.min_xyz, np.float64)
    size = np.asarray(info.size_xyz, np.float64)
    grid = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)
    return lo + grid * size, lo + 0.5 * size


class _Target:
    """Solver state of one target: its observed views (written cameras), pose, matches."""

    def __init__(self, t: CalibrationTarget, cfg: ContourRefineConfig) -> None:
        check_views(t.views)
        self.src = t
        self.observed = [prepare_observed(v, cfg) for v in t.views]
        self.cam_ids = [ov.cam_id for ov in self.observed]
        self.T_written = [ov.T_cam_from_world.copy() for ov in self.observed]
        self.T = np.asarray(t.T_world_from_obj, np.float64).copy()
        self.corners, self.center = _bbox(t.model_info)
        self.gates = np.full(len(self.observed), np.inf)
        self.rnd: Round | None = None
        self.obs_idx = np.zeros(0, np.int64)
        self.mod_idx = np.zeros(0, np.int64)

    def corrected(self, E: dict[int, np.ndarray]) -> list[ObservedView]:
        out = []
        for ov, T_w in zip(self.observed, self.T_written, strict=True):
            T = T_w @ E[ov.cam_id]
            out.append(
                replace(ov, T_cam_from_world=T, camera=replace(ov.camera, T_cam_from_world=T))
            )
        return out

    def rematch(
        self, renderer: Renderer, E: dict[int, np.ndarray], cfg: ContourRefineConfig
    ) -> None:
        obs = self.corrected(E)
        rendered = render_all(renderer, self.src.mesh_key, obs, self.T, self.corners, cfg)
        diameter = float(self.src.model_info.diameter)
        mvs = [
            model_view(rd, ov, self.T, diameter, cfg) for rd, ov in zip(rendered, obs, strict=True)
        ]
        self.rnd = Round(Rig(obs), mvs, cfg)
        self.obs_idx, self.mod_idx, _ = self.rnd.match_full(self.T, self.gates)

    def problem(
        self, E: dict[int, np.ndarray], T: np.ndarray, with_depth: bool
    ) -> tuple[Problem, np.ndarray, np.ndarray, np.ndarray]:
        """(problem, residuals (R,), Jacobian (R, 6) w.r.t. the pose, view index per row)."""
        assert self.rnd is not None
        self.rnd.rig = Rig(self.corrected(E))
        p = Problem(self.rnd, self.obs_idx, self.mod_idx, self.center, with_depth=with_depth)
        r, J = p(T)
        rows_view = np.concatenate([p.view, self.rnd.d_view[: p.d_X.shape[0]]]).astype(np.int64)
        return p, r, J, rows_view

    def row_weights(self, p: Problem, rows: np.ndarray, n_eff: int) -> np.ndarray:
        """(R,) weights: each view's contour rows (and its depth rows) count as at most
        `n_eff` independent points (neighbouring contour residuals are strongly correlated;
        without this a target's thousands of points drown the prior and the gauge)."""
        w = np.ones(rows.size)
        n_c = p.n_contour
        for part in (slice(0, n_c), slice(n_c, rows.size)):
            v = rows[part]
            if v.size == 0:
                continue
            counts = np.bincount(v, minlength=len(self.cam_ids)).astype(np.float64)
            w[part] = np.minimum(1.0, n_eff / np.maximum(counts[v], 1.0))
        return w


def _contour_medians(
    targets: Sequence[_Target], E: dict[int, np.ndarray], cam_ids: Sequence[int]
) -> tuple[dict[int, float], dict[int, int]]:
    """Per camera median |contour residual| of the current matches, pixels, and their count."""
    per: dict[int, list[np.ndarray]] = {c: [] for c in cam_ids}
    for t in targets:
        if t.rnd is None or t.obs_idx.size == 0:
            continue
        p, r, _, rows = t.problem(E, t.T, with_depth=False)
        d = p.contour_distance(r)
        for i, c in enumerate(t.cam_ids):
            per[c].append(d[rows[: d.size] == i])
    med = {}
    cnt = {}
    for c in cam_ids:
        d = np.concatenate(per[c]) if per[c] else np.zeros(0)
        med[c] = float(np.median(d)) if d.size else float("nan")
        cnt[c] = int(d.size)
    return med, cnt


def self_calibrate(
    renderer: Renderer,
    targets: Sequence[CalibrationTarget],
    cameras: Sequence[int],
    config: SelfCalibrationConfig | None = None,
    initial: Mapping[int, np.ndarray] | None = None,
    loose: Collection[int] = (),
) -> SelfCalibrationResult:
    """Jointly refine the targets' poses and one extrinsic correction per camera.

    Args:
        renderer: holds every target's render mesh under its `mesh_key`.
        targets: instruments seen in the frame sets of one recording (one rig calibration).
        cameras: the rig's cam_ids (each gets a `CameraCalibration`, identity when it sees too
            little).
        config: settings; None = `SelfCalibrationConfig()`.
        initial: cam_id -> (4, 4) world-frame correction to start from (an earlier
            calibration of the same rig; the targets' poses are then in its corrected world);
            None = identity. Cameras that see too little keep it.
        loose: cameras known to have moved (the calibration check flagged them): their prior
            is `loose_prior_factor` times wider, so a bump is not held back.

    Returns:
        The corrections (world frame and camera frame, deg / mm), per-camera residuals before
        and after, the refined target poses and warnings.

    Raises:
        ValueError: a target view's camera not in `cameras`, a reference camera not in
            `cameras`, or invalid views (the message names them).
    """
    cfg = config or SelfCalibrationConfig()
    ccfg = replace(cfg.contour, depth_weight=cfg.depth_weight)
    cams = sorted({int(c) for c in cameras})
    _check_cameras(cfg, targets, cams)
    E: dict[int, np.ndarray] = {
        c: np.asarray(initial[c], np.float64).copy() if initial and c in initial else np.eye(4)
        for c in cams
    }
    warnings: list[str] = []
    state = [_Target(t, ccfg) for t in targets]
    if not any(len(t.cam_ids) >= 2 for t in state):
        warnings.append("no instrument seen in two or more views: calibration unchanged")
        return _result(cams, E, {}, state, [], 0, False, warnings, {}, {})
    pivot = np.mean([t.T[:3, :3] @ t.center + t.T[:3, 3] for t in state], axis=0)
    n_targets = {c: sum(c in t.cam_ids for t in state) for c in cams}
    for t in state:
        t.rematch(renderer, E, ccfg)
    before, counts = _contour_medians(state, E, cams)
    free = [c for c in cams if counts[c] >= cfg.min_points and n_targets[c] >= cfg.min_targets]
    if cfg.gauge != "mean":
        free = [c for c in free if c != int(cfg.gauge)]
    elif len(free) < 2:
        warnings.append(
            f"fewer than two cameras see enough of the instruments ({free}): calibration unchanged"
        )
        return _result(cams, E, before, state, free, 0, False, warnings, n_targets, counts)
    joint = _Joint.build(state, free, cams, pivot, cfg, ccfg, loose)
    E, rounds, converged = _refine(joint, renderer, E, cams)
    if cfg.gauge == "mean":
        G = zero_mean_gauge({c: E[c] for c in free}, pivot)
        G_inv = inverse(G)
        E = {c: (E[c] @ G_inv if c in free else E[c]) for c in cams}
        for t in state:
            t.T = G @ t.T
    for t in state:  # the figures after, matched like the ones before (initial gates)
        t.gates = np.full(len(t.cam_ids), np.inf)
        t.rematch(renderer, E, ccfg)
    return _result(
        cams, E, before, state, free, rounds, converged, warnings, n_targets, counts, cfg
    )


def _check_cameras(
    cfg: SelfCalibrationConfig, targets: Sequence[CalibrationTarget], cams: Sequence[int]
) -> None:
    """Refuse a reference camera or a target view's camera that is not one of `cams`."""
    if cfg.gauge != "mean" and int(cfg.gauge) not in cams:
        raise ValueError(f"gauge camera {cfg.gauge} is not one of the cameras {cams}")
    for k, tg in enumerate(targets):
        bad = [v.cam_id for v in tg.views if v.cam_id not in cams]
        if bad:
            raise ValueError(f"targets[{k}] has views of cameras {bad} not in cameras {cams}")


@dataclass
class _Joint:
    """The fixed layout of the joint problem: unknowns (6 per free camera, then 6 per
    target), the prior on each correction and the cameras' radial directions (scale gauge)."""

    state: list[_Target]
    free: list[int]
    pivot: np.ndarray
    cfg: SelfCalibrationConfig
    ccfg: ContourRefineConfig
    col: dict[int, int]
    radial: dict[int, np.ndarray]
    prior: np.ndarray
    prior_of: dict[int, np.ndarray]
    n_cam: int
    n: int
    with_depth: bool

    @classmethod
    def build(
        cls,
        state: list[_Target],
        free: list[int],
        cams: Sequence[int],
        pivot: np.ndarray,
        cfg: SelfCalibrationConfig,
        ccfg: ContourRefineConfig,
        loose: Collection[int],
    ) -> _Joint:
        col = {c: 6 * i for i, c in enumerate(free)}
        radial = {}
        for t in state:
            for c, T_w in zip(t.cam_ids, t.T_written, strict=True):
                d = inverse(T_w)[:3, 3] - pivot
                radial[c] = d / max(float(np.linalg.norm(d)), 1e-9)
        n_cam = 6 * len(free)
        n = n_cam + 6 * len(state)
        prior = np.array([1.0 / np.radians(cfg.prior_deg)] * 3 + [1.0 / cfg.prior_mm] * 3) ** 2
        loose_set = {int(c) for c in loose}
        prior_of = {c: prior / (cfg.loose_prior_factor**2 if c in loose_set else 1.0) for c in cams}
        return cls(
            state,
            free,
            pivot,
            cfg,
            ccfg,
            col,
            radial,
            prior,
            prior_of,
            n_cam,
            n,
            cfg.depth_weight > 0,
        )

    def total_cost(self, E: dict[int, np.ndarray], Ts: Sequence[np.ndarray]) -> float:
        """Robust contour (and depth) cost of all targets plus the corrections' prior."""
        cost = 0.0
        for t, T in zip(self.state, Ts, strict=True):
            if t.obs_idx.size:
                p, r, _, rows = t.problem(E, T, self.with_depth)
                cost += robust(r, self.ccfg, t.row_weights(p, rows, self.cfg.points_per_view))[0]
        for c in self.free:
            xi = log_about(E[c], self.pivot)
            cost += float(np.sum(self.prior_of[c] * xi * xi))
        return cost

    def normal_equations(self, E: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(H (n, n), g (n,)) of the targets' fixed matches and the prior; a camera's
        Jacobian is its target's moved to the pivot."""
        n, n_cam = self.n, self.n_cam
        H = np.zeros((n, n))
        g = np.zeros(n)
        for k, t in enumerate(self.state):
            if t.obs_idx.size == 0:
                continue
            p, r, J, rows = t.problem(E, t.T, self.with_depth)
            _, w = robust(r, self.ccfg, t.row_weights(p, rows, self.cfg.points_per_view))
            o = n_cam + 6 * k
            c_w = t.T[:3, :3] @ t.center + t.T[:3, 3]
            A = np.eye(6)
            A[3:, :3] = -_skew(c_w - self.pivot)
            blocks: list[tuple[int, np.ndarray]] = [(o, J)]
            for i, c in enumerate(t.cam_ids):
                sel = rows == i
                if c in self.col and sel.any():
                    Jc = np.zeros_like(J)
                    Jc[sel] = J[sel] @ A
                    blocks.append((self.col[c], Jc))
            for a, Ja in blocks:
                g[a : a + 6] += Ja.T @ (w * r)
                for b, Jb in blocks:
                    H[a : a + 6, b : b + 6] += Ja.T @ (w[:, None] * Jb)
        for c in self.free:
            a = self.col[c]
            xi = log_about(E[c], self.pivot)
            H[a : a + 6, a : a + 6] += np.diag(self.prior_of[c])
            g[a : a + 6] += self.prior_of[c] * xi
        return H, g

    def add_gauge(self, H: np.ndarray, g: np.ndarray, E: dict[int, np.ndarray]) -> None:
        """Add the gauge to H and g in place."""
        # gauge, as stiff penalties on linearised constraints of the total twists xi + delta:
        # "mean": zero mean twist (6 rows); always: no change of the rig's scale, i.e.
        # no mean radial motion of the camera centres (1 row; a registered model that is
        # too large would otherwise move every camera back)
        S = np.zeros((7, self.n))
        s_now = np.zeros(7)
        sq = np.sqrt(self.prior)
        for c in self.free:
            a = self.col[c]
            xi = log_about(E[c], self.pivot)
            if self.cfg.gauge == "mean":
                S[:6, a : a + 6] = np.diag(sq)
                s_now[:6] += sq * xi
            if self.cfg.keep_scale:
                S[6, a + 3 : a + 6] = self.radial[c] * sq[3:]
                s_now[6] += float(self.radial[c] @ (sq[3:] * xi[3:]))
        k_g = 1e4 * max(float(np.trace(H)) / self.n, 1.0)
        H += k_g * S.T @ S
        g += k_g * S.T @ s_now

    def lm_step(
        self,
        E: dict[int, np.ndarray],
        H: np.ndarray,
        g: np.ndarray,
        cost: float,
        lam: float,
    ) -> tuple[dict[int, np.ndarray], float, float, bool]:
        """One Levenberg-Marquardt step: (E, cost, lam, accepted); an accepted step also
        moves the targets' poses."""
        n, n_cam = self.n, self.n_cam
        while lam < 1e8:
            A_lm = H + lam * np.diag(np.diag(H)) + 1e-9 * np.eye(n)
            delta = -np.linalg.solve(A_lm, g)
            E_new = dict(E)
            for c in self.free:
                E_new[c] = E[c] @ exp_about(delta[self.col[c] : self.col[c] + 6], self.pivot)
            T_new = [
                apply_update(t.T, t.center, delta[n_cam + 6 * k : n_cam + 6 * k + 6])
                for k, t in enumerate(self.state)
            ]
            cost_new = self.total_cost(E_new, T_new)
            if cost_new < cost:
                for t, T in zip(self.state, T_new, strict=True):
                    t.T = T
                return E_new, cost_new, max(lam / 3.0, 1e-9), True
            lam *= 4.0
        return E, cost, lam, False


def _refine(
    joint: _Joint, renderer: Renderer, E: dict[int, np.ndarray], cams: Sequence[int]
) -> tuple[dict[int, np.ndarray], int, bool]:
    """The rounds (LM steps on fixed matches, then shrink the gates and re-render):
    (corrections, rounds run, converged)."""
    cfg, ccfg = joint.cfg, joint.ccfg
    lam = 1e-3
    rounds = 0
    for round_no in range(1, cfg.rounds + 1):
        rounds = round_no
        E_start = {c: E[c].copy() for c in cams}
        cost = joint.total_cost(E, [t.T for t in joint.state])
        for _ in range(cfg.iterations):
            H, g = joint.normal_equations(E)
            joint.add_gauge(H, g, E)
            E, cost, lam, accepted = joint.lm_step(E, H, g, cost, lam)
            if not accepted:
                break
        # re-render at the new state and shrink each target's gates to its matches
        for t in joint.state:
            if t.obs_idx.size and ccfg.gate_shrink > 0:
                p, r, _, rows = t.problem(E, t.T, with_depth=False)
                t.gates = shrunk_gates(
                    p.contour_distance(r), rows[: p.n_contour], len(t.cam_ids), ccfg
                )
            t.rematch(renderer, E, ccfg)
        moved_deg = max(angle_deg(inverse(E_start[c]) @ E[c]) for c in cams)
        moved_mm = max(_pivot_shift_mm(E_start[c], E[c], joint.pivot) for c in cams)
        if moved_deg < cfg.tol_deg and moved_mm < cfg.tol_mm:
            return E, rounds, True
    return E, rounds, False


def _pivot_shift_mm(E_a: np.ndarray, E_b: np.ndarray, pivot: np.ndarray) -> float:
    """How far the pivot moves between corrections E_a and E_b, mm."""
    d = (E_b[:3, :3] @ pivot + E_b[:3, 3]) - (E_a[:3, :3] @ pivot + E_a[:3, 3])
    return float(np.linalg.norm(d))


def _result(
    cams: Sequence[int],
    E: dict[int, np.ndarray],
    before: dict[int, float],
    state: Sequence[_Target],
    free: Sequence[int],
    rounds: int,
    converged: bool,
    warnings: list[str],
    n_targets: dict[int, int],
    counts_before: dict[int, int],
    cfg: SelfCalibrationConfig | None = None,
) -> SelfCalibrationResult:
    after, counts = (
        _contour_medians(state, E, cams) if state and state[0].rnd is not None else ({}, {})
    )
    written: dict[int, np.ndarray] = {}
    for t in state:
        for c, T_w in zip(t.cam_ids, t.T_written, strict=True):
            written.setdefault(c, T_w)
    out: dict[int, CameraCalibration] = {}
    for c in cams:
        T_c = camera_frame_correction(written[c], E[c]) if c in written else np.eye(4)
        if c in free:
            status = "corrected"
        elif cfg is not None and cfg.gauge != "mean" and c == int(cfg.gauge):
            status = "reference"
        else:
            status = "insufficient"
        cal = CameraCalibration(
            cam_id=c,
            E=E[c],
            T_true_from_written=T_c,
            angle_deg=angle_deg(T_c),
            translation_mm=translation_mm(T_c),
            residual_px_before=before.get(c, float("nan")),
            residual_px_after=after.get(c, float("nan")),
            n_points=counts.get(c, 0),
            n_targets=n_targets.get(c, 0),
            status=status,
            T_written=written.get(c),
        )
        if cfg is not None and (cal.angle_deg > cfg.bound_deg or cal.translation_mm > cfg.bound_mm):
            warnings.append(
                f"camera {c}: correction {cal.angle_deg:.2f} deg / {cal.translation_mm:.1f} mm "
                f"exceeds the bound {cfg.bound_deg} deg / {cfg.bound_mm} mm: recalibrate it"
            )
        out[c] = cal
    return SelfCalibrationResult(out, [t.T.copy() for t in state], rounds, converged, warnings)
