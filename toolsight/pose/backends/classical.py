"""Training-free coarse-pose backend: silhouette (+ depth) alignment without learned weights.

Three levels of cost, used by `toolsight.pose.coarse` in that order:

- `prescore` (no rendering): model surface points are projected with every hypothesis into
  every view's mask crop. Silhouette score = precision x coverage: precision is the mean
  tolerant closeness 1 / (1 + (d / tol)^2) of the projected points to the mask (d from the
  mask's distance transform, tol a fraction of the mask's size: thin instruments have
  silhouettes a few pixels wide, so raw IoU would be ~0 for any hypothesis a few degrees off),
  coverage is the fraction of coarse mask cells hit by a projected point. With depth it is
  multiplied by the mean closeness of the masked, back-projected depth points to the model
  surface, read from a precomputed distance field of the model (no nearest-neighbour search).
- `refine` (no rendering): per view, damped Gauss-Newton steps on a robust (Cauchy) cost:
  (A) projected model points outside the mask move along the distance-transform gradient,
  (B) every sampled mask pixel pulls its nearest projected model point (a 2D chamfer), and
  (C) with depth, observed surface points move onto the model surface (distance field),
  residuals in mm scaled to pixels at the point's depth. All hypotheses of a view are solved in
  one batch; the last Gauss-Newton matrix is the view's information for multi-view fusion.
- `score` (render-and-compare): the rendered silhouette of each (hypothesis, view) is compared
  to the mask with a tolerant F-measure (precision / recall within `score_tolerance_px` by
  distance transforms) and, with depth, the fraction of masked depth pixels whose rendered depth
  agrees within `score_depth_tolerance_mm`.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from toolsight.config_checks import check_at_least, check_fraction, check_positive
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import rotation_exp
from toolsight.instruments.instrument import Instrument
from toolsight.pose.backends.base import RefineOutput, SessionInputs
from toolsight.pose.types import PoseView
from toolsight.render.base import Renderer, RenderItem, RenderOutput
from toolsight.windows import cut_window


@dataclass(frozen=True)
class ClassicalBackendConfig:
    """Options of the classical backend (pixels are working-crop pixels, see `max_crop_px`).

    Attributes:
        n_points: model surface points projected per hypothesis in the refinement.
        n_prescore_points: the first this many of them are used by the pre-score.
        n_mask_points: mask pixels sampled per view for the coverage term of the refinement.
        n_depth_points: masked depth pixels back-projected per view.
        n_prescore_depth_points: about this many of them are used by the pre-score.
        max_crop_px: longest side of a view's working crop; larger crops are downscaled by an
            integer factor.
        crop_margin: crop margin around the mask bbox, as a fraction of its longest side.
        prescore_tolerance: pre-score tolerance as a fraction of the mask bbox diagonal.
        prescore_depth_tolerance_mm: tolerance of the pre-score's depth term, mm.
        coverage_cell_px: cell size of the pre-score's coverage grid, px.
        gn_steps: Gauss-Newton steps per `refine` call.
        refine_tolerance_px: robust (Cauchy) scale of the 2D residuals, px.
        depth_tolerance_mm: robust (Cauchy) scale of the depth residuals, mm.
        depth_weight: weight of the depth term relative to the silhouette terms.
        free_depth_offset: let each view's depth shift along its rays (one offset per view and
            hypothesis, at most `max_depth_offset_mm`): depth then informs the shape and
            orientation but not the distance along the view's rays, which the other views'
            silhouettes fix. Metal surfaces give biased depth (multipath) and the bias would
            otherwise pull the pose along every view's rays.
        damping: Levenberg-Marquardt damping, relative to the Gauss-Newton diagonal.
        max_step_deg, max_step_frac: largest rotation (deg) and translation (fraction of the
            diameter) of one Gauss-Newton step.
        score_tolerance_px: distance within which a rendered / mask pixel counts as matched.
        score_depth_tolerance_mm: depth difference within which rendered and observed agree.
        score_depth_weight: weight of depth agreement in the score (views with depth).
        field_voxel_frac: voxel size of the model distance field as a fraction of the diameter
            (clipped to 0.5-2 mm).
        model_seed: seed of the deterministic model surface sampling.
        cache_size: instruments whose samples and distance fields are kept.
    """

    n_points: int = 160
    n_prescore_points: int = 160
    n_mask_points: int = 96
    n_depth_points: int = 96
    n_prescore_depth_points: int = 48
    max_crop_px: int = 192
    crop_margin: float = 0.2
    prescore_tolerance: float = 0.06
    prescore_depth_tolerance_mm: float = 4.0
    coverage_cell_px: float = 4.0
    gn_steps: int = 3
    refine_tolerance_px: float = 4.0
    depth_tolerance_mm: float = 5.0
    depth_weight: float = 4.0
    free_depth_offset: bool = True
    max_depth_offset_mm: float = 15.0
    damping: float = 1e-2
    max_step_deg: float = 20.0
    max_step_frac: float = 0.2
    score_tolerance_px: float = 1.0
    score_depth_tolerance_mm: float = 5.0
    score_depth_weight: float = 0.4
    field_voxel_frac: float = 1.0 / 160.0
    model_seed: int = 0
    cache_size: int = 16

    def __post_init__(self) -> None:
        counts = (
            "n_points",
            "n_prescore_points",
            "n_mask_points",
            "n_depth_points",
            "n_prescore_depth_points",
            "max_crop_px",
            "cache_size",
        )
        check_at_least(self, 1, *counts)
        if self.n_prescore_points > self.n_points:
            raise ValueError(
                f"n_prescore_points ({self.n_prescore_points}) must be <= n_points "
                f"({self.n_points})"
            )
        check_at_least(self, 16, "max_crop_px")
        check_at_least(self, 1, "gn_steps")
        positive = (
            "prescore_tolerance",
            "prescore_depth_tolerance_mm",
            "coverage_cell_px",
            "refine_tolerance_px",
            "depth_tolerance_mm",
            "score_tolerance_px",
            "score_depth_tolerance_mm",
            "max_step_deg",
            "max_step_frac",
            "field_voxel_frac",
            "max_depth_offset_mm",
        )
        check_positive(self, *positive)
        check_at_least(self, 0, "depth_weight", "damping", "crop_margin")
        check_fraction(self, "score_depth_weight")


# -- model: surface samples and distance field ---------------------------------------------------


@dataclass
class DistanceField:
    """Unsigned distance to a model surface on a voxel grid (object frame, mm).

    Attributes:
        origin: (3,) centre of voxel (0, 0, 0), mm.
        voxel: voxel size, mm.
        data: (X, Y, Z, 4) float32: distance (mm) and its gradient (3,).
    """

    origin: np.ndarray
    voxel: float
    data: np.ndarray

    def _index(self, q: np.ndarray) -> np.ndarray:
        shape = self.data.shape[:3]
        f = (q - self.origin.astype(q.dtype)) * q.dtype.type(1.0 / self.voxel) + 0.5
        i0 = np.clip(f[..., 0], 0, shape[0] - 1).astype(np.intp)
        i1 = np.clip(f[..., 1], 0, shape[1] - 1).astype(np.intp)
        i2 = np.clip(f[..., 2], 0, shape[2] - 1).astype(np.intp)
        return (i0 * shape[1] + i1) * shape[2] + i2

    def distance(self, q: np.ndarray) -> np.ndarray:
        """Distance (mm) at object-frame points q (..., 3), nearest voxel; points beyond the
        grid (which extends >= 16 mm past the model) read the nearest border voxel."""
        return self.dist.reshape(-1)[self._index(q)]

    def lookup(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (mm) and its gradient (..., 3) at object-frame points q (..., 3)."""
        vals = self.data.reshape(-1, 4)[self._index(q)].astype(np.float64)
        return vals[..., 0], vals[..., 1:]

    @property
    def dist(self) -> np.ndarray:
        """(X, Y, Z) float32 distances, mm (a view of `data`)."""
        return self._dist

    def __post_init__(self) -> None:
        self._dist = np.ascontiguousarray(self.data[..., 0])


def model_distance_field(
    instrument: Instrument, rng: np.random.Generator, voxel_frac: float = 1.0 / 160.0
) -> DistanceField:
    """Distance field of the instrument surface: the Euclidean distance transform of the
    voxelised surface, made exact (to dense surface samples) within 3 voxels of the surface.

    Voxel size = clip(voxel_frac * diameter, 0.5, 2) mm; the grid extends 16 mm (at least 4
    voxels) beyond the model's bounding box.
    """
    from scipy import ndimage
    from scipy.spatial import cKDTree

    mesh = instrument.mesh
    voxel = float(np.clip(voxel_frac * instrument.diameter, 0.5, 2.0))
    pad = max(16.0, 4 * voxel)
    lo = np.asarray(mesh.bounds[0], dtype=np.float64) - pad
    hi = np.asarray(mesh.bounds[1], dtype=np.float64) + pad
    shape = np.ceil((hi - lo) / voxel).astype(int) + 1
    n = int(np.clip(float(mesh.area) / (0.5 * voxel) ** 2, 5_000, 200_000))
    pts, _ = instrument.points_with_normals(n, rng)
    idx = np.clip(np.rint((pts - lo) / voxel).astype(int), 0, shape - 1)
    occ = np.zeros(tuple(shape), dtype=bool)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    dist = ndimage.distance_transform_edt(~occ, sampling=voxel).astype(np.float32)
    band = dist <= 3.0 * voxel
    exact, _ = cKDTree(pts).query(lo + np.argwhere(band) * voxel, k=1)
    dist[band] = exact.astype(np.float32)
    grad = np.stack(np.gradient(dist, voxel), axis=-1)
    data = np.concatenate([dist[..., None], grad], axis=-1).astype(np.float32)
    return DistanceField(lo, voxel, data)


@dataclass
class _Model:
    points: np.ndarray  # (P, 3) float64 mm, object frame
    diameter: float
    field: DistanceField


# -- views ---------------------------------------------------------------------------------------


@dataclass
class _ViewData:
    """One view prepared for alignment; pixel quantities are in crop pixels of `camera`."""

    camera: Camera  # crop camera (ideal pinhole, crop K and size)
    mask: np.ndarray  # (h, w) bool
    in_image: np.ndarray  # (h, w) bool, crop pixels inside the image
    dt: np.ndarray  # (h, w) float32 distance to the mask (0 inside and outside the image)
    dtg: np.ndarray  # (h + 2 pad, w + 2 pad, 3) float32 distance and gradient, padded
    dtg_pad: int
    close: np.ndarray  # (h + 2 cpad, w + 2 cpad) float32 pre-score closeness to the mask
    close_pad: int
    mask_points: np.ndarray  # (M, 2) float64
    cell: float  # coverage cell size
    cell_shape: tuple[int, int]  # (rows, cols) of the coverage grid
    mask_cells: np.ndarray  # (C,) int64 flat indices of cells touched by the mask
    depth: np.ndarray | None  # (h, w) float32 mm, masked, 0 = missing
    depth_points: np.ndarray | None  # (L, 3) float64 camera frame, mm
    area_px: float  # mask area in full-image pixels


def _aligned_empty(shape: tuple[int, ...], dtype: type, align: int = 64) -> np.ndarray:
    """Uninitialised C-contiguous array whose data starts at a multiple of `align` bytes."""
    dt = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dt.itemsize
    buf = np.empty(nbytes + align, np.uint8)
    off = (-buf.ctypes.data) % align
    return buf[off : off + nbytes].view(dt).reshape(shape)


def exact_distance_transform(outside: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance (px) of every pixel to the nearest zero pixel of `outside`.

    Args:
        outside: (H, W) bool or uint8; nonzero pixels get their distance to the nearest zero.
    Returns:
        (H, W) float32 distances, 0 at zero pixels.

    `cv2.distanceTransform(..., DIST_L2, DIST_MASK_PRECISE)` (measured with OpenCV 5.1.0) rounds
    differently depending on where its output buffer starts modulo 32 bytes (an unaligned SIMD
    head: measured up to 8 distinct results, 1 ulp apart, for one input), and numpy places
    fresh arrays at 16-byte boundaries that change with the allocation history. Writing into a
    64-byte aligned buffer makes the result a function of the input alone, so that repeated
    poses in one process and in a fresh process agree bit for bit.
    """
    src = np.ascontiguousarray(outside, dtype=np.uint8)
    if src.ndim != 2:
        raise ValueError(f"outside must have shape (H, W), got {src.shape}")
    dst = _aligned_empty(src.shape, np.float32)
    out: np.ndarray = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE, dst=dst)
    return out


def _prepare_view(view: PoseView, cfg: ClassicalBackendConfig, use_depth: bool) -> _ViewData:
    cam = view.camera
    mask = np.asarray(view.mask, dtype=bool)
    depth = None if (not use_depth or view.depth is None) else np.asarray(view.depth, np.float32)
    if cam.has_distortion:  # work on ideal pixels
        mask = cam.undistort_image(mask.astype(np.uint8), cv2.INTER_NEAREST) > 0
        if depth is not None:
            depth = cam.undistort_image(depth, cv2.INTER_NEAREST)
        cam = cam.undistorted()
    x, y, bw, bh = cv2.boundingRect(mask.astype(np.uint8))
    if bw == 0 or bh == 0:
        raise ValueError(f"view {view.cam_id}: mask is empty")
    pad = int(np.ceil(cfg.crop_margin * max(bw, bh))) + 6
    W, H = bw + 2 * pad, bh + 2 * pad
    k = max(1, int(np.ceil(max(W, H) / cfg.max_crop_px)))  # integer downscale: exact mapping
    W, H = -(-W // k) * k, -(-H // k) * k
    left, top = x - pad, y - pad
    crop_cam = cam.crop(left, top, W // k, H // k, 1.0 / k)
    h, w = H // k, W // k
    # one window with a border of `dpad` crop pixels, so that distances stay meaningful for
    # projections beyond the crop; pixels outside the image count as "could be the object"
    dpad = max(16, max(h, w) // 2)
    Lb, Tb, Wb, Hb = left - dpad * k, top - dpad * k, W + 2 * dpad * k, H + 2 * dpad * k
    big: np.ndarray = cut_window(mask, Lb, Tb, Wb, Hb).astype(np.float32)
    in_img: np.ndarray = np.zeros((Hb, Wb), np.float32)
    in_img[max(0, -Tb) : max(0, mask.shape[0] - Tb), max(0, -Lb) : max(0, mask.shape[1] - Lb)] = 1
    if k > 1:
        # block means; keep thin structures (a 1 px line covers 1/k of a block)
        big = cv2.resize(big, (Wb // k, Hb // k), interpolation=cv2.INTER_AREA)
        in_img = cv2.resize(in_img, (Wb // k, Hb // k), interpolation=cv2.INTER_AREA)
    mask_big = big > 0.5 / k
    in_big = in_img > 0.5
    allowed = mask_big | ~in_big
    dtp = exact_distance_transform(~allowed)
    gy, gx = np.gradient(dtp)
    dtg = np.stack([dtp, gx, gy], axis=-1).astype(np.float32)
    inner = (slice(dpad, dpad + h), slice(dpad, dpad + w))
    mask_c = mask_big[inner]
    in_image = in_big[inner]
    dt = np.ascontiguousarray(dtp[inner], dtype=np.float32)
    mv, mu = np.nonzero(mask_c)
    step = max(1, len(mu) // cfg.n_mask_points)
    mask_points = np.stack([mu[::step], mv[::step]], axis=1).astype(np.float64)
    tol = max(2.0, cfg.prescore_tolerance * float(np.hypot(bw, bh)) / k)
    cpad = min(dpad, int(np.ceil(3.0 * tol)))
    close = dtp[dpad - cpad : dpad + h + cpad, dpad - cpad : dpad + w + cpad]
    close = (1.0 / (1.0 + (close / tol) ** 2)).astype(np.float32)
    cell = float(cfg.coverage_cell_px)
    rows, cols = int(np.ceil(h / cell)), int(np.ceil(w / cell))
    mask_cells = np.unique((mv // cell).astype(np.int64) * cols + (mu // cell).astype(np.int64))
    depth_c = depth_points = None
    if depth is not None:
        if depth.shape != mask.shape:
            raise ValueError(f"view {view.cam_id}: depth shape {depth.shape} != {mask.shape}")
        depth_c, depth_points = _view_depth(
            mask, depth, cam.K, (x, y, bw, bh), (left, top, W, H), k, mask_c, cfg.n_depth_points
        )
    return _ViewData(
        camera=crop_cam,
        mask=mask_c,
        in_image=in_image,
        dt=dt,
        dtg=dtg,
        dtg_pad=dpad,
        close=close,
        close_pad=cpad,
        mask_points=mask_points,
        cell=cell,
        cell_shape=(rows, cols),
        mask_cells=mask_cells,
        depth=depth_c,
        depth_points=depth_points,
        area_px=float(np.count_nonzero(mask)),
    )


def _view_depth(
    mask: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    box_xywh: tuple[int, int, int, int],
    crop_xywh: tuple[int, int, int, int],
    k: int,
    mask_c: np.ndarray,
    n_points: int,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The masked depth of a view in its crop (every k-th pixel, (h, w) float32 mm, 0 outside
    `mask_c`) and up to about `n_points` of its masked depth pixels back-projected with K
    ((L, 3) float64 camera frame, mm); (None, None) with fewer than 10 such pixels.

    `mask` / `depth` are (H, W) image-size arrays, `box_xywh` the mask's bounding box and
    `crop_xywh` (left, top, W, H) the crop window in image pixels."""
    x, y, bw, bh = box_xywh
    left, top, W, H = crop_xywh
    h, w = mask_c.shape
    box = (slice(y, y + bh), slice(x, x + bw))
    ys, xs = np.nonzero(mask[box] & (depth[box] > 0))
    if len(xs) < 10:
        return None, None
    stepd = max(1, len(xs) // n_points)
    xs, ys = xs[::stepd] + x, ys[::stepd] + y
    z = depth[ys, xs].astype(np.float64)
    depth_points = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], axis=1)
    dfull = np.where(cut_window(mask, left, top, W, H), cut_window(depth, left, top, W, H), 0.0)
    depth_c = dfull[k // 2 :: k, k // 2 :: k][:h, :w].astype(np.float32)
    depth_c[~mask_c] = 0.0
    return depth_c, depth_points


# -- small numerical helpers ---------------------------------------------------------------------


def _cross(a: np.ndarray, g: np.ndarray) -> np.ndarray:
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    gx, gy, gz = g[..., 0], g[..., 1], g[..., 2]
    return np.stack([ay * gz - az * gy, az * gx - ax * gz, ax * gy - ay * gx], axis=-1)


def _cauchy(r: np.ndarray, c: float) -> np.ndarray:
    return 1.0 / (1.0 + (r * (1.0 / c)) ** 2)


# (Jacobian (n, Vs, R, 7), residuals (n, Vs, R), weights (n, Vs, R)) of one block of rows
_Terms = tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass
class _Projection:
    """The model points of (n, Vs) poses in the views' crop cameras: a = R X (n, Vs, P, 3),
    pixels u, v, 1 / z and x / z, y / z (n, Vs, P); fx, fy (Vs, 1)."""

    a: np.ndarray
    u: np.ndarray
    v: np.ndarray
    iz: np.ndarray
    xz: np.ndarray
    yz: np.ndarray
    fx: np.ndarray
    fy: np.ndarray


# -- backend ---------------------------------------------------------------------------------------


class ClassicalBackend:
    """Training-free coarse-pose backend (see the module docstring).

    Keeps a small cache of per-instrument surface samples and distance fields keyed by
    `Instrument.mesh_hash` (the field takes ~0.3-3 s to build once per instrument).
    """

    name = "classical"

    def __init__(self, config: ClassicalBackendConfig | None = None) -> None:
        self.config = config or ClassicalBackendConfig()
        self._models: OrderedDict[str, _Model] = OrderedDict()

    def model(self, instrument: Instrument) -> _Model:
        """Cached surface samples and distance field of `instrument` (built on first use)."""
        key = instrument.mesh_hash
        m = self._models.get(key)
        if m is not None:
            self._models.move_to_end(key)
            return m
        rng = np.random.default_rng(self.config.model_seed)
        pts = instrument.points(self.config.n_points, rng)
        field = model_distance_field(instrument, rng, self.config.field_voxel_frac)
        m = _Model(np.asarray(pts, np.float64), float(instrument.diameter), field)
        self._models[key] = m
        while len(self._models) > self.config.cache_size:
            self._models.popitem(last=False)
        return m

    def open_session(self, inputs: SessionInputs) -> ClassicalSession:
        """Prepare the views (crops, distance transforms, depth points); uploads the mesh
        (`SessionInputs.upload_mesh`)."""
        inputs.upload_mesh()
        data = [_prepare_view(v, self.config, inputs.use_depth) for v in inputs.views]
        model = self.model(inputs.instrument)
        return ClassicalSession(self.config, inputs.renderer, inputs.mesh_key, model, data)


@dataclass
class _Packed:
    """All views' lookup tables packed into flat buffers, for view-batched numpy code."""

    K: np.ndarray  # (V, 4) fx, fy, cx, cy of the crop cameras
    dtg: np.ndarray  # (sum of padded pixels, 3) distance to the mask and its gradient
    dtg_off: np.ndarray  # (V,) int offsets into `dtg`
    dtg_w: np.ndarray  # (V,) padded widths
    dtg_h: np.ndarray  # (V,) padded heights
    dtg_pad: np.ndarray  # (V,) pads
    close: np.ndarray  # (sum,) pre-score closeness
    close_off: np.ndarray
    close_w: np.ndarray
    close_h: np.ndarray
    close_pad: np.ndarray
    cell_inv: np.ndarray  # (V,) 1 / cell size
    cell_rows: np.ndarray  # (V,)
    cell_cols: np.ndarray  # (V,)
    cell_off: np.ndarray  # (V,) offsets of the views' cells in one index space
    n_cells: int
    mask_cells: np.ndarray  # (C,) global cell indices of mask cells, grouped by view
    mask_cells_start: np.ndarray  # (V,) segment starts in `mask_cells`
    mask_cells_count: np.ndarray  # (V,)
    mask_points: np.ndarray  # (V, M, 2), padded
    mask_valid: np.ndarray  # (V, M) float64 1 / count or 0
    depth_points: np.ndarray | None  # (V, L, 3), padded; None when no view has depth
    depth_valid: np.ndarray | None  # (V, L) float64 1 / count or 0
    depth_any: np.ndarray  # (V,) bool


def _pack(views: list[_ViewData]) -> _Packed:
    V = len(views)

    def flat_maps(maps: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        sizes = np.array([m.shape[0] * m.shape[1] for m in maps])
        off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.intp)
        tail = maps[0].shape[2:]
        return np.concatenate([m.reshape((-1,) + tail) for m in maps]), off

    dtg, dtg_off = flat_maps([v.dtg for v in views])
    close, close_off = flat_maps([v.close for v in views])
    rows = np.array([v.cell_shape[0] for v in views])
    cols = np.array([v.cell_shape[1] for v in views])
    cell_off = np.concatenate([[0], np.cumsum(rows * cols)[:-1]]).astype(np.intp)
    mask_cells = np.concatenate([v.mask_cells + o for v, o in zip(views, cell_off, strict=True)])
    counts = np.array([len(v.mask_cells) for v in views])
    M = max(len(v.mask_points) for v in views)
    mask_points = np.zeros((V, M, 2))
    mask_valid = np.zeros((V, M))
    for i, v in enumerate(views):
        mask_points[i, : len(v.mask_points)] = v.mask_points
        mask_valid[i, : len(v.mask_points)] = 1.0 / len(v.mask_points)
    depth_any = np.array([v.depth_points is not None for v in views])
    depth_points = depth_valid = None
    if depth_any.any():
        L = max(len(v.depth_points) for v in views if v.depth_points is not None)
        depth_points = np.zeros((V, L, 3))
        depth_points[..., 2] = 1.0
        depth_valid = np.zeros((V, L))
        for i, v in enumerate(views):
            if v.depth_points is not None:
                depth_points[i, : len(v.depth_points)] = v.depth_points
                depth_valid[i, : len(v.depth_points)] = 1.0 / len(v.depth_points)
    return _Packed(
        K=np.array(
            [
                [v.camera.K[0, 0], v.camera.K[1, 1], v.camera.K[0, 2], v.camera.K[1, 2]]
                for v in views
            ]
        ),
        dtg=dtg,
        dtg_off=dtg_off,
        dtg_w=np.array([v.dtg.shape[1] for v in views]),
        dtg_h=np.array([v.dtg.shape[0] for v in views]),
        dtg_pad=np.array([v.dtg_pad for v in views]),
        close=close,
        close_off=close_off,
        close_w=np.array([v.close.shape[1] for v in views]),
        close_h=np.array([v.close.shape[0] for v in views]),
        close_pad=np.array([v.close_pad for v in views]),
        cell_inv=np.array([1.0 / v.cell for v in views]),
        cell_rows=rows,
        cell_cols=cols,
        cell_off=cell_off,
        n_cells=int((rows * cols).sum()),
        mask_cells=mask_cells.astype(np.intp),
        mask_cells_start=np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.intp),
        mask_cells_count=counts,
        mask_points=mask_points,
        mask_valid=mask_valid,
        depth_points=depth_points,
        depth_valid=depth_valid,
        depth_any=depth_any,
    )


class ClassicalSession:
    """Prepared views of one instance; implements `toolsight.pose.backends.CoarseSession`.

    All three operations are vectorised over the views as well as the hypotheses (each view
    is still refined on its own, in its own camera frame); `refine_all` is the batched form of
    `refine` that the driver uses when a backend offers it.
    """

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
        self._packed = _pack(views)
        # one render size for all views: one framebuffer group, one read-back per pass
        wr = max(v.mask.shape[1] for v in views)
        hr = max(v.mask.shape[0] for v in views)
        self._render_cams = [Camera(v.camera.K, wr, hr) for v in views]

    @property
    def n_views(self) -> int:
        return len(self.views)

    @property
    def has_depth(self) -> list[bool]:
        """Per view: whether depth points are used."""
        return [bool(x) for x in self._packed.depth_any]

    # -- pre-score --------------------------------------------------------------------------------

    def prescore(self, T_cam_from_obj: np.ndarray) -> np.ndarray:
        """(N, V, 4, 4) -> (N, V) cheap scores in [0, 1] (no rendering)."""
        pk = self._packed
        T = np.asarray(T_cam_from_obj, dtype=np.float32)
        n, V = T.shape[:2]
        P = self.model.points[: self.config.n_prescore_points].astype(np.float32)
        X = np.matmul(P, np.swapaxes(T[..., :3, :3], -1, -2)) + T[..., None, :3, 3]  # (n,V,P,3)
        K = pk.K.astype(np.float32)[:, :, None]  # (V, 4, 1)
        z = X[..., 2]
        iz = 1.0 / np.maximum(z, np.float32(1.0))
        u = X[..., 0] * iz * K[:, 0] + K[:, 2]
        v = X[..., 1] * iz * K[:, 1] + K[:, 3]
        # precision: tolerant closeness of the projected points to the mask
        cw, ch, cp = pk.close_w[:, None], pk.close_h[:, None], pk.close_pad[:, None]
        iu = np.rint(u).astype(np.intp) + cp
        iv = np.rint(v).astype(np.intp) + cp
        inside = (iu >= 0) & (iu < cw) & (iv >= 0) & (iv < ch) & (z > 1.0)
        flat = np.where(inside, pk.close_off[:, None] + iv * cw + iu, 0)
        precision = np.where(inside, pk.close[flat], 0.0).mean(axis=-1)  # (n, V)
        # coverage: fraction of the mask's coarse cells hit by a projected point
        ci = pk.cell_inv.astype(np.float32)[:, None]
        cu = np.floor(u * ci).astype(np.intp)
        cv = np.floor(v * ci).astype(np.intp)
        rows, cols = pk.cell_rows[:, None], pk.cell_cols[:, None]
        ok = (cu >= 0) & (cu < cols) & (cv >= 0) & (cv < rows) & inside
        nc = pk.n_cells
        cell = np.where(
            ok, np.arange(n)[:, None, None] * nc + pk.cell_off[:, None] + cv * cols + cu, n * nc
        )
        hit = np.bincount(cell.reshape(-1), minlength=n * nc + 1)[:-1].reshape(n, nc) > 0
        covered = np.add.reduceat(
            hit[:, pk.mask_cells].astype(np.float64), pk.mask_cells_start, axis=1
        )
        score = precision * covered / pk.mask_cells_count
        if pk.depth_points is not None and pk.depth_valid is not None:
            step = max(1, pk.depth_points.shape[1] // self.config.n_prescore_depth_points)
            Q = pk.depth_points[:, ::step].astype(np.float32)  # (V, L', 3)
            wq = pk.depth_valid[:, ::step]
            wq = wq / np.maximum(wq.sum(axis=1, keepdims=True), 1e-12)
            q = np.matmul(Q[None] - T[..., None, :3, 3], T[..., :3, :3])  # R^T (Q - t)
            dq = self.model.field.distance(q)
            c = np.float32(self.config.prescore_depth_tolerance_mm)
            fit = ((1.0 / (1.0 + (dq / c) ** 2)) * wq).sum(axis=-1)
            score = np.where(pk.depth_any, score * fit, score)
        return np.asarray(score, dtype=np.float64)

    # -- refinement -------------------------------------------------------------------------------

    def refine(self, view_index: int, T_cam_from_obj: np.ndarray) -> RefineOutput:
        """`gn_steps` damped Gauss-Newton steps of (N, 4, 4) hypotheses in view `view_index`;
        see the module docstring."""
        if not 0 <= view_index < self.n_views:
            raise ValueError(f"view_index must be in [0, {self.n_views}), got {view_index}")
        T = np.asarray(T_cam_from_obj, dtype=np.float64)[:, None]
        return self._refine(T, np.array([view_index]))[0]

    def refine_all(self, T_cam_from_obj: np.ndarray) -> list[RefineOutput]:
        """Batched `refine` of (N, V, 4, 4) hypotheses, each view in its own frame -> one
        `RefineOutput` per view (identical to calling `refine` per view)."""
        T = np.asarray(T_cam_from_obj, dtype=np.float64)
        return self._refine(T, np.arange(self.n_views))

    def _refine(self, T_in: np.ndarray, views: np.ndarray) -> list[RefineOutput]:
        cfg = self.config
        T = np.array(T_in, dtype=np.float64)  # (n, Vs, 4, 4)
        max_rot = np.radians(cfg.max_step_deg)
        max_t = cfg.max_step_frac * self.model.diameter
        # per (hypothesis, view) depth offset along the viewing rays (free_depth_offset)
        bias = np.zeros(T.shape[:2])
        eye = np.eye(7)
        H = np.zeros(T.shape[:2] + (7, 7))
        for _ in range(cfg.gn_steps):
            H, g = self._normal_equations(T, views, bias)
            diag = np.einsum("...ii->...i", H)
            A = H + cfg.damping * diag[..., None] * eye + 1e-9 * eye
            delta = -np.linalg.solve(A, g[..., None])[..., 0]
            rn = np.linalg.norm(delta[..., :3], axis=-1)
            tn = np.linalg.norm(delta[..., 3:6], axis=-1)
            f = np.minimum(1.0, np.minimum(max_rot / (rn + 1e-12), max_t / (tn + 1e-12)))
            delta *= f[..., None]
            T[..., :3, :3] = np.matmul(rotation_exp(delta[..., :3]), T[..., :3, :3])
            T[..., :3, 3] += delta[..., 3:6]
            bias = np.clip(bias + delta[..., 6], -cfg.max_depth_offset_mm, cfg.max_depth_offset_mm)
        # the pose's information with the depth offset marginalised out (Schur complement)
        hb = H[..., 6, 6]
        h = H[..., :6, 6]
        info = (
            H[..., :6, :6]
            - np.einsum("...i,...j->...ij", h, h)
            / np.maximum(hb, 1e-12)[..., None, None]
            * (hb > 0)[..., None, None]
        )
        out = []
        for j, vi in enumerate(views):
            weight = np.full(len(T), np.sqrt(self.views[vi].area_px))
            out.append(RefineOutput(T_cam_from_obj=T[:, j], weight=weight, information=info[:, j]))
        return out

    def _normal_equations(
        self, T: np.ndarray, views: np.ndarray, bias: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton matrices (n, Vs, 7, 7) and gradients (n, Vs, 7) of the views' robust
        costs for (n, Vs, 4, 4) poses and (n, Vs) depth offsets (mm, along the viewing rays);
        pose perturbation X' = exp(w) (X - t) + t + v (camera axes, rotation about the object
        origin), then the offset (zero rows unless `free_depth_offset` and depth)."""
        K = self._packed.K[views][:, :, None]  # (Vs, 4, 1)
        fx, fy, cx, cy = K[:, 0], K[:, 1], K[:, 2], K[:, 3]
        R = T[..., :3, :3]
        t = T[..., :3, 3]
        a = np.matmul(self.model.points, np.swapaxes(R, -1, -2))  # (n, Vs, P, 3)
        X = a + t[..., None, :]
        iz = 1.0 / np.maximum(X[..., 2], 1.0)
        xz, yz = X[..., 0] * iz, X[..., 1] * iz
        u = fx * xz + cx
        v = fy * yz + cy
        proj = _Projection(a, u, v, iz, xz, yz, fx, fy)
        blocks = [self._outside_terms(views, proj), *self._mask_terms(views, proj)]
        depth = self._depth_terms(views, R, t, bias, fx)
        if depth is not None:
            blocks.append(depth)
        J = np.concatenate([b[0] for b in blocks], axis=2)
        r = np.concatenate([b[1] for b in blocks], axis=2)
        w = np.concatenate([b[2] for b in blocks], axis=2)
        Jw = J * w[..., None]
        H = np.matmul(np.swapaxes(Jw, -1, -2), J)
        g = np.matmul(r[..., None, :], Jw)[..., 0, :]
        return H, g

    def _outside_terms(self, views: np.ndarray, p: _Projection) -> _Terms:
        """(A) projected points outside the mask move towards it (bilinear distance lookup)."""
        pk = self._packed
        pw, ph, pp = pk.dtg_w[views][:, None], pk.dtg_h[views][:, None], pk.dtg_pad[views][:, None]
        uu = np.clip(p.u + pp, 0.0, pw - 1.001)
        vv = np.clip(p.v + pp, 0.0, ph - 1.001)
        u0 = uu.astype(np.intp)
        v0 = vv.astype(np.intp)
        fu = (uu - u0)[..., None]
        fv = (vv - v0)[..., None]
        i00 = pk.dtg_off[views][:, None] + v0 * pw + u0
        tbl = pk.dtg
        top = tbl[i00] * (1 - fu) + tbl[i00 + 1] * fu
        bot = tbl[i00 + pw] * (1 - fu) + tbl[i00 + pw + 1] * fu
        dg = top * (1 - fv) + bot * fv  # (n, Vs, P, 3)
        d = dg[..., 0]
        gu, gv = dg[..., 1], dg[..., 2]
        fx, fy, iz = p.fx, p.fy, p.iz
        gA = np.stack([gu * fx * iz, gv * fy * iz, -(gu * fx * p.xz + gv * fy * p.yz) * iz], -1)
        J = np.concatenate([_cross(p.a, gA), gA, np.zeros_like(d)[..., None]], axis=-1)
        return J, d, _cauchy(d, self.config.refine_tolerance_px) * (1.0 / d.shape[-1])

    def _mask_terms(self, views: np.ndarray, p: _Projection) -> list[_Terms]:
        """(B) every sampled mask pixel pulls its nearest projected point: u and v rows."""
        pk = self._packed
        q = pk.mask_points[views]  # (Vs, M, 2)
        uv = np.stack([p.u, p.v], axis=-1)  # (n, Vs, P, 2)
        sq = p.u * p.u + p.v * p.v  # = (uv * uv).sum(axis=-1), without a length-2 reduction
        d2 = sq[..., None, :] - 2.0 * np.matmul(q, np.swapaxes(uv, -1, -2))
        nn = np.argmin(d2, axis=-1)  # (n, Vs, M)

        def pick(x: np.ndarray) -> np.ndarray:
            return np.take_along_axis(x, nn, axis=2)

        ru = pick(p.u) - q[..., 0]
        rv = pick(p.v) - q[..., 1]
        izn, xzn, yzn = pick(p.iz), pick(p.xz), pick(p.yz)
        an = np.take_along_axis(p.a, nn[..., None], axis=2)
        zero = np.zeros_like(izn)
        fxb, fyb = p.fx[:, :1], p.fy[:, :1]
        gU = np.stack([fxb * izn, zero, -fxb * xzn * izn], -1)
        gV = np.stack([zero, fyb * izn, -fyb * yzn * izn], -1)
        wB = _cauchy(np.hypot(ru, rv), self.config.refine_tolerance_px) * pk.mask_valid[views]
        zcol = zero[..., None]
        return [
            (np.concatenate([_cross(an, gU), gU, zcol], -1), ru, wB),
            (np.concatenate([_cross(an, gV), gV, zcol], -1), rv, wB),
        ]

    def _depth_terms(
        self, views: np.ndarray, R: np.ndarray, t: np.ndarray, bias: np.ndarray, fx: np.ndarray
    ) -> _Terms | None:
        """(C) observed depth points onto the model surface (distance field), mm -> px; None
        without depth (or `depth_weight` 0)."""
        cfg = self.config
        pk = self._packed
        if pk.depth_points is None or pk.depth_valid is None or not cfg.depth_weight > 0:
            return None
        Q = pk.depth_points[views]  # (Vs, L, 3) camera frame
        valid = pk.depth_valid[views]
        if not valid.any():
            return None
        ray = Q / np.linalg.norm(Q, axis=-1, keepdims=True)  # (Vs, L, 3)
        Qb = Q[None] + bias[..., None, None] * ray  # observed points, offset applied
        aq = Qb - t[..., None, :]  # (n, Vs, L, 3)
        dC, gobj = self.model.field.lookup(np.matmul(aq, R))  # at R^T (Q - t)
        gcam = np.matmul(gobj, np.swapaxes(R, -1, -2))
        s = fx[:, :1] / np.maximum(Q[..., 2], 1.0)  # (Vs, L)
        # r(q'), q' = R^T exp(-w) (Q + b ray - t - v): dr/dw = g x (Q - t), dr/dv = -g,
        # dr/db = g . ray
        gb = (gcam * ray).sum(axis=-1, keepdims=True)
        if not cfg.free_depth_offset:
            gb = np.zeros_like(gb)
        J = np.concatenate([_cross(gcam, aq), -gcam, gb], axis=-1) * s[..., None]
        w = cfg.depth_weight * _cauchy(dC, cfg.depth_tolerance_mm) * valid
        return J, dC * s, w

    # -- render-and-compare -----------------------------------------------------------------------

    def score(self, T_cam_from_obj: np.ndarray) -> np.ndarray:
        """(N, V, 4, 4) -> (N, V) scores in [0, 1]: tolerant silhouette F-measure, blended with
        depth agreement in views with depth; all N*V crops rendered in one batched call."""
        cfg = self.config
        T = np.asarray(T_cam_from_obj, dtype=np.float64)
        n, V = T.shape[:2]
        items = [[RenderItem(self.mesh_key, T[i, j], 1)] for i in range(n) for j in range(V)]
        cams = [self._render_cams[j] for _ in range(n) for j in range(V)]
        outs = _render_many(self.renderer, items, cams)
        out = np.zeros((n, V))
        for i in range(n):
            for j in range(V):
                out[i, j] = _compare(outs[i * V + j], self.views[j], cfg)
        return out


def _render_many(
    renderer: Renderer, items: list[list[RenderItem]], cams: list[Camera]
) -> list[RenderOutput]:
    return renderer.render_many(items, cams, rgb=False, normals=False)


def _compare(r: RenderOutput, vd: _ViewData, cfg: ClassicalBackendConfig) -> float:
    h, w = vd.mask.shape
    rm = r.mask[:h, :w] & vd.in_image  # the image border cuts masks: judge what the camera sees
    if not rm.any():
        return 0.0
    tol = cfg.score_tolerance_px
    precision = float(np.mean(vd.dt[rm] <= tol))
    dt_r = cv2.distanceTransform((~rm).astype(np.uint8), cv2.DIST_L2, 3)
    recall = float(np.mean(dt_r[vd.mask] <= tol))
    f = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    if vd.depth is None or cfg.score_depth_weight == 0:
        return f
    obs = vd.depth > 0
    n_obs = int(np.count_nonzero(obs))
    if n_obs == 0:
        return f
    both = obs & rm
    agree = np.abs(r.depth[:h, :w][both] - vd.depth[both]) <= cfg.score_depth_tolerance_mm
    depth_score = float(np.count_nonzero(agree)) / n_obs
    return (1.0 - cfg.score_depth_weight) * f + cfg.score_depth_weight * depth_score


__all__ = [
    "ClassicalBackend",
    "ClassicalBackendConfig",
    "ClassicalSession",
    "DistanceField",
    "exact_distance_transform",
    "model_distance_field",
]
