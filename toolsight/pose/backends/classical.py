"""Training-free coarse-pose backend: silhouette (+ depth) alignment without learned weights.

Three levels of cost, used by `toolsight.pose.coarse` in that order:

- `prescore`: no rendering. Model surface points are projected with every hypothesis into every
  view's mask crop; score = precision x coverage, where precision is the mean tolerant
  closeness 1 / (1 + (d / tol)^2) of the projected points to the mask (d from the mask's
  distance transform) and coverage is the fraction of coarse mask cells hit by a projected point.
  Thin instruments have silhouettes a few pixels wide, so raw IoU would be ~0 for every
  hypothesis that is a few degrees off; the tolerance is a fraction of the mask's size.
- `refine`: per view, a few damped Gauss-Newton (Levenberg-Marquardt) steps on a robust 2D
  chamfer between projected model points and the mask (points outside the mask are pulled in
  along the distance-transform gradient; every sampled mask pixel pulls its nearest projected
  point), plus point-to-plane alignment of the model to the masked, back-projected depth when
  depth is present. All hypotheses of a view are solved in one batch. The final Gauss-Newton
  matrix is returned as the view's information for multi-view fusion.
- `score`: render-and-compare. The rendered silhouette of each (hypothesis, view) is compared to
  the mask with a tolerant F-measure (precision / recall within ~1.5 px by distance transforms)
  and, with depth, the fraction of mask pixels whose rendered and observed depth agree.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from toolsight.geometry.camera import Camera
from toolsight.instruments.instrument import Instrument
from toolsight.pose.backends import RefineOutput
from toolsight.pose.types import PoseView
from toolsight.render.base import RenderItem, RenderOutput, Renderer


@dataclass(frozen=True)
class ClassicalBackendConfig:
    """Options of the classical backend (pixels are crop pixels, see `max_crop_px`).

    Attributes:
        n_points: model surface points projected per hypothesis in the refinement.
        n_prescore_points: the first this many of them are used by the pre-score.
        n_mask_points: mask pixels sampled per view for the coverage term of the refinement.
        n_depth_points: masked depth pixels back-projected per view for the depth term.
        max_crop_px: longest side of a view's working crop; larger crops are downscaled.
        crop_margin: crop margin around the mask bbox, as a fraction of its longest side.
        prescore_tolerance: tolerance of the pre-score as a fraction of the mask bbox diagonal.
        coverage_cell_px: cell size (crop px) of the coverage grid of the pre-score.
        gn_steps: Gauss-Newton steps per `refine` call.
        refine_tolerance_px: robust (Cauchy) scale of the 2D residuals, crop px.
        depth_tolerance_mm: robust (Cauchy) scale of the depth residuals (distance of observed
            points to the model surface), mm.
        prescore_depth_tolerance_mm: tolerance of the pre-score's depth term, mm.
        depth_weight: weight of the depth term relative to the silhouette terms.
        damping: Levenberg-Marquardt damping (relative to the Gauss-Newton diagonal).
        max_step_deg, max_step_frac: largest rotation (deg) and translation (fraction of the
            diameter) of one Gauss-Newton step.
        score_tolerance_px: distance (crop px) within which a rendered / mask pixel counts as
            matched in the render-and-compare score.
        score_depth_tolerance_mm: depth difference (mm) within which depths agree.
        score_depth_weight: weight of depth agreement in the score (when depth is present).
        model_seed: seed of the (deterministic) model surface sampling.
        cache_size: instruments whose sampled points are kept.
    """

    n_points: int = 160
    n_prescore_points: int = 96
    n_mask_points: int = 96
    n_depth_points: int = 96
    max_crop_px: int = 192
    crop_margin: float = 0.2
    prescore_tolerance: float = 0.06
    coverage_cell_px: float = 4.0
    gn_steps: int = 3
    refine_tolerance_px: float = 4.0
    depth_tolerance_mm: float = 5.0
    prescore_depth_tolerance_mm: float = 4.0
    depth_weight: float = 1.0
    damping: float = 1e-2
    max_step_deg: float = 20.0
    max_step_frac: float = 0.2
    score_tolerance_px: float = 1.5
    score_depth_tolerance_mm: float = 5.0
    score_depth_weight: float = 0.4
    model_seed: int = 0
    cache_size: int = 16

    def __post_init__(self) -> None:
        for name in ("n_points", "n_prescore_points", "n_mask_points", "n_depth_points", "max_crop_px", "cache_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.gn_steps < 0:
            raise ValueError(f"gn_steps must be >= 0, got {self.gn_steps}")
        for name in (
            "prescore_tolerance",
            "coverage_cell_px",
            "refine_tolerance_px",
            "depth_tolerance_mm",
            "prescore_depth_tolerance_mm",
            "score_tolerance_px",
            "score_depth_tolerance_mm",
            "max_step_deg",
            "max_step_frac",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("depth_weight", "damping", "crop_margin"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.score_depth_weight <= 1.0:
            raise ValueError(f"score_depth_weight must be in [0, 1], got {self.score_depth_weight}")


@dataclass
class _DistanceField:
    """Unsigned distance to the model surface on a voxel grid (object frame, mm)."""

    origin: np.ndarray  # (3,) centre of voxel (0, 0, 0), mm
    voxel: float  # voxel size, mm
    dist: np.ndarray  # (X, Y, Z) float32, mm
    grad: np.ndarray  # (X, Y, Z, 3) float32, unit-ish gradient of `dist`

    def lookup(self, q: np.ndarray, gradient: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Distance (mm) at object-frame points q (..., 3) (nearest voxel; outside the grid
        plus the distance to it) and, if asked, its gradient (..., 3)."""
        shape = np.asarray(self.dist.shape)
        f = (q - self.origin) / self.voxel
        fc = np.clip(f, 0.0, shape - 1.0)
        i = np.rint(fc).astype(np.intp)
        flat = (i[..., 0] * shape[1] + i[..., 1]) * shape[2] + i[..., 2]
        out = np.linalg.norm(f - fc, axis=-1) * self.voxel
        d = self.dist.reshape(-1)[flat] + out
        if not gradient:
            return d, None
        g = self.grad.reshape(-1, 3)[flat]
        outside = out > 0
        if np.any(outside):
            g = np.where(outside[..., None], (f - fc) * self.voxel / np.maximum(out, 1e-9)[..., None], g)
        return d, g


def _distance_field(
    instrument: Instrument, rng: np.random.Generator, pad_mm: float = 12.0
) -> _DistanceField:
    """Distance field of the instrument surface: Euclidean distance transform of the voxelised
    surface, exact (to dense surface samples) in a narrow band around the surface."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    mesh = instrument.mesh
    voxel = float(np.clip(instrument.diameter / 160.0, 0.5, 2.0))
    lo, hi = np.asarray(mesh.bounds[0]) - pad_mm, np.asarray(mesh.bounds[1]) + pad_mm
    shape = np.ceil((hi - lo) / voxel).astype(int) + 1
    n = int(np.clip(float(mesh.area) / (0.5 * voxel) ** 2, 5_000, 200_000))
    pts, _ = instrument.points_with_normals(n, rng)
    idx = np.clip(np.rint((pts - lo) / voxel).astype(int), 0, shape - 1)
    occ = np.zeros(tuple(shape), dtype=bool)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    dist = ndimage.distance_transform_edt(~occ, sampling=voxel).astype(np.float32)
    band = dist <= 3.0 * voxel
    centres = lo + np.argwhere(band) * voxel
    exact, _ = cKDTree(pts).query(centres, k=1)
    dist[band] = exact.astype(np.float32)
    grad = np.stack(np.gradient(dist, voxel), axis=-1).astype(np.float32)
    return _DistanceField(lo, voxel, dist, grad)


@dataclass
class _Model:
    points: np.ndarray  # (P, 3) float64 mm, object frame
    normals: np.ndarray  # (P, 3) unit
    diameter: float
    field: _DistanceField


@dataclass
class _ViewData:
    """One view prepared for alignment; everything in crop pixels of `camera`."""

    camera: Camera  # crop camera (ideal pinhole, crop K, crop size)
    T_cam_from_world: np.ndarray
    mask: np.ndarray  # (h, w) bool
    dt: np.ndarray  # (h, w) float32 distance to the mask (0 inside), crop px
    gx: np.ndarray  # (h, w) float32 d dt / du
    gy: np.ndarray  # (h, w) float32 d dt / dv
    mask_points: np.ndarray  # (M, 2) float64 crop px
    cell: float  # coverage cell size, crop px
    cell_shape: tuple[int, int]  # (rows, cols) of the coverage grid
    mask_cells: np.ndarray  # (C,) int64 flat indices of coverage cells touched by the mask
    tol_px: float  # pre-score tolerance, crop px
    depth: np.ndarray | None  # (h, w) float32 mm, 0 = missing (ideal pixels), masked to the mask
    depth_points: np.ndarray | None  # (L, 3) float64 camera-frame mm
    area_px: float  # mask area in full-image pixels
    close: np.ndarray  # (h + 2 pad, w + 2 pad) float32 pre-score closeness to the mask
    close_pad: int  # border of `close` around the crop, px


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (h, w) `img` at float pixel coordinates (any shape), clamped."""
    h, w = img.shape
    u = np.clip(u, 0.0, w - 1.000001)
    v = np.clip(v, 0.0, h - 1.000001)
    u0 = u.astype(np.intp)
    v0 = v.astype(np.intp)
    fu = u - u0
    fv = v - v0
    flat = img.reshape(-1)
    i00 = v0 * w + u0
    a = flat[i00]
    b = flat[i00 + 1]
    c = flat[i00 + w]
    d = flat[i00 + w + 1]
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


def _project(K: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera points (..., 3) mm -> pixels (..., 2) with z clamped to >= 1 mm, and z."""
    z = np.maximum(X[..., 2], 1.0)
    u = K[0, 0] * X[..., 0] / z + K[0, 2]
    v = K[1, 1] * X[..., 1] / z + K[1, 2]
    return np.stack([u, v], axis=-1), z


def _transform(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses applied to (P, 3) points -> (N, P, 3)."""
    return np.matmul(P, np.swapaxes(T[:, :3, :3], 1, 2)) + T[:, None, :3, 3]


def _dt_lookup(vd: _ViewData, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the mask (crop px) at `uv` (..., 2) and its gradient (..., 2); points outside
    the crop get the distance at the clamped point plus the distance to the crop."""
    h, w = vd.dt.shape
    u, v = uv[..., 0], uv[..., 1]
    uc = np.clip(u, 0.0, w - 1.0)
    vc = np.clip(v, 0.0, h - 1.0)
    du, dv = u - uc, v - vc
    out = np.hypot(du, dv)
    d = _bilinear(vd.dt, uc, vc) + out
    gx = _bilinear(vd.gx, uc, vc)
    gy = _bilinear(vd.gy, uc, vc)
    outside = out > 0
    safe = np.where(outside, out, 1.0)
    gx = np.where(outside, du / safe, gx)
    gy = np.where(outside, dv / safe, gy)
    return d, np.stack([gx, gy], axis=-1)


def _proj_jacobian(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    """d uv / d X for camera points (..., 3) -> (..., 2, 3)."""
    z = np.maximum(X[..., 2], 1.0)
    J = np.zeros(X.shape[:-1] + (2, 3))
    J[..., 0, 0] = K[0, 0] / z
    J[..., 0, 2] = -K[0, 0] * X[..., 0] / z**2
    J[..., 1, 1] = K[1, 1] / z
    J[..., 1, 2] = -K[1, 1] * X[..., 1] / z**2
    return J


def _twist_rows(g: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Jacobian rows for a residual with gradient g (..., 3) w.r.t. the point X = a + t, under
    the perturbation X' = exp(w) a + t + v: d r / d(w, v) = (a x g, g), (..., 6)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    gx, gy, gz = g[..., 0], g[..., 1], g[..., 2]
    return np.stack([ay * gz - az * gy, az * gx - ax * gz, ax * gy - ay * gx, gx, gy, gz], -1)


def _cauchy(r: np.ndarray, c: float) -> np.ndarray:
    return 1.0 / (1.0 + (r / c) ** 2)


def _apply_update(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Left update about the object origin: R <- exp(w) R, t <- t + v; delta (N, 6)."""
    from toolsight.geometry.se3 import rotation_exp

    out = T.copy()
    Rw = rotation_exp(delta[:, :3])
    out[:, :3, :3] = np.matmul(Rw, T[:, :3, :3])
    out[:, :3, 3] = T[:, :3, 3] + delta[:, 3:]
    return out


class ClassicalBackend:
    """Training-free coarse-pose backend (see the module docstring).

    Keeps a small cache of per-instrument surface samples keyed by `Instrument.mesh_hash`.
    """

    name = "classical"

    def __init__(self, config: ClassicalBackendConfig | None = None) -> None:
        self.config = config or ClassicalBackendConfig()
        self._models: OrderedDict[str, _Model] = OrderedDict()

    def _model(self, instrument: Instrument) -> _Model:
        key = instrument.mesh_hash
        m = self._models.get(key)
        if m is None:
            rng = np.random.default_rng(self.config.model_seed)
            pts, nrm = instrument.points_with_normals(self.config.n_points, rng)
            m = _Model(
                np.asarray(pts, np.float64),
                np.asarray(nrm, np.float64),
                float(instrument.diameter),
                _distance_field(instrument, rng),
            )
            self._models[key] = m
            while len(self._models) > self.config.cache_size:
                self._models.popitem(last=False)
        else:
            self._models.move_to_end(key)
        return m

    def open_session(
        self,
        renderer: Renderer,
        mesh_key: str,
        instrument: Instrument,
        views: Sequence[PoseView],
        use_depth: bool,
    ) -> ClassicalSession:
        if not renderer.has_mesh(mesh_key):
            renderer.add_mesh(mesh_key, instrument.render_mesh)
        model = self._model(instrument)
        data = [_prepare_view(v, self.config, use_depth) for v in views]
        return ClassicalSession(self.config, renderer, mesh_key, model, data)


def _prepare_view(view: PoseView, cfg: ClassicalBackendConfig, use_depth: bool) -> _ViewData:
    cam = view.camera
    mask = np.asarray(view.mask, dtype=bool)
    depth = view.depth if use_depth else None
    if cam.has_distortion:
        mask = cam.undistort_image(mask.astype(np.uint8), cv2.INTER_NEAREST) > 0
        if depth is not None:
            depth = cam.undistort_image(np.asarray(depth, np.float32), cv2.INTER_NEAREST)
        cam = cam.undistorted()
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        raise ValueError(f"view {view.cam_id}: mask is empty")
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())
    side = max(x1 - x0 + 1, y1 - y0 + 1)
    pad = int(np.ceil(cfg.crop_margin * side)) + 6
    left, top = x0 - pad, y0 - pad
    W, H = x1 - x0 + 1 + 2 * pad, y1 - y0 + 1 + 2 * pad
    scale = min(1.0, cfg.max_crop_px / max(W, H))
    w, h = max(8, int(np.ceil(W * scale))), max(8, int(np.ceil(H * scale)))
    crop_cam = cam.crop(left, top, w, h, scale)
    # crop pixel i <-> image pixel left + (i + 0.5) / scale - 0.5
    A = np.array([[scale, 0.0, -left * scale + 0.5 * scale - 0.5],
                  [0.0, scale, -top * scale + 0.5 * scale - 0.5]])
    if scale < 1.0:
        mc = cv2.warpAffine(mask.astype(np.float32), A, (w, h), flags=cv2.INTER_AREA)
        mask_c = mc > 0.3
        if not mask_c.any():
            mask_c = mc >= mc.max()
    else:
        mask_c = cv2.warpAffine(mask.astype(np.uint8), A, (w, h), flags=cv2.INTER_NEAREST) > 0
    dt = cv2.distanceTransform((~mask_c).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    dt = dt.astype(np.float32)
    gy, gx = np.gradient(dt)
    mv, mu = np.nonzero(mask_c)
    step = max(1, len(mu) // cfg.n_mask_points)
    mask_points = np.stack([mu[::step], mv[::step]], axis=1).astype(np.float64)
    diag = float(np.hypot(x1 - x0 + 1, y1 - y0 + 1)) * scale
    tol = max(2.0, cfg.prescore_tolerance * diag)
    cell = max(cfg.coverage_cell_px, 1.0)
    rows, cols = int(np.ceil(h / cell)), int(np.ceil(w / cell))
    mask_cells = np.unique((mv // cell).astype(np.int64) * cols + (mu // cell).astype(np.int64))
    cpad = int(np.ceil(3.0 * tol))
    padded = cv2.copyMakeBorder(
        (~mask_c).astype(np.uint8), cpad, cpad, cpad, cpad, cv2.BORDER_CONSTANT, value=1
    )
    dtp = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    close = (1.0 / (1.0 + (dtp / tol) ** 2)).astype(np.float32)
    depth_c = None
    depth_points = None
    if depth is not None:
        d = np.asarray(depth, np.float32)
        if d.shape != mask.shape:
            raise ValueError(f"view {view.cam_id}: depth shape {d.shape} != mask {mask.shape}")
        dc = cv2.warpAffine(np.where(mask, d, 0.0).astype(np.float32), A, (w, h),
                            flags=cv2.INTER_NEAREST)
        dc[~mask_c] = 0.0
        pv, pu = np.nonzero(dc > 0)
        if len(pu) >= 10:
            depth_c = dc
            stepd = max(1, len(pu) // cfg.n_depth_points)
            pu, pv = pu[::stepd], pv[::stepd]
            z = dc[pv, pu].astype(np.float64)
            Kc = crop_cam.K
            x = (pu - Kc[0, 2]) / Kc[0, 0] * z
            y = (pv - Kc[1, 2]) / Kc[1, 1] * z
            depth_points = np.stack([x, y, z], axis=1)
    return _ViewData(
        camera=crop_cam,
        T_cam_from_world=cam.T_cam_from_world,
        mask=mask_c,
        dt=dt,
        gx=gx.astype(np.float32),
        gy=gy.astype(np.float32),
        mask_points=mask_points,
        cell=cell,
        cell_shape=(rows, cols),
        mask_cells=mask_cells,
        tol_px=tol,
        depth=depth_c,
        depth_points=depth_points,
        area_px=float(xs.size),
        close=close,
        close_pad=cpad,
    )


class ClassicalSession:
    """Prepared views of one instance; see `toolsight.pose.backends.CoarseSession`."""

    def __init__(
        self,
        config: ClassicalBackendConfig,
        renderer: Renderer,
        mesh_key: str,
        model: _Model,
        views: list[_ViewData],
    ) -> None:
        self.config = config
        self.renderer = renderer
        self.mesh_key = mesh_key
        self.model = model
        self.views = views

    @property
    def n_views(self) -> int:
        return len(self.views)

    @property
    def has_depth(self) -> list[bool]:
        return [v.depth_points is not None for v in self.views]

    # -- pre-score ----------------------------------------------------------------------------

    def _point_score(self, vi: int, T: np.ndarray) -> np.ndarray:
        """Precision x coverage of projected model points in view `vi`; T (N, 4, 4) -> (N,)."""
        vd = self.views[vi]
        P = self.model.points[: self.config.n_prescore_points].astype(np.float32)
        T32 = T.astype(np.float32)
        X = np.matmul(P, np.swapaxes(T32[:, :3, :3], 1, 2)) + T32[:, None, :3, 3]
        K = vd.camera.K
        z = np.maximum(X[..., 2], np.float32(1.0))
        u = X[..., 0] / z * np.float32(K[0, 0]) + np.float32(K[0, 2])
        v = X[..., 1] / z * np.float32(K[1, 1]) + np.float32(K[1, 2])
        n = len(T)
        # precision: tolerant closeness 1 / (1 + (d / tol)^2), nearest-pixel lookup
        hc, wc = vd.close.shape
        iu = np.rint(u).astype(np.int64) + vd.close_pad
        iv = np.rint(v).astype(np.int64) + vd.close_pad
        inside = (iu >= 0) & (iu < wc) & (iv >= 0) & (iv < hc) & (X[..., 2] > 1.0)
        flat = np.where(inside, iv * wc + iu, 0)
        precision = np.where(inside, vd.close.reshape(-1)[flat], 0.0).mean(axis=1)
        # coverage: fraction of the mask's coarse cells hit by a projected point
        rows, cols = vd.cell_shape
        cu = np.floor(u / np.float32(vd.cell)).astype(np.int64)
        cv = np.floor(v / np.float32(vd.cell)).astype(np.int64)
        ok = (cu >= 0) & (cu < cols) & (cv >= 0) & (cv < rows) & inside
        cell = np.where(ok, np.arange(n)[:, None] * (rows * cols) + cv * cols + cu, n * rows * cols)
        hit = np.bincount(cell.reshape(-1), minlength=n * rows * cols + 1)[:-1] > 0
        coverage = hit.reshape(n, rows * cols)[:, vd.mask_cells].mean(axis=1)
        score = precision * coverage
        if vd.depth_points is not None:
            # observed surface points must lie on the model: distance field of the model
            Q = vd.depth_points.astype(np.float32)
            q = np.matmul(Q[None] - T32[:, None, :3, 3], T32[:, :3, :3])  # R^T (Q - t)
            dq, _ = self.model.field.lookup(q, gradient=False)
            tol_d = np.float32(self.config.prescore_depth_tolerance_mm)
            score = score * np.mean(1.0 / (1.0 + (dq / tol_d) ** 2), axis=1)
        return np.asarray(score, dtype=np.float64)

    def prescore(self, T_cam_from_obj: np.ndarray) -> np.ndarray:
        """(N, V, 4, 4) -> (N, V) precision x coverage in [0, 1] (no rendering)."""
        T = np.asarray(T_cam_from_obj, dtype=np.float64)
        return np.stack([self._point_score(v, T[:, v]) for v in range(self.n_views)], axis=1)

    # -- refinement ---------------------------------------------------------------------------

    def refine(self, view_index: int, T_cam_from_obj: np.ndarray) -> RefineOutput:
        """Damped Gauss-Newton on the robust 2D chamfer (+ depth point-to-plane), batched over
        the N hypotheses; see the module docstring."""
        cfg = self.config
        vd = self.views[view_index]
        T = np.array(T_cam_from_obj, dtype=np.float64)
        n = len(T)
        max_rot = np.radians(cfg.max_step_deg)
        max_t = cfg.max_step_frac * self.model.diameter
        H = np.zeros((n, 6, 6))
        for _ in range(max(cfg.gn_steps, 1)):
            H, g = self._normal_equations(vd, T)
            if cfg.gn_steps == 0:
                break
            diag = np.einsum("nii->ni", H)
            A = H + cfg.damping * (diag[:, :, None] * np.eye(6)) + 1e-9 * np.eye(6)
            delta = -np.linalg.solve(A, g[..., None])[..., 0]
            rn = np.linalg.norm(delta[:, :3], axis=1)
            tn = np.linalg.norm(delta[:, 3:], axis=1)
            f = np.minimum(
                1.0, np.minimum(max_rot / np.maximum(rn, 1e-12), max_t / np.maximum(tn, 1e-12))
            )
            T = _apply_update(T, delta * f[:, None])
        weight = np.full(n, np.sqrt(vd.area_px))
        return RefineOutput(T_cam_from_obj=T, weight=weight, information=H)

    def _normal_equations(self, vd: _ViewData, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton matrix (n, 6, 6) and gradient (n, 6) of the view's robust cost."""
        cfg = self.config
        K = vd.camera.K
        P, Nrm = self.model.points, self.model.normals
        c = cfg.refine_tolerance_px
        n = len(T)
        X = _transform(T, P)  # (n, P, 3)
        a = X - T[:, None, :3, 3]
        uv, _ = _project(K, X)
        Jp = _proj_jacobian(K, X)  # (n, P, 2, 3)
        # (A) projected points outside the mask move towards it
        d, grad = _dt_lookup(vd, uv)
        gA = grad[..., 0:1] * Jp[..., 0, :] + grad[..., 1:2] * Jp[..., 1, :]  # (n, P, 3)
        blocks_J = [_twist_rows(gA, a)]
        blocks_r = [d]
        blocks_w = [_cauchy(d, c) / len(P)]
        # (B) every sampled mask pixel pulls its nearest projected point
        q = vd.mask_points  # (M, 2)
        d2 = (uv * uv).sum(axis=2)[:, None, :] - 2.0 * np.matmul(q, np.swapaxes(uv, 1, 2))
        nn = np.argmin(d2, axis=2)  # (n, M)
        idx = np.arange(n)[:, None]
        rB = uv[idx, nn] - q[None]  # (n, M, 2)
        JpB = Jp[idx, nn]  # (n, M, 2, 3)
        aB = a[idx, nn][:, :, None, :]  # (n, M, 1, 3)
        JB = _twist_rows(JpB, np.broadcast_to(aB, JpB.shape))  # (n, M, 2, 6)
        wB = _cauchy(np.hypot(rB[..., 0], rB[..., 1]), c) / len(q)
        blocks_J.append(JB.reshape(n, -1, 6))
        blocks_r.append(rB.reshape(n, -1))
        blocks_w.append(np.repeat(wB, 2, axis=1))
        # (C) observed depth points onto the model surface (distance field), scaled to px
        if vd.depth_points is not None and cfg.depth_weight > 0:
            Q = vd.depth_points  # (L, 3) camera frame
            aq = Q[None] - T[:, None, :3, 3]  # (n, L, 3)
            q = np.matmul(aq, T[:, :3, :3])  # object frame: R^T (Q - t)
            dC, gobj = self.model.field.lookup(q, gradient=True)
            assert gobj is not None
            gcam = np.matmul(gobj, np.swapaxes(T[:, :3, :3], 1, 2))  # R g
            s = K[0, 0] / np.maximum(Q[:, 2], 1.0)  # mm -> px at the point's depth
            # q' = R^T exp(-w) (Q - t - v): d r / d w = g x a, d r / d v = -g (camera axes)
            gx_, gy_, gz_ = gcam[..., 0], gcam[..., 1], gcam[..., 2]
            ax_, ay_, az_ = aq[..., 0], aq[..., 1], aq[..., 2]
            JC = np.stack(
                [gy_ * az_ - gz_ * ay_, gz_ * ax_ - gx_ * az_, gx_ * ay_ - gy_ * ax_,
                 -gx_, -gy_, -gz_], axis=-1
            ) * s[None, :, None]
            blocks_J.append(JC)
            blocks_r.append(dC * s[None])
            blocks_w.append(cfg.depth_weight * _cauchy(dC, cfg.depth_tolerance_mm) / len(Q))
        J = np.concatenate(blocks_J, axis=1)
        r = np.concatenate(blocks_r, axis=1)
        w = np.concatenate(blocks_w, axis=1)
        Jw = J * w[..., None]
        H = np.matmul(np.swapaxes(Jw, 1, 2), J)
        g = np.matmul(r[:, None, :], Jw)[:, 0]
        return H, g

    # -- render-and-compare -------------------------------------------------------------------

    def score(self, T_cam_from_obj: np.ndarray) -> np.ndarray:
        """(N, V, 4, 4) -> (N, V) tolerant silhouette F-measure (x depth agreement) in [0, 1]
        from renders of every (hypothesis, view) pair (one batched render call)."""
        cfg = self.config
        T = np.asarray(T_cam_from_obj, dtype=np.float64)
        n, V = T.shape[:2]
        items = [[RenderItem(self.mesh_key, T[i, v], 1)] for i in range(n) for v in range(V)]
        cams = [self.views[v].camera for _ in range(n) for v in range(V)]
        outs = _render_many(self.renderer, items, cams)
        out = np.zeros((n, V))
        tol = cfg.score_tolerance_px
        for i in range(n):
            for v in range(V):
                out[i, v] = _compare(outs[i * V + v], self.views[v], tol, cfg)
        return out


def _render_many(
    renderer: Renderer, items: list[list[RenderItem]], cams: list[Camera]
) -> list[RenderOutput]:
    many = getattr(renderer, "render_many", None)
    if callable(many):
        result: list[RenderOutput] = many(items, cams, rgb=False, normals=False)
        return result
    return [renderer.render(it, c, rgb=False, normals=False) for it, c in zip(items, cams,
                                                                           strict=True)]


def _compare(r: RenderOutput, vd: _ViewData, tol: float, cfg: ClassicalBackendConfig) -> float:
    rm = r.mask
    n_r = int(rm.sum())
    if n_r == 0:
        return 0.0
    precision = float(np.mean(vd.dt[rm] <= tol))
    dt_r = cv2.distanceTransform((~rm).astype(np.uint8), cv2.DIST_L2, 3)
    recall = float(np.mean(dt_r[vd.mask] <= tol))
    f = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    if vd.depth is None or cfg.score_depth_weight == 0:
        return f
    obs = vd.depth > 0
    n_obs = int(obs.sum())
    if n_obs == 0:
        return f
    both = obs & rm
    agree = np.abs(r.depth[both] - vd.depth[both]) <= cfg.score_depth_tolerance_mm
    depth_score = float(agree.sum()) / n_obs
    return (1.0 - cfg.score_depth_weight) * f + cfg.score_depth_weight * depth_score


__all__ = ["ClassicalBackend", "ClassicalBackendConfig", "ClassicalSession"]
