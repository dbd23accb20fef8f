"""Sparse viewpoint models for tracking without rendering (after ICG, Stoiber et al. 2022,
section 4.1: "sparse viewpoint model").

At registration the instrument is rendered once from `n_views` icosphere directions (camera
looking at the bounding-box centre from `distance_mm`). Per viewpoint the model keeps, in the
object frame:

* contour points: `n_contour` points on the silhouette's outline (back-projected with the
  rendered depth just inside it), the outward image normal lifted to 3D, and how far the
  silhouette stays object inwards (`fg_mm`) and background outwards (`bg_mm`) along it (thin
  shafts and gaps limit the correspondence lines);
* surface points: `n_surface` visible surface points with their normals (depth modality).

Tracking picks, per camera, the viewpoint nearest to the camera's direction in the object
frame and projects its points: no rasterisation in the loop. Models are cached on disk next to
the templates (`SparseModelStore`, one `.npz` per mesh hash and settings).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from toolsight.config_checks import check_positive, check_range
from toolsight.geometry.camera import Camera
from toolsight.geometry.rotations import R_cam_from_obj_looking_at, icosphere_directions
from toolsight.geometry.se3 import make_T
from toolsight.instruments.instrument import Instrument
from toolsight.pose.contour_points import mask_contour_samples
from toolsight.render.base import Renderer, RenderItem

__all__ = ["SparseModel", "SparseModelConfig", "SparseModelStore", "build_sparse_model"]

#: Bump when the model layout or its construction changes (invalidates cached files).
SPARSE_FORMAT_VERSION = 1


@dataclass(frozen=True)
class SparseModelConfig:
    """How sparse viewpoint models are built.

    Attributes:
        n_views: icosphere viewpoints (162, 642 or 2562; ICG uses 2562; 642 builds in about
            4 s per instrument on the CPU renderer, 2562 in about 16 s).
        n_contour: contour points per viewpoint.
        n_surface: surface points per viewpoint.
        image_px: side of the square model renders, pixels.
        distance_mm: camera distance to the bounding-box centre, mm (at least 3 diameters).
        max_line_mm: `fg_mm` / `bg_mm` are measured up to this distance, mm.
    """

    n_views: int = 642
    n_contour: int = 160
    n_surface: int = 200
    image_px: int = 320
    distance_mm: float = 800.0
    max_line_mm: float = 20.0

    def __post_init__(self) -> None:
        if self.n_views not in (162, 642, 2562):
            raise ValueError(f"n_views must be 162, 642 or 2562, got {self.n_views}")
        check_range(self, "n_contour", "n_surface", lo=8, hi=2000)
        check_range(self, "image_px", lo=64, hi=2048)
        check_positive(self, "distance_mm", "max_line_mm")


@dataclass(frozen=True, eq=False)
class SparseModel:
    """One instrument's sparse viewpoint model (V viewpoints, C contour, S surface points).

    Attributes:
        obj_id, mesh_hash: the instrument it was built from.
        center: (3,) bounding-box centre, object frame, mm.
        directions: (V, 3) unit directions from `center` towards each viewpoint's camera.
        contour_xyz: (V, C, 3) float32 contour points, object frame, mm.
        contour_normal: (V, C, 3) float32 unit outward normals (image plane of the viewpoint,
            lifted to 3D), object frame.
        fg_mm, bg_mm: (V, C) float32 extent of object (inwards) and of background (outwards)
            along the normal, mm (capped at `max_line_mm`).
        contour_valid: (V, C) bool.
        surface_xyz, surface_normal: (V, S, 3) float32 surface points and unit normals.
        surface_valid: (V, S) bool.
    """

    obj_id: int
    mesh_hash: str
    center: np.ndarray
    directions: np.ndarray
    contour_xyz: np.ndarray
    contour_normal: np.ndarray
    fg_mm: np.ndarray
    bg_mm: np.ndarray
    contour_valid: np.ndarray
    surface_xyz: np.ndarray
    surface_normal: np.ndarray
    surface_valid: np.ndarray
    _rows: dict[tuple[bool, int], tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict, init=False, repr=False
    )

    def rows(self, surface: bool, n_max: int) -> tuple[np.ndarray, np.ndarray]:
        """Per viewpoint, at most `n_max` of its contour (or surface) points spread evenly:
        (V, n, 8) float64 contour rows (xyz, normal, fg_mm, bg_mm) or (V, n, 6) surface rows
        (xyz, normal), and their (V, n) bool validity (packed once per setting: tracking
        takes a few viewpoints' rows every round)."""
        key = (surface, n_max)
        got = self._rows.get(key)
        if got is None:
            parts: tuple[np.ndarray, ...]
            if surface:
                valid, parts = self.surface_valid, (self.surface_xyz, self.surface_normal)
            else:
                valid = self.contour_valid
                parts = (
                    self.contour_xyz,
                    self.contour_normal,
                    self.fg_mm[..., None],
                    self.bg_mm[..., None],
                )
            cols = spread_indices(valid.shape[1], n_max)
            packed = np.concatenate([a[:, cols].astype(np.float64) for a in parts], axis=2)
            got = self._rows[key] = (packed, valid[:, cols])
        return got

    def view_index(self, T_cam_from_obj: np.ndarray) -> int:
        """The viewpoint nearest to the camera's direction seen from the object."""
        R, t = T_cam_from_obj[:3, :3], T_cam_from_obj[:3, 3]
        cam_in_obj = -R.T @ t
        d = cam_in_obj - self.center
        return int(np.argmax(self.directions @ d))

    _ARRAYS = (
        "center",
        "directions",
        "contour_xyz",
        "contour_normal",
        "fg_mm",
        "bg_mm",
        "contour_valid",
        "surface_xyz",
        "surface_normal",
        "surface_valid",
    )


def spread_indices(n: int, n_max: int) -> np.ndarray:
    """Indices (min(n, n_max),) spread evenly over range(n)."""
    if n <= n_max:
        return np.arange(n)
    return np.floor(np.arange(n_max) * (n / n_max)).astype(np.intp)


def _run_length(
    mask: np.ndarray, start: np.ndarray, step: np.ndarray, n: int, inside: bool
) -> np.ndarray:
    """(N,) pixels walked from `start` (N, 2) along `step` (N, 2) while `mask` stays `inside`
    (at most `n`)."""
    h, w = mask.shape
    out = np.full(len(start), float(n))
    alive = np.ones(len(start), bool)
    for k in range(1, n + 1):
        p = np.rint(start + k * step).astype(np.int64)
        x, y = p[:, 0], p[:, 1]
        inb = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        val = np.zeros(len(start), bool)
        val[inb] = mask[y[inb], x[inb]]
        stop = alive & (val != inside)
        out[stop] = k - 0.5
        alive &= ~stop
        if not alive.any():
            break
    return out


def build_sparse_model(
    renderer: Renderer,
    mesh_key: str,
    instrument: Instrument,
    config: SparseModelConfig | None = None,
    batch: int = 64,
) -> SparseModel:
    """Render `instrument` (already uploaded under `mesh_key`) from every viewpoint and sample
    its contour and surface points (see the module docstring)."""
    cfg = config or SparseModelConfig()
    info = instrument.info
    center = np.asarray(info.min_xyz, np.float64) + 0.5 * np.asarray(info.size_xyz, np.float64)
    diam = float(info.diameter)
    dist = max(cfg.distance_mm, 3.0 * diam)
    S = cfg.image_px
    f = 0.92 * S * dist / diam  # the diameter spans 92 % of the image
    K = np.array([[f, 0, (S - 1) / 2], [0, f, (S - 1) / 2], [0, 0, 1]], np.float64)
    cam = Camera(K, S, S)
    dirs = icosphere_directions(cfg.n_views)
    Rs = R_cam_from_obj_looking_at(dirs)
    V, C, Ns = cfg.n_views, cfg.n_contour, cfg.n_surface
    cxyz = np.zeros((V, C, 3), np.float32)
    cnrm = np.zeros((V, C, 3), np.float32)
    fg = np.zeros((V, C), np.float32)
    bg = np.zeros((V, C), np.float32)
    cval = np.zeros((V, C), bool)
    sxyz = np.zeros((V, Ns, 3), np.float32)
    snrm = np.zeros((V, Ns, 3), np.float32)
    sval = np.zeros((V, Ns), bool)
    Kinv = np.linalg.inv(K)
    n_line = int(np.ceil(cfg.max_line_mm * f / dist))
    mm_per_px = dist / f
    for b0 in range(0, V, batch):
        idx = range(b0, min(b0 + batch, V))
        Ts = []
        for i in idx:
            R = Rs[i]
            t = np.array([0.0, 0.0, dist]) - R @ center
            Ts.append(make_T(R, t))
        items = [[RenderItem(mesh_key, T, 1)] for T in Ts]
        outs = list(renderer.render_many(items, cam, rgb=False, normals=True))
        for i, T, o in zip(idx, Ts, outs, strict=True):
            mask = np.asarray(o.mask, bool)
            depth = np.asarray(o.depth, np.float64)
            normals = np.asarray(o.normals, np.float64)
            R_oc = T[:3, :3].T
            t_co = T[:3, 3]
            s = mask_contour_samples(mask, 1.0)
            if len(s):
                sel = np.floor(np.arange(min(C, len(s))) * (len(s) / min(C, len(s)))).astype(int)
                s = s.take(sel)
                z = depth[s.pix[:, 1], s.pix[:, 0]]
                good = z > 0
                uv1 = np.concatenate([s.uv, np.ones((len(s), 1))], axis=1)
                X = (uv1 @ Kinv.T) * z[:, None]
                n3 = np.concatenate([s.normal, np.zeros((len(s), 1))], axis=1)
                k = len(s)
                cxyz[i, :k] = (X - t_co) @ R_oc.T
                cnrm[i, :k] = n3 @ R_oc.T
                start = s.pix.astype(np.float64)
                fg[i, :k] = _run_length(mask, start, -s.normal, n_line, True) * mm_per_px
                bg[i, :k] = _run_length(mask, start, s.normal, n_line, False) * mm_per_px
                cval[i, :k] = good
            # surface points: pixels away from the outline, evenly over the silhouette
            inner = mask.copy()
            inner[1:-1, 1:-1] &= mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
            ys, xs = np.nonzero(inner)
            if ys.size:
                sel = np.floor(np.arange(min(Ns, ys.size)) * (ys.size / min(Ns, ys.size)))
                sel = sel.astype(int)
                ys, xs = ys[sel], xs[sel]
                z = depth[ys, xs]
                uv1 = np.stack([xs, ys, np.ones_like(xs)], axis=1).astype(np.float64)
                X = (uv1 @ Kinv.T) * z[:, None]
                N = normals[ys, xs]
                k = ys.size
                sxyz[i, :k] = (X - t_co) @ R_oc.T
                snrm[i, :k] = N @ R_oc.T
                sval[i, :k] = z > 0
    return SparseModel(
        obj_id=int(instrument.obj_id),
        mesh_hash=instrument.mesh_hash,
        center=center,
        directions=dirs,
        contour_xyz=cxyz,
        contour_normal=cnrm,
        fg_mm=fg,
        bg_mm=bg,
        contour_valid=cval,
        surface_xyz=sxyz,
        surface_normal=snrm,
        surface_valid=sval,
    )


def sparse_cache_key(mesh_hash: str, config: SparseModelConfig) -> str:
    text = json.dumps(
        {"mesh": mesh_hash, "config": asdict(config), "version": SPARSE_FORMAT_VERSION},
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()


class SparseModelStore:
    """Sparse models by mesh hash: in memory, and on disk under `cache_dir` when given (the
    template cache directory: `sparse-<key>.npz`, written via temp file + rename). One store
    can serve many trackers (e.g. a service's requests)."""

    def __init__(
        self,
        cache_dir: str | os.PathLike[str] | None = None,
        config: SparseModelConfig | None = None,
    ) -> None:
        self.config = config or SparseModelConfig()
        self.root = None if cache_dir is None else Path(cache_dir)
        self._models: dict[str, SparseModel] = {}
        self.stats = {"built": 0, "loaded": 0}

    def get(self, renderer: Renderer, mesh_key: str, instrument: Instrument) -> SparseModel:
        """The instrument's model (built with `renderer` on the first request; its render mesh
        is uploaded under `mesh_key` unless the renderer has that key)."""
        key = sparse_cache_key(instrument.mesh_hash, self.config)
        m = self._models.get(key)
        if m is not None:
            return m
        m = self._load(key, instrument)
        if m is None:
            if not renderer.has_mesh(mesh_key):
                renderer.add_mesh(mesh_key, instrument.render_mesh)
            m = build_sparse_model(renderer, mesh_key, instrument, self.config)
            self.stats["built"] += 1
            self._save(key, m)
        else:
            self.stats["loaded"] += 1
        self._models[key] = m
        return m

    def prebuild(
        self, renderer: Renderer, instruments: Sequence[Instrument], mesh_keys: Sequence[str]
    ) -> None:
        """Build (or load) every instrument's model now (registration time)."""
        for ins, key in zip(instruments, mesh_keys, strict=True):
            self.get(renderer, key, ins)

    def _path(self, key: str) -> Path | None:
        return None if self.root is None else self.root / f"sparse-{key[:32]}.npz"

    def _load(self, key: str, instrument: Instrument) -> SparseModel | None:
        p = self._path(key)
        if p is None or not p.exists():
            return None
        try:
            with np.load(p) as z:
                arrays = {k: z[k] for k in SparseModel._ARRAYS}
                if str(z["key"]) != key:
                    return None
        except (OSError, KeyError, ValueError):
            return None  # unreadable: rebuilt and overwritten
        return SparseModel(int(instrument.obj_id), instrument.mesh_hash, **arrays)

    def _save(self, key: str, m: SparseModel) -> None:
        p = self._path(key)
        if p is None:
            return
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, key=np.array(key), **{k: getattr(m, k) for k in SparseModel._ARRAYS})
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
