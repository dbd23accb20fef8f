"""Per-instrument templates (docs/architecture.md step 1) and their on-disk cache.

Each template is the instrument rendered from one icosphere viewing direction with its centre at
a fixed distance on the optical axis, then cut out exactly as a query masklet is
(`descriptors.base.square_window`: the mask's bbox plus a margin, resized to `crop_size`), so the
template and query crops have the same framing. Every template keeps its crop intrinsics and its
metric scale (mm per crop pixel at the object's distance), so metric-size descriptors work.

The cache stores one `.npz` (arrays) + `.json` (manifest with the key and the npz checksum) per
(mesh hash, template settings, descriptor name + version). Both are written via temp file +
rename; the manifest goes last, so a crash leaves no manifest pointing at a partial file. A
corrupted or mismatching entry is rebuilt with a `TemplateCacheWarning`.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from toolsight.config_checks import check_range
from toolsight.detection.descriptors.base import (
    Descriptor,
    MaskedCrop,
    describe_template_variants,
    square_window,
)
from toolsight.geometry.camera import Camera
from toolsight.geometry.rotations import R_cam_from_obj_looking_at, icosphere_directions
from toolsight.instruments.instrument import Instrument
from toolsight.render.base import Light, Renderer, RenderItem, RenderOutput
from toolsight.windows import cut_window

#: Bump when the template rendering / file layout changes (invalidates every cache entry).
TEMPLATE_FORMAT_VERSION = 2

_ARRAYS = (
    "R_cam_from_obj",
    "rgb",
    "mask",
    "depth",
    "K",
    "mm_per_px",
    "extents_mm",
    "descriptors",
    "descriptor_variants",
)


class TemplateCacheWarning(UserWarning):
    """A cache entry was unreadable or inconsistent and is being rebuilt."""


@dataclass(frozen=True)
class TemplateConfig:
    """How templates are rendered.

    Attributes:
        n_views: icosphere viewing directions (42, 162 or 642).
        crop_size: side S of the stored crops, pixels.
        crop_margin: border around the mask's bbox on each side, fraction of its longer side
            (the same framing `crop_masklet` gives query masklets).
        distance_mm: camera-frame depth of the object centre, mm (a typical rig distance, so
            perspective is close to the cameras').
        supersample: render at `supersample * crop_size` and area-downsample (anti-aliasing,
            like a camera's optics).
        fill: fraction of the render's side that the object's diameter spans.
        light: template light (camera frame).
        background: RGB uint8 clear colour; only masked pixels are described.
        use_render_mesh: render the decimated `render_mesh` (fast) instead of the full mesh.
    """

    n_views: int = 162
    crop_size: int = 128
    crop_margin: float = 0.08
    distance_mm: float = 1000.0
    supersample: int = 2
    fill: float = 0.85
    light: Light = field(default_factory=Light)
    background: tuple[int, int, int] = (0, 0, 0)
    use_render_mesh: bool = True

    def __post_init__(self) -> None:
        if self.n_views not in (12, 42, 162, 642, 2562):
            raise ValueError(f"n_views must be 12, 42, 162, 642 or 2562, got {self.n_views}")
        check_range(self, "crop_size", lo=16, hi=1024)
        check_range(self, "crop_margin", lo=0, hi=1)
        if not (np.isfinite(self.distance_mm) and self.distance_mm > 0):
            raise ValueError(f"distance_mm must be positive, got {self.distance_mm}")
        check_range(self, "supersample", lo=1, hi=4)
        check_range(self, "fill", lo=0.1, hi=1)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["light"] = asdict(self.light)
        return d


@dataclass(frozen=True, eq=False)
class TemplateSet:
    """All templates of one instrument (T = n_views, S = crop_size).

    Attributes:
        obj_id: instrument id.
        mesh_hash: `Instrument.mesh_hash` the templates were rendered from.
        descriptor_name, descriptor_version: backend that computed `descriptors`.
        config: the template settings.
        R_cam_from_obj: (T, 3, 3) float64 rotation of each view; the object centre sits at
            (0, 0, config.distance_mm) in the render camera.
        rgb: (T, S, S, 3) uint8 crops; mask: (T, S, S) bool; depth: (T, S, S) float32 mm, 0 = bg.
        K: (T, 3, 3) float64 intrinsics of each crop (pixel centres at integers).
        mm_per_px: (T,) float64, mm per crop pixel at the object's distance.
        extents_mm: (T, 2) float32 (length, width) of the mask along its principal axes, mm.
        descriptors: (T, D) float32, L2-normalised rows.
        descriptor_variants: (T, V, D) float32, the template described in V alternative
            canonical frames (`descriptors` is variant 0; V = 1 for backends without variants).
        diameter_mm: the instrument's diameter, mm.
    """

    obj_id: int
    mesh_hash: str
    descriptor_name: str
    descriptor_version: str
    config: TemplateConfig
    R_cam_from_obj: np.ndarray
    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    mm_per_px: np.ndarray
    extents_mm: np.ndarray
    descriptors: np.ndarray
    descriptor_variants: np.ndarray
    diameter_mm: float

    def __post_init__(self) -> None:
        n = len(self.R_cam_from_obj)
        for name in _ARRAYS:
            if len(getattr(self, name)) != n:
                raise ValueError(f"TemplateSet.{name} must have {n} entries")

    @property
    def n_views(self) -> int:
        return int(len(self.R_cam_from_obj))

    def T_cam_from_obj(self, i: int) -> np.ndarray:
        """(4, 4) pose of the object in template i's render camera, mm."""
        T = np.eye(4)
        T[:3, :3] = self.R_cam_from_obj[i]
        T[2, 3] = self.config.distance_mm
        return T

    def crop(self, i: int) -> MaskedCrop:
        """Template i as the `MaskedCrop` its descriptor was computed from."""
        return MaskedCrop(self.rgb[i], self.mask[i], float(self.mm_per_px[i]))

    @property
    def length_range_mm(self) -> tuple[float, float]:
        """(min, max) over views of the mask's major extent, mm (plausible apparent lengths)."""
        L = self.extents_mm[:, 0]
        return float(L.min()), float(L.max())

    @property
    def median_length_mm(self) -> float:
        """Median over views of the mask's major extent, mm."""
        return float(np.median(self.extents_mm[:, 0]))


def render_camera(diameter_mm: float, config: TemplateConfig) -> Camera:
    """The square render camera: the object's diameter spans `fill` of its side."""
    R = config.crop_size * config.supersample
    f = config.fill * R * config.distance_mm / max(float(diameter_mm), 1e-6)
    c = (R - 1) / 2.0
    return Camera(np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]]), R, R)


def _cut_template(
    out: RenderOutput, cam: Camera, config: TemplateConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Crop one render like a query masklet: (rgb, mask, depth, K, mm_per_px)."""
    S = config.crop_size
    mask = out.mask
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        raise ValueError("template render is empty: the object is not in front of the camera")
    x0, y0 = int(xs.min()), int(ys.min())
    left, top, side = square_window(
        (x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1), config.crop_margin
    )
    if out.rgb is None:
        raise ValueError("the renderer returned no RGB pass for a template render")
    interp = cv2.INTER_AREA if side > S else cv2.INTER_LINEAR
    rgb = cv2.resize(cut_window(out.rgb, left, top, side, side), (S, S), interpolation=interp)
    m = cv2.resize(
        cut_window(mask.astype(np.float32), left, top, side, side), (S, S), interpolation=interp
    )
    # depth: average of the valid depths under each output pixel, 0 outside the mask
    d_win = cut_window(out.depth.astype(np.float32), left, top, side, side)
    valid = (d_win > 0).astype(np.float32)
    num = cv2.resize(d_win * valid, (S, S), interpolation=interp)
    den = cv2.resize(valid, (S, S), interpolation=interp)
    mask_c = (m >= 0.5) & (den > 1e-6)
    depth = np.where(mask_c, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    scale = S / side
    K = cam.crop(left, top, S, S, scale).K
    f = float(np.sqrt(cam.K[0, 0] * cam.K[1, 1]))
    mm_per_px = config.distance_mm / f / scale
    return rgb, mask_c, depth, K, mm_per_px


_PROGRESS_CHUNK = 16  # views per render/describe chunk (progress granularity)


def _render_all(
    renderer: Renderer, key: str, Ts: list[np.ndarray], cam: Camera, config: TemplateConfig
) -> list[RenderOutput]:
    items = [[RenderItem(key, T, 1)] for T in Ts]
    return renderer.render_many(
        items, cam, rgb=True, light=config.light, background=config.background
    )


def build_templates(
    instrument: Instrument,
    renderer: Renderer,
    config: TemplateConfig | None = None,
    descriptor: Descriptor | None = None,
    progress: Callable[[float], None] | None = None,
) -> TemplateSet:
    """Render and describe the templates of one instrument.

    Args:
        instrument: the registered instrument (mesh in mm, BOP-centred).
        renderer: an offscreen renderer (one per thread); the mesh is uploaded under the key
            "templates/<mesh_hash>" if not present yet.
        config: template settings (default `TemplateConfig()`).
        descriptor: descriptor backend (default: `create_descriptor("classical")`).
        progress: called with the fraction done (0-1] after each chunk of
            `_PROGRESS_CHUNK` views is rendered and again after each chunk is described.
    Returns:
        TemplateSet with config.n_views templates.
    """
    config = config or TemplateConfig()
    if descriptor is None:
        from toolsight.detection.descriptors import create_descriptor

        descriptor = create_descriptor("classical")
    key = f"templates/{instrument.mesh_hash}"
    if not renderer.has_mesh(key):
        renderer.add_mesh(
            key, instrument.render_mesh if config.use_render_mesh else instrument.mesh
        )
    cam = render_camera(instrument.diameter, config)
    Rs = R_cam_from_obj_looking_at(icosphere_directions(config.n_views))
    Ts = []
    for R in Rs:
        T = np.eye(4)
        T[:3, :3] = R
        T[2, 3] = config.distance_mm
        Ts.append(T)
    n = len(Ts)
    chunks = [slice(i, min(i + _PROGRESS_CHUNK, n)) for i in range(0, n, _PROGRESS_CHUNK)]
    cuts = []
    for sl in chunks:
        outs = _render_all(renderer, key, Ts[sl], cam, config)
        cuts += [_cut_template(o, cam, config) for o in outs]
        if progress is not None:
            progress(0.5 * sl.stop / n)
    rgb = np.stack([c[0] for c in cuts])
    mask = np.stack([c[1] for c in cuts])
    depth = np.stack([c[2] for c in cuts]).astype(np.float32)
    K = np.stack([c[3] for c in cuts])
    mm_per_px = np.array([c[4] for c in cuts], dtype=np.float64)
    crops = [MaskedCrop(rgb[i], mask[i], float(mm_per_px[i])) for i in range(len(cuts))]
    parts = []
    for sl in chunks:  # per-crop descriptors: chunking does not change them
        parts.append(describe_template_variants(descriptor, crops[sl]))
        if progress is not None:
            progress(0.5 + 0.5 * sl.stop / n)
    variants = np.concatenate(parts, axis=0)
    return TemplateSet(
        obj_id=instrument.obj_id,
        mesh_hash=instrument.mesh_hash,
        descriptor_name=descriptor.name,
        descriptor_version=descriptor.version,
        config=config,
        R_cam_from_obj=Rs,
        rgb=rgb,
        mask=mask,
        depth=depth,
        K=K,
        mm_per_px=mm_per_px,
        extents_mm=_extents(mask, mm_per_px),
        descriptors=np.ascontiguousarray(variants[:, 0]),
        descriptor_variants=variants,
        diameter_mm=instrument.diameter,
    )


def _extents(mask: np.ndarray, mm_per_px: np.ndarray) -> np.ndarray:
    """(T, 2) float32 principal-axis extents (length, width) of each mask, mm."""
    from toolsight.detection.descriptors.classical import canonical_frame

    out = np.zeros((len(mask), 2), dtype=np.float32)
    for i, m in enumerate(mask):
        fr = canonical_frame(m)
        if fr is not None:
            out[i] = (fr.length_px * mm_per_px[i], fr.width_px * mm_per_px[i])
    return out


# --- cache ------------------------------------------------------------------------------------


def template_cache_key(
    mesh_hash: str, config: TemplateConfig, descriptor_name: str, descriptor_version: str
) -> str:
    """sha256 hex of the cache key fields (obj_id is not part of it: ids are reassigned)."""
    fields = _key_fields(mesh_hash, config, descriptor_name, descriptor_version)
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()


def _key_fields(
    mesh_hash: str, config: TemplateConfig, descriptor_name: str, descriptor_version: str
) -> dict[str, Any]:
    return {
        "format": TEMPLATE_FORMAT_VERSION,
        "mesh_hash": mesh_hash,
        "config": config.to_json(),
        "descriptor": descriptor_name,
        "descriptor_version": descriptor_version,
    }


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically (a temporary file beside it, fsync, rename); the
    temporary file is removed on any failure."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


class TemplateCache:
    """Template sets on disk under `root_dir`, keyed by (mesh hash, template settings,
    descriptor name + version). `stats` counts hits, misses and rebuilt (corrupted) entries of
    this object."""

    def __init__(self, root_dir: str | os.PathLike[str]) -> None:
        self.root = Path(root_dir)
        self.root.mkdir(parents=True, exist_ok=True)
        self.stats = {"hits": 0, "misses": 0, "rebuilt": 0}

    def paths(self, key: str) -> tuple[Path, Path]:
        """(npz path, manifest path) of a key."""
        stem = f"templates-{key[:32]}"
        return self.root / f"{stem}.npz", self.root / f"{stem}.json"

    def key_for(
        self, instrument: Instrument, config: TemplateConfig, descriptor: Descriptor
    ) -> str:
        return template_cache_key(instrument.mesh_hash, config, descriptor.name, descriptor.version)

    def load(
        self, instrument: Instrument, config: TemplateConfig, descriptor: Descriptor
    ) -> TemplateSet | None:
        """The cached set, or None when absent. A corrupted or inconsistent entry warns
        (`TemplateCacheWarning`) and returns None."""
        key = self.key_for(instrument, config, descriptor)
        npz_path, man_path = self.paths(key)
        if not man_path.exists():
            return None
        try:
            manifest = json.loads(man_path.read_text())
            if manifest.get("key") != key:
                raise ValueError("manifest key does not match")
            data = npz_path.read_bytes()
            if hashlib.sha256(data).hexdigest() != manifest.get("npz_sha256"):
                raise ValueError("npz checksum mismatch")
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                arrays = {k: np.array(z[k]) for k in _ARRAYS}
            n = int(manifest["n_views"])
            S = config.crop_size
            if arrays["rgb"].shape != (n, S, S, 3) or arrays["mask"].shape != (n, S, S):
                raise ValueError("array shapes do not match the manifest")
            return TemplateSet(
                obj_id=instrument.obj_id,
                mesh_hash=instrument.mesh_hash,
                descriptor_name=descriptor.name,
                descriptor_version=descriptor.version,
                config=config,
                R_cam_from_obj=arrays["R_cam_from_obj"].astype(np.float64),
                rgb=arrays["rgb"].astype(np.uint8),
                mask=arrays["mask"].astype(bool),
                depth=arrays["depth"].astype(np.float32),
                K=arrays["K"].astype(np.float64),
                mm_per_px=arrays["mm_per_px"].astype(np.float64),
                extents_mm=arrays["extents_mm"].astype(np.float32),
                descriptors=arrays["descriptors"].astype(np.float32),
                descriptor_variants=arrays["descriptor_variants"].astype(np.float32),
                diameter_mm=float(manifest["diameter_mm"]),
            )
        except Exception as e:  # any unreadable entry is rebuilt, never trusted
            warnings.warn(
                f"template cache entry {man_path.name} for instrument {instrument.name!r} is "
                f"unusable ({type(e).__name__}: {e}); rebuilding it",
                TemplateCacheWarning,
                stacklevel=2,
            )
            self.stats["rebuilt"] += 1
            return None

    def save(self, templates: TemplateSet) -> Path:
        """Write a set (npz first, manifest last, each atomically); returns the npz path."""
        key = template_cache_key(
            templates.mesh_hash,
            templates.config,
            templates.descriptor_name,
            templates.descriptor_version,
        )
        npz_path, man_path = self.paths(key)
        buf = io.BytesIO()
        np.savez(buf, **{k: getattr(templates, k) for k in _ARRAYS})
        data = buf.getvalue()
        atomic_write_bytes(npz_path, data)
        manifest = {
            "key": key,
            "fields": _key_fields(
                templates.mesh_hash,
                templates.config,
                templates.descriptor_name,
                templates.descriptor_version,
            ),
            "n_views": templates.n_views,
            "diameter_mm": templates.diameter_mm,
            "npz_sha256": hashlib.sha256(data).hexdigest(),
        }
        atomic_write_bytes(man_path, json.dumps(manifest, indent=1, sort_keys=True).encode())
        return npz_path

    def get_or_build(
        self,
        instrument: Instrument,
        renderer: Renderer,
        config: TemplateConfig | None = None,
        descriptor: Descriptor | None = None,
        progress: Callable[[float], None] | None = None,
    ) -> TemplateSet:
        """Load the instrument's templates, or build and store them on a miss (`progress`: see
        `build_templates`; called with 1.0 on a hit)."""
        config = config or TemplateConfig()
        if descriptor is None:
            from toolsight.detection.descriptors import create_descriptor

            descriptor = create_descriptor("classical")
        cached = self.load(instrument, config, descriptor)
        if cached is not None:
            self.stats["hits"] += 1
            if progress is not None:
                progress(1.0)
            return cached
        self.stats["misses"] += 1
        templates = build_templates(instrument, renderer, config, descriptor, progress)
        self.save(templates)
        return templates
