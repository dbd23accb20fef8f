"""Writer for the MVPSP variant of BOP scenewise datasets (layout: `toolsight.data.bop_reader`).

Images are encoded and written as they are added (PNG compression level 1); the per-scene JSON
files are kept in memory and written by `finish`, each atomically (temporary file + rename).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Union

import cv2
import numpy as np

from toolsight.data.bop_json import write_bytes_atomic, write_json_atomic
from toolsight.data.bop_types import DatasetError, GtInfo, split_scene_id
from toolsight.geometry.camera import Camera
from toolsight.geometry.conventions import T_to_bop

if TYPE_CHECKING:
    from toolsight.instruments.model_info import ModelInfo

#: How a model file is provided to `write_models`: a callable that writes a PLY (mm) to the path
#: it is given, the PLY bytes, a path of an existing PLY to copy, or None (models_info only).
PlySource = Union[Callable[[Path], None], bytes, str, os.PathLike, None]  # noqa: UP007

_EMPTY_BOX = (-1, -1, -1, -1)

# PNG level 1 with the SUB filter: ~3x faster than OpenCV's adaptive filtering at similar size
# (OpenCV < 4.11 has no IMWRITE_PNG_FILTER and keeps its default filter).
_PNG_FILTER = getattr(cv2, "IMWRITE_PNG_FILTER", None)
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
if _PNG_FILTER is not None:
    _PNG_PARAMS += [_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


def _encode_and_write(jobs: list[tuple[Path, np.ndarray, list[int]]]) -> None:
    for path, img, params in jobs:
        ext = ".jpg" if path.suffix == ".jpg" else ".png"
        ok, buf = cv2.imencode(ext, img, params)
        if not ok:
            raise OSError(f"{path}: {ext} encoding failed")
        write_bytes_atomic(path, buf.tobytes())


def _bbox_of(mask: np.ndarray) -> tuple[int, int, int, int]:
    """bop_toolkit `calc_2d_bbox`: [x_min, y_min, x_max - x_min, y_max - y_min]."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return _EMPTY_BOX
    cols = np.flatnonzero(mask.any(axis=0))
    x0, x1, y0, y1 = int(cols[0]), int(cols[-1]), int(rows[0]), int(rows[-1])
    return x0, y0, x1 - x0, y1 - y0


def compute_gt_info(
    mask_amodal: np.ndarray, mask_visib: np.ndarray, depth: np.ndarray | None
) -> GtInfo:
    """`scene_gt_info` entry from in-image masks, bop_toolkit `calc_gt_info` semantics.

    Args:
        mask_amodal: (H, W) bool, full silhouette (occluded parts included).
        mask_visib: (H, W) bool, visible part.
        depth: (H, W) mm, 0 or non-finite = missing, or None (then px_count_valid = 0).

    px_count_valid counts full-silhouette pixels with valid depth (as bop_toolkit); bbox_obj and
    px_count_all only cover the image (bop_toolkit renders a 3x canvas to include truncated
    parts: pass your own `GtInfo` to the writer when that matters).
    """
    amodal = np.asarray(mask_amodal).astype(bool, copy=False)
    visib = np.asarray(mask_visib).astype(bool, copy=False)
    if amodal.ndim != 2:
        raise ValueError(f"mask_amodal must be (H, W), got shape {amodal.shape}")
    if visib.shape != amodal.shape:
        raise ValueError(f"mask_visib must have shape {amodal.shape}, got {visib.shape}")
    px_all = int(np.count_nonzero(amodal))
    px_visib = int(np.count_nonzero(visib))
    px_valid = 0
    if depth is not None:
        d = np.asarray(depth)
        if d.shape != amodal.shape:
            raise ValueError(f"depth must have shape {amodal.shape}, got {d.shape}")
        valid = np.isfinite(d) & (d > 0)
        px_valid = int(np.count_nonzero(valid & amodal))
    return GtInfo(
        bbox_obj=_bbox_of(amodal),
        bbox_visib=_bbox_of(visib),
        px_count_all=px_all,
        px_count_valid=px_valid,
        px_count_visib=px_visib,
        visib_fract=px_visib / px_all if px_all > 0 else 0.0,
    )


def encode_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """(H, W) depth mm -> uint16 units of `depth_scale` mm. Non-finite, <= 0 and values beyond
    65535 units (depth_scale 0.1: 6553.5 mm) become 0 = missing."""
    d = np.asarray(depth, dtype=np.float64) / depth_scale
    q = np.rint(np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0))
    q[(q < 0) | (q > 65535)] = 0
    return q.astype(np.uint16)


def _as_mask(m: np.ndarray, shape: tuple[int, int], what: str) -> np.ndarray:
    a = np.asarray(m)
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {a.shape}")
    return a.astype(bool, copy=False)


def _checked_image(
    scene_id: int, im_id: int, camera: Camera, rgb: np.ndarray, depth: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None]:
    """`rgb` and `depth` as arrays, refused (named) unless they fit the camera; a bad scene_id,
    im_id or camera is refused too."""
    split_scene_id(scene_id)
    if im_id < 0:
        raise ValueError(f"im_id must be >= 0, got {im_id}")
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a toolsight Camera, got {type(camera).__name__}")
    h, w = camera.height, camera.width
    rgb = np.asarray(rgb)
    if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
        raise ValueError(
            f"rgb must be uint8 of shape {(h, w, 3)} (camera size), got {rgb.dtype} {rgb.shape}"
        )
    if depth is not None:
        depth = np.asarray(depth)
        if depth.shape != (h, w):
            raise ValueError(f"depth must have shape {(h, w)}, got {depth.shape}")
    return rgb, depth


def _gt_rows(gt: Sequence[tuple[int, np.ndarray]]) -> list[dict[str, object]]:
    """scene_gt entries of (obj_id, T_cam_from_obj (4, 4) mm) instances."""
    gt_rows: list[dict[str, object]] = []
    for k, (obj_id, T) in enumerate(gt):
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"gt[{k}]: T_cam_from_obj must have shape (4, 4), got {T.shape}")
        R, t = T_to_bop(T)
        gt_rows.append({"obj_id": int(obj_id), "cam_R_m2c": R, "cam_t_m2c": t})
    return gt_rows


def _camera_entry(camera: Camera, depth_scale: float, time_us: int) -> dict[str, object]:
    """scene_camera entry of one image."""
    R_w, t_w = T_to_bop(camera.T_cam_from_world)
    entry: dict[str, object] = {
        "cam_K": [float(v) for v in camera.K.reshape(-1)],
        "cam_R_w2c": R_w,
        "cam_t_w2c": t_w,
        "depth_scale": depth_scale,
        "time_us": int(time_us),
        "width": camera.width,
        "height": camera.height,
    }
    if camera.has_distortion:
        entry["cam_dist"] = [float(v) for v in camera.dist]
    return entry


class BopMultiViewWriter:
    """Write an MVPSP-style BOP dataset: `add_image` per image, `write_models`, then `finish`.

    Args:
        root: dataset root (created).
        split: split folder name.
        depth_scale: mm per depth PNG unit (0.1: 0.1 mm resolution, at most 6553.5 mm).
        image_ext: ".png" (lossless, compression level 1) or ".jpg".
        jpg_quality: JPEG quality for ".jpg".
        overwrite: allow writing into scenes that already have a scene_camera.json (their JSON
            files are replaced; image files of ids not written again are left in place).
        workers: threads that encode and write the images of `add_image` in the background
            (None: min(4, CPU count); 0: write before `add_image` returns). Errors of a
            background write are raised by a later `add_image` or by `finish`.

    Usable as a context manager: `finish()` runs on a clean exit.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "test",
        depth_scale: float = 0.1,
        image_ext: str = ".png",
        jpg_quality: int = 95,
        overwrite: bool = False,
        workers: int | None = None,
    ) -> None:
        if not depth_scale > 0:
            raise ValueError(f"depth_scale must be > 0, got {depth_scale}")
        ext = image_ext.lower() if image_ext.startswith(".") else "." + image_ext.lower()
        if ext not in (".png", ".jpg"):
            raise ValueError(f"image_ext must be '.png' or '.jpg', got {image_ext!r}")
        if not split or "/" in split or split in (".", ".."):
            raise ValueError(f"split must be a plain folder name, got {split!r}")
        self.root = Path(root)
        self.split = split
        self.depth_scale = float(depth_scale)
        self.image_ext = ext
        self.jpg_quality = int(jpg_quality)
        self.overwrite = overwrite
        self._split_dir = self.root / split
        self._split_dir.mkdir(parents=True, exist_ok=True)
        # scene_id -> im_id -> JSON entry
        self._scene_camera: dict[int, dict[int, dict[str, object]]] = {}
        self._scene_gt: dict[int, dict[int, list[dict[str, object]]]] = {}
        self._scene_gt_info: dict[int, dict[int, list[dict[str, object]]]] = {}
        self._first_camera: tuple[Camera, int, int] | None = None  # camera, scene, im
        self._models_info: dict[int, dict[str, object]] = {}
        self._made_dirs: set[Path] = set()
        if workers is None:
            workers = min(4, os.cpu_count() or 1)
        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        self.workers = int(workers)
        self._pool: ThreadPoolExecutor | None = None
        self._pending: list[Future[None]] = []

    def __enter__(self) -> BopMultiViewWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.finish()
        else:
            self._drain(raise_errors=False)

    def _submit(self, jobs: list[tuple[Path, np.ndarray, list[int]]]) -> None:
        if self.workers == 0:
            _encode_and_write(jobs)
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="bop-writer")
        self._pending.append(self._pool.submit(_encode_and_write, jobs))
        # bound the memory held by queued images; surface errors early
        while len(self._pending) > 2 * self.workers:
            self._pending.pop(0).result()

    def _drain(self, raise_errors: bool = True) -> None:
        """Wait for all background writes; re-raise the first error."""
        pending, self._pending = self._pending, []
        first: BaseException | None = None
        for f in pending:
            e = f.exception()
            if first is None and e is not None:
                first = e
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        if first is not None and raise_errors:
            raise first

    def _dir(self, path: Path) -> Path:
        if path not in self._made_dirs:
            path.mkdir(parents=True, exist_ok=True)
            self._made_dirs.add(path)
        return path

    # --- models ----------------------------------------------------------------------------

    def write_models(self, models: Sequence[tuple[int, ModelInfo, PlySource]]) -> None:
        """Write `models/obj_{obj_id:06d}.ply` and (merged with earlier calls)
        `models/models_info.json`.

        Args:
            models: (obj_id, ModelInfo in mm, ply) per object; `ply` is a callable writing the PLY
                to the path it is given (e.g. `lambda p: save_instrument_ply(inst, p)`; the path
                ends in ".ply"), the PLY file's bytes, the path of a PLY to copy, or None.
        """
        d = self._dir(self.root / "models")
        for obj_id, info, ply in models:
            obj_id = int(obj_id)
            if obj_id < 0:
                raise ValueError(f"models: obj_id must be >= 0, got {obj_id}")
            path = d / f"obj_{obj_id:06d}.ply"
            if callable(ply):
                tmp = d / f".obj_{obj_id:06d}.{os.getpid()}.tmp.ply"
                ply(tmp)
                if not tmp.is_file():
                    raise ValueError(f"models: the PLY writer of object {obj_id} wrote no file")
                os.replace(tmp, path)
            elif isinstance(ply, bytes):
                write_bytes_atomic(path, ply)
            elif ply is not None:
                src = Path(ply)
                if not src.is_file():
                    raise ValueError(f"models: PLY of object {obj_id} not found: {src}")
                if src.resolve() != path.resolve():
                    tmp = d / f".obj_{obj_id:06d}.{os.getpid()}.tmp.ply"
                    shutil.copyfile(src, tmp)
                    os.replace(tmp, path)
            self._models_info[obj_id] = info.to_bop_dict()
        write_json_atomic(
            d / "models_info.json", {str(k): v for k, v in sorted(self._models_info.items())}
        )

    # --- images ----------------------------------------------------------------------------

    def add_image(
        self,
        scene_id: int,
        im_id: int,
        camera: Camera,
        rgb: np.ndarray,
        depth: np.ndarray | None,
        time_us: int,
        gt: Sequence[tuple[int, np.ndarray]] = (),
        masks: Sequence[np.ndarray] = (),
        masks_visib: Sequence[np.ndarray] = (),
        gt_infos: Sequence[GtInfo] | None = None,
    ) -> None:
        """Write one image and record its JSON entries.

        Args:
            scene_id: `scene_id_of(recording, camera)`.
            im_id: image id (>= 0), unique within the scene.
            camera: its K, distortion, `T_cam_from_world` (mm) and size.
            rgb: (H, W, 3) uint8 RGB.
            depth: (H, W) float mm (0 / non-finite = missing) or None (no depth file).
            time_us: capture time, microseconds.
            gt: (obj_id, T_cam_from_obj (4, 4) mm) per instance.
            masks: per instance (H, W) bool full silhouette, or empty.
            masks_visib: per instance (H, W) bool visible part, or empty.
            gt_infos: per instance `GtInfo`; default: `compute_gt_info` when both mask lists are
                given (with the stored, quantised depth), else no scene_gt_info entry.
        """
        scene_id, im_id = int(scene_id), int(im_id)
        rgb, depth = _checked_image(scene_id, im_id, camera, rgb, depth)
        h, w = camera.height, camera.width
        n = len(gt)
        gt_rows = _gt_rows(gt)
        for name, lst in (("masks", masks), ("masks_visib", masks_visib)):
            if len(lst) not in (0, n):
                raise ValueError(f"{name}: need one mask per gt instance ({n}), got {len(lst)}")
        if gt_infos is not None and len(gt_infos) != n:
            raise ValueError(f"gt_infos: need one per gt instance ({n}), got {len(gt_infos)}")
        m_amodal = [_as_mask(m, (h, w), f"masks[{k}]") for k, m in enumerate(masks)]
        m_visib = [_as_mask(m, (h, w), f"masks_visib[{k}]") for k, m in enumerate(masks_visib)]

        scene_dir = self._split_dir / f"{scene_id:06d}"
        cams = self._new_image(scene_id, im_id, scene_dir)
        jobs, depth_stored = self._image_jobs(scene_dir, im_id, rgb, depth, m_amodal, m_visib)
        self._submit(jobs)

        cams[im_id] = _camera_entry(camera, self.depth_scale, time_us)
        self._scene_gt.setdefault(scene_id, {})[im_id] = gt_rows
        if gt_infos is None and n and m_amodal and m_visib:
            gt_infos = [compute_gt_info(m_amodal[k], m_visib[k], depth_stored) for k in range(n)]
        if gt_infos is not None:
            self._scene_gt_info.setdefault(scene_id, {})[im_id] = [
                g.to_bop_dict() for g in gt_infos
            ]
        if self._first_camera is None or (scene_id, im_id) < self._first_camera[1:]:
            self._first_camera = (camera, scene_id, im_id)

    def _new_image(
        self, scene_id: int, im_id: int, scene_dir: Path
    ) -> dict[int, dict[str, object]]:
        """The scene's scene_camera entries (a new scene is refused where its file exists,
        unless `overwrite`); refuses an image id already added."""
        cams = self._scene_camera.get(scene_id)
        if cams is None:
            if not self.overwrite and (scene_dir / "scene_camera.json").exists():
                raise DatasetError(
                    f"{scene_dir / 'scene_camera.json'} exists; pass overwrite=True to replace it"
                )
            cams = self._scene_camera[scene_id] = {}
        if im_id in cams:
            raise ValueError(f"scene {scene_id}: image {im_id} was already added")
        return cams

    def _image_jobs(
        self,
        scene_dir: Path,
        im_id: int,
        rgb: np.ndarray,
        depth: np.ndarray | None,
        m_amodal: Sequence[np.ndarray],
        m_visib: Sequence[np.ndarray],
    ) -> tuple[list[tuple[Path, np.ndarray, list[int]]], np.ndarray | None]:
        """The image's files for the background writer (rgb, depth, masks) and the stored
        (quantised) depth."""
        # every array handed to the background writer is a fresh copy owned by it
        name = f"{im_id:06d}"
        jobs: list[tuple[Path, np.ndarray, list[int]]] = []
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        rgb_path = self._dir(scene_dir / "rgb") / (name + self.image_ext)
        if self.image_ext == ".png":
            jobs.append((rgb_path, bgr, _PNG_PARAMS))
        else:
            jobs.append((rgb_path, bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpg_quality]))
        depth_stored = None
        if depth is not None:
            depth_stored = encode_depth(depth, self.depth_scale)  # decides px_count_valid
            jobs.append(
                (self._dir(scene_dir / "depth") / (name + ".png"), depth_stored, _PNG_PARAMS)
            )
        for sub, lst in (("mask", m_amodal), ("mask_visib", m_visib)):
            if lst:
                d = self._dir(scene_dir / sub)
                for k, m in enumerate(lst):
                    jobs.append((d / f"{name}_{k:06d}.png", m.astype(np.uint8) * 255, _PNG_PARAMS))
        return jobs, depth_stored

    # --- finish ----------------------------------------------------------------------------

    def finish(self, camera_json: dict[str, object] | None = None, targets: bool = True) -> None:
        """Write every scene's scene_camera.json, scene_gt.json and (when any entry is known)
        scene_gt_info.json, the root camera.json (`camera_json`, default: from the image with the
        lowest (scene_id, im_id)) and, when `targets`, test_targets_bop19.json (one entry per
        (scene_id, im_id, obj_id) with ground truth, with its instance count; pass False when
        writing a non-test split beside a test split). May be called again after more
        `add_image` calls."""
        self._drain()
        for scene_id in sorted(self._scene_camera):
            d = self._split_dir / f"{scene_id:06d}"
            d.mkdir(parents=True, exist_ok=True)
            cams = self._scene_camera[scene_id]
            write_json_atomic(d / "scene_camera.json", {str(k): cams[k] for k in sorted(cams)})
            gts = self._scene_gt.get(scene_id, {})
            write_json_atomic(d / "scene_gt.json", {str(k): gts[k] for k in sorted(gts)})
            infos = self._scene_gt_info.get(scene_id)
            if infos:
                write_json_atomic(
                    d / "scene_gt_info.json", {str(k): infos[k] for k in sorted(infos)}
                )
        if camera_json is None and self._first_camera is not None:
            cam = self._first_camera[0]
            camera_json = {
                "cx": float(cam.K[0, 2]),
                "cy": float(cam.K[1, 2]),
                "fx": float(cam.K[0, 0]),
                "fy": float(cam.K[1, 1]),
                "width": cam.width,
                "height": cam.height,
                "depth_scale": self.depth_scale,
            }
        if camera_json is not None:
            self.root.mkdir(parents=True, exist_ok=True)
            write_json_atomic(self.root / "camera.json", dict(camera_json))
        if not targets:
            return
        rows_out: list[dict[str, int]] = []
        for scene_id in sorted(self._scene_gt):
            for im_id, rows in sorted(self._scene_gt[scene_id].items()):
                counts: dict[int, int] = {}
                for r in rows:
                    oid = int(r["obj_id"])  # type: ignore[call-overload]
                    counts[oid] = counts.get(oid, 0) + 1
                rows_out.extend(
                    {"im_id": im_id, "inst_count": c, "obj_id": oid, "scene_id": scene_id}
                    for oid, c in sorted(counts.items())
                )
        write_json_atomic(self.root / "test_targets_bop19.json", rows_out)
