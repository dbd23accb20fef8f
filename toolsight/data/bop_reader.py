"""Reader for the MVPSP variant of BOP scenewise datasets.

Layout (`scene_id = recording * 1000 + camera`)::

    root/camera.json                      optional: cx, cy, fx, fy, width, height, depth_scale
    root/test_targets_bop19.json          optional: [{scene_id, im_id, obj_id, inst_count}]
    root/{split}/test_targets*.json       optional, the same per split (MVPSP); used first
    root/models/models_info.json          {str(obj_id): BOP models_info entry}, mm
    root/models/obj_{obj_id:06d}.ply      mm (models_eval/ when there is no models/: MVPSP)
    root/{split}/{scene_id:06d}/scene_camera.json   {str(im_id): {cam_K, cam_R_w2c, cam_t_w2c,
                                                      depth_scale, time_us,
                                                      [cam_dist | dist_coeffs], [width, height]}}
    root/{split}/{scene_id:06d}/scene_gt.json       optional: {str(im_id): [{obj_id, cam_R_m2c,
                                                      cam_t_m2c}]}
    root/{split}/{scene_id:06d}/scene_gt_info.json  optional: {str(im_id): [GtInfo entry]}
    root/{split}/{scene_id:06d}/rgb/{im_id:06d}.png|.jpg  (or gray/)
    root/{split}/{scene_id:06d}/depth/{im_id:06d}.png     optional: uint16, mm = value * depth_scale
    root/{split}/{scene_id:06d}/mask[_visib]/{im_id:06d}_{gt_idx:06d}.png   optional: 0/255

Only `scene_camera.json` and the rgb images are required; everything else is read when present.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from toolsight.data.bop_json import read_json
from toolsight.data.bop_types import (
    DatasetError,
    GtInfo,
    GtInstance,
    ImageInfo,
    MultiViewSample,
    split_scene_id,
)
from toolsight.data.frameset import FrameSet, View
from toolsight.geometry.camera import Camera
from toolsight.geometry.conventions import K_from_bop, T_from_bop

if TYPE_CHECKING:
    from toolsight.instruments.model_info import ModelInfo

#: Image folders and extensions searched for a colour image, in order.
RGB_DIRS: tuple[str, ...] = ("rgb", "gray")
RGB_EXTS: tuple[str, ...] = (".png", ".jpg", ".jpeg")
DEPTH_EXTS: tuple[str, ...] = (".png", ".tif")
#: Model folders searched, in order (BOP: models/ for the method, models_eval/ for scoring).
MODEL_DIRS: tuple[str, ...] = ("models", "models_eval")
#: Default time tolerance of a multi-view sample, microseconds (MVPSP: 8 ms).
DEFAULT_TOL_US = 8000


def _listing(path: Path, limit: int = 20) -> str:
    try:
        names = sorted(p.name + ("/" if p.is_dir() else "") for p in path.iterdir())
    except OSError:
        return "(cannot list)"
    if not names:
        return "(empty)"
    more = f", ... ({len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _numbers(entry: dict[str, object], key: str, n: int, where: str) -> np.ndarray:
    """`entry[key]` as (n,) float64; `DatasetError` naming `where` and `key` otherwise."""
    if key not in entry:
        raise DatasetError(f"{where}: field '{key}' is missing")
    try:
        arr = np.asarray(entry[key], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: field '{key}' must be a list of numbers") from None
    if arr.size != n:
        raise DatasetError(f"{where}: field '{key}' needs {n} numbers, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{where}: field '{key}' has non-finite values")
    return arr


def _number(entry: dict[str, object], key: str, where: str) -> float:
    try:
        v = float(entry[key])  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: field '{key}' must be a number, got {entry[key]!r}") from None
    if not np.isfinite(v):
        raise DatasetError(f"{where}: field '{key}' must be finite, got {v}")
    return v


def _integer(entry: dict[str, object], key: str, where: str) -> int:
    """`entry[key]`, an integral number; `DatasetError` naming `where` and `key` otherwise."""
    if key not in entry:
        raise DatasetError(f"{where}: field '{key}' is missing")
    v = _number(entry, key, where)
    if v != int(v):
        raise DatasetError(f"{where}: field '{key}' must be an integer")
    return int(v)


def _int_keyed(data: object, path: Path) -> dict[int, object]:
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object keyed by image id")
    out: dict[int, object] = {}
    for k, v in data.items():
        try:
            out[int(k)] = v
        except ValueError:
            raise DatasetError(f"{path}: key {k!r} is not an integer id") from None
    return out


def _image_lists(path: Path) -> Iterator[tuple[int, list[object]]]:
    """(image id, its list of per-instance entries) of a scene_gt(_info).json file, in file
    order; `DatasetError` at the first image whose value is not a list."""
    for im_id, lst in _int_keyed(read_json(path), path).items():
        if not isinstance(lst, list):
            raise DatasetError(f"{path} image '{im_id}': expected a list")
        yield im_id, lst


def _objects(entries: list[object], where: str) -> Iterator[tuple[str, dict[str, object]]]:
    """(f"{where} {k}", entry k) of a JSON list of objects; `DatasetError` at the first entry
    that is not an object."""
    for k, entry in enumerate(entries):
        where_k = f"{where} {k}"
        if not isinstance(entry, dict):
            raise DatasetError(f"{where_k}: expected an object")
        yield where_k, entry


@dataclass(frozen=True, eq=False)
class _CamEntry:
    K: np.ndarray
    T_cam_from_world: np.ndarray
    dist: np.ndarray
    depth_scale: float
    time_us: int | None
    width: int | None
    height: int | None


def _parse_cam_entry(entry: object, where: str) -> _CamEntry:
    if not isinstance(entry, dict):
        raise DatasetError(f"{where}: expected an object, got {type(entry).__name__}")
    K = K_from_bop(_numbers(entry, "cam_K", 9, where))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"{where}: field 'cam_K' needs positive focal lengths")
    has_R, has_t = "cam_R_w2c" in entry, "cam_t_w2c" in entry
    if has_R != has_t:
        raise DatasetError(f"{where}: 'cam_R_w2c' and 'cam_t_w2c' must be given together")
    if has_R:
        R = _numbers(entry, "cam_R_w2c", 9, where)
        T = T_from_bop(R, _numbers(entry, "cam_t_w2c", 3, where))
    else:  # single-view BOP data: world = camera frame
        T = np.eye(4)
    dist = np.zeros(0)
    for key in ("cam_dist", "dist_coeffs"):
        if key in entry:
            try:
                dist = np.asarray(entry[key], dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise DatasetError(f"{where}: field '{key}' must be a list of numbers") from None
            if dist.size not in (0, 4, 5, 8, 12, 14):
                raise DatasetError(
                    f"{where}: field '{key}' needs 4, 5, 8, 12 or 14 numbers, got {dist.size}"
                )
            break
    depth_scale = _number(entry, "depth_scale", where) if "depth_scale" in entry else 1.0
    if depth_scale <= 0:
        raise DatasetError(f"{where}: field 'depth_scale' must be > 0, got {depth_scale}")
    time_us = None
    if entry.get("time_us") is not None:
        time_us = int(round(_number(entry, "time_us", where)))
    size: list[int | None] = []
    for key in ("width", "height"):
        if entry.get(key) is None:
            size.append(None)
            continue
        v = _number(entry, key, where)
        if v <= 0 or v != int(v):
            raise DatasetError(f"{where}: field '{key}' must be a positive integer, got {v}")
        size.append(int(v))
    return _CamEntry(K, T, dist, depth_scale, time_us, size[0], size[1])


def group_by_time(
    images: Sequence[tuple[int, int, int, int]], tol_us: int = DEFAULT_TOL_US
) -> list[dict[int, tuple[int, int]]]:
    """Group the images of one recording into multi-view samples by capture time.

    Args:
        images: (cam_id, scene_id, im_id, time_us) per image.
        tol_us: maximum time span of a sample, microseconds.

    Returns:
        Samples in time order, each cam_id -> (scene_id, im_id) in increasing cam_id order.

    Rule (greedy, deterministic): sort all images by (time_us, cam_id, im_id). The earliest image
    not yet in a sample is the anchor of a new sample; every other camera joins with its
    earliest unassigned image if that image is at most `tol_us` after the anchor. As the anchor is
    the earliest unassigned image, that is the camera's image nearest to the anchor, every sample
    spans at most `tol_us` (all its images lie within `tol_us` of each other), and every image
    ends up in exactly one sample (an image with no partner forms a one-view sample), whichever
    cameras or images are missing.
    """
    if tol_us < 0:
        raise ValueError(f"tol_us must be >= 0, got {tol_us}")
    per_cam: dict[int, list[tuple[int, int, int]]] = {}
    for cam, scene_id, im_id, t in images:
        per_cam.setdefault(int(cam), []).append((int(t), int(im_id), int(scene_id)))
    for lst in per_cam.values():
        lst.sort()
    cams = sorted(per_cam)
    pool = sorted((t, cam, i) for cam in cams for i, (t, _, _) in enumerate(per_cam[cam]))
    ptr = dict.fromkeys(cams, 0)
    samples: list[dict[int, tuple[int, int]]] = []
    for t_anchor, cam_anchor, i in pool:
        if i < ptr[cam_anchor]:
            continue  # already joined an earlier sample
        sample: dict[int, tuple[int, int]] = {}
        for cam in cams:
            j = ptr[cam]
            if j < len(per_cam[cam]) and per_cam[cam][j][0] - t_anchor <= tol_us:
                t, im_id, scene_id = per_cam[cam][j]
                sample[cam] = (scene_id, im_id)
                ptr[cam] = j + 1
        samples.append(sample)
    return samples


def group_by_im_id(images: Sequence[tuple[int, int, int]]) -> list[dict[int, tuple[int, int]]]:
    """Group images without timestamps: (cam_id, scene_id, im_id) with equal im_id form a sample.

    Returns samples in increasing im_id order, each cam_id -> (scene_id, im_id).
    """
    by_im: dict[int, dict[int, tuple[int, int]]] = {}
    for cam, scene_id, im_id in sorted(images, key=lambda x: (x[2], x[0])):
        by_im.setdefault(int(im_id), {})[int(cam)] = (int(scene_id), int(im_id))
    return [by_im[k] for k in sorted(by_im)]


def group_complete(
    images: Sequence[tuple[int, int, int, int]],
    cams: Sequence[int],
    tol_us: int = DEFAULT_TOL_US,
) -> list[dict[int, tuple[int, int]]]:
    """Complete multi-view samples of one recording: one image of every camera in `cams`,
    all within `tol_us`, as the MVPSP reference loader forms them.

    Args:
        images: (cam_id, scene_id, im_id, time_us) per image.
        cams: the cameras every sample must have (an empty list of samples when one has no
            image).

    Rule: take every camera's earliest unused image; while they span more than `tol_us`,
    replace the earliest of them by that camera's next image. Then tighten: for each camera in
    cam_id order, take its next image instead when the sample still spans at most `tol_us`
    (counting the images it held before) and the standard deviation of its times drops;
    repeat until nothing changes. Emit the sample and move past its images. Images not in a
    sample are left out.
    """
    if tol_us < 0:
        raise ValueError(f"tol_us must be >= 0, got {tol_us}")
    order = sorted({int(c) for c in cams})
    per_cam: dict[int, list[tuple[int, int, int]]] = {c: [] for c in order}
    for cam, scene_id, im_id, t in images:
        if int(cam) in per_cam:
            per_cam[int(cam)].append((int(t), int(im_id), int(scene_id)))
    for lst in per_cam.values():
        lst.sort()
    if not order or any(not lst for lst in per_cam.values()):
        return []
    idx = dict.fromkeys(order, 0)
    samples: list[dict[int, tuple[int, int]]] = []

    def time(c: int, i: int) -> int:
        return per_cam[c][i][0]

    while all(idx[c] < len(per_cam[c]) for c in order):
        ts = {c: time(c, idx[c]) for c in order}
        exhausted = False
        while max(ts.values()) - min(ts.values()) > tol_us:
            c_min = min(order, key=lambda c: ts[c])
            idx[c_min] += 1
            if idx[c_min] >= len(per_cam[c_min]):
                exhausted = True
                break
            ts[c_min] = time(c_min, idx[c_min])
        if exhausted:
            break
        start, end = min(ts.values()), max(ts.values())
        std = float(np.std(list(ts.values())))
        improved = True
        while improved:
            improved = False
            for c in order:
                if idx[c] + 1 >= len(per_cam[c]):
                    continue
                t_new = time(c, idx[c] + 1)
                lo, hi = min(start, t_new), max(end, t_new)
                if hi - lo > tol_us:
                    continue
                cand = {**ts, c: t_new}
                cand_std = float(np.std(list(cand.values())))
                if cand_std >= std:
                    continue
                idx[c] += 1
                ts, start, end, std = cand, lo, hi, cand_std
                improved = True
        samples.append({c: (per_cam[c][idx[c]][2], per_cam[c][idx[c]][1]) for c in order})
        for c in order:
            idx[c] += 1
    return samples


@dataclass(frozen=True)
class MultiViewGrouping:
    """How `multiview_grouping` grouped the images of the selected cameras.

    samples: the samples kept; n_images: images of the selected cameras; n_left_out: images in
    no kept sample; incomplete_recordings: recording -> selected cameras it has no images of
    (no complete sample can be formed there).
    """

    samples: list[MultiViewSample]
    n_images: int
    n_left_out: int
    cams: tuple[int, ...]
    complete: bool
    incomplete_recordings: dict[int, list[int]]

    def summary(self) -> str:
        """One line for the CLI: samples, cameras, images left out and why."""
        kind = "complete" if self.complete else "partial allowed"
        text = (
            f"{len(self.samples)} multi-view samples of cameras "
            f"{','.join(str(c) for c in self.cams)} ({kind}); {self.n_left_out} of "
            f"{self.n_images} images left out"
        )
        if self.incomplete_recordings:
            text += "; recordings without every camera: " + ", ".join(
                f"{r} (no cam {','.join(str(c) for c in m)})"
                for r, m in sorted(self.incomplete_recordings.items())
            )
        if self.complete and self.n_left_out:
            text += " (--min-views N keeps groups of at least N views)"
        return text


class BopMultiViewDataset:
    """Read access to one split of an MVPSP-style BOP dataset (see the module docstring).

    JSON files are parsed on first use and cached; images are read on every call.
    """

    def __init__(
        self, root: str | Path, split: str = "test", rig: Mapping[int, Camera] | None = None
    ) -> None:
        """Args:
        root: the dataset folder; split: its split folder (test, train, val, ...).
        rig: cam_id -> camera (a `toolsight.rig.Rig`'s `cameras`, `toolsight predict --rig`)
            that replaces the K, distortion and extrinsics of every image of that camera in
            `scene_camera.json`; every camera of the split must be in it and its image size
            must be the images'.
        """
        self.root: Path = Path(root)
        self.split: str = split
        self._rig: dict[int, Camera] | None = None if rig is None else dict(rig)
        if not self.root.is_dir():
            parent = self.root.parent
            raise DatasetError(
                f"dataset root {self.root} is not a directory"
                + (f" ({parent} has: {_listing(parent)})" if parent.is_dir() else "")
            )
        self._split_dir = self.root / split
        if not self._split_dir.is_dir():
            raise DatasetError(
                f"{self._split_dir}: split {split!r} not found; {self.root} has: "
                f"{_listing(self.root)}"
            )
        self._scene_dirs: dict[int, Path] = {}
        for p in sorted(self._split_dir.iterdir()):
            if p.is_dir() and p.name.isdigit():
                sid = int(p.name)
                if sid in self._scene_dirs:
                    raise DatasetError(f"{self._split_dir}: scene {sid} appears twice ({p.name})")
                self._scene_dirs[sid] = p
        if self._rig is not None:
            missing = sorted(set(self.cameras()) - set(self._rig))
            if missing:
                raise DatasetError(
                    f"rig: cameras {missing} of {self._split_dir} are not in the rig "
                    f"(rig cameras: {sorted(self._rig)})"
                )
        self._cams: dict[int, dict[int, _CamEntry]] = {}
        self._gt: dict[int, dict[int, list[tuple[int, np.ndarray]]]] = {}
        self._gt_info: dict[int, dict[int, list[GtInfo]] | None] = {}
        self._cameras: dict[tuple[int, int], Camera] = {}
        self._camera_json: dict[str, object] | None = None
        self._camera_json_loaded = False

    def __repr__(self) -> str:
        return f"BopMultiViewDataset({str(self.root)!r}, split={self.split!r})"

    # --- ids -------------------------------------------------------------------------------

    def scene_ids(self) -> list[int]:
        """All scene ids of the split, sorted."""
        return sorted(self._scene_dirs)

    def recordings(self) -> list[int]:
        """All recording ids, sorted."""
        return sorted({split_scene_id(s)[0] for s in self._scene_dirs})

    def cameras(self) -> list[int]:
        """All camera ids (over all recordings), sorted."""
        return sorted({split_scene_id(s)[1] for s in self._scene_dirs})

    def scene_dir(self, scene_id: int) -> Path:
        """The folder of `scene_id`."""
        try:
            return self._scene_dirs[int(scene_id)]
        except KeyError:
            raise DatasetError(
                f"{self._split_dir}: no scene {scene_id} (scenes: {self.scene_ids()[:20]}"
                f"{' ...' if len(self._scene_dirs) > 20 else ''})"
            ) from None

    def image_ids(self, scene_id: int) -> list[int]:
        """Image ids of `scene_id` (keys of its scene_camera.json), sorted."""
        return sorted(self._scene_cams(scene_id))

    # --- cameras ---------------------------------------------------------------------------

    def camera_json(self) -> dict[str, object] | None:
        """The root `camera.json` (BOP: cx, cy, fx, fy, width, height, depth_scale) or None."""
        if not self._camera_json_loaded:
            path = self.root / "camera.json"
            if path.is_file():
                data = read_json(path)
                if not isinstance(data, dict):
                    raise DatasetError(f"{path}: expected a JSON object")
                self._camera_json = data
            self._camera_json_loaded = True
        return self._camera_json

    def _scene_cams(self, scene_id: int) -> dict[int, _CamEntry]:
        scene_id = int(scene_id)
        if scene_id not in self._cams:
            path = self.scene_dir(scene_id) / "scene_camera.json"
            data = _int_keyed(read_json(path), path)
            self._cams[scene_id] = {
                im_id: _parse_cam_entry(e, f"{path} image '{im_id}'")
                for im_id, e in sorted(data.items())
            }
        return self._cams[scene_id]

    def _cam_entry(self, scene_id: int, im_id: int) -> _CamEntry:
        cams = self._scene_cams(scene_id)
        try:
            return cams[int(im_id)]
        except KeyError:
            path = self.scene_dir(scene_id) / "scene_camera.json"
            raise DatasetError(f"{path}: no image {im_id}") from None

    def _image_size(self, scene_id: int, im_id: int, entry: _CamEntry) -> tuple[int, int]:
        """(width, height): scene_camera entry, else the rgb file header, else camera.json."""
        if entry.width is not None and entry.height is not None:
            return entry.width, entry.height
        path = self.rgb_path(scene_id, im_id)
        if path is not None:
            from PIL import Image

            try:
                with Image.open(path) as im:
                    return int(im.size[0]), int(im.size[1])
            except OSError as e:
                raise DatasetError(f"{path}: cannot read image header ({e})") from None
        cj = self.camera_json()
        if cj is not None and "width" in cj and "height" in cj:
            where = str(self.root / "camera.json")
            return int(_number(cj, "width", where)), int(_number(cj, "height", where))
        raise DatasetError(
            f"{self.scene_dir(scene_id) / 'scene_camera.json'} image '{im_id}': no width/height, "
            "no rgb image and no camera.json to take the image size from"
        )

    def camera(self, scene_id: int, im_id: int) -> Camera:
        """Camera of one image: K, distortion, `T_cam_from_world` (mm), image size (the rig's
        camera when the dataset was opened with one)."""
        key = (int(scene_id), int(im_id))
        if key not in self._cameras:
            e = self._cam_entry(scene_id, im_id)
            w, h = self._image_size(scene_id, im_id, e)
            cam_id = split_scene_id(int(scene_id))[1]
            if self._rig is not None:
                rc = self._rig[cam_id]
                if (rc.width, rc.height) != (w, h):
                    raise DatasetError(
                        f"rig camera {cam_id} is {rc.width}x{rc.height}, but scene {scene_id} "
                        f"image {im_id} is {w}x{h}"
                    )
                self._cameras[key] = Camera(rc.K, w, h, rc.T_cam_from_world, rc.dist)
            else:
                self._cameras[key] = Camera(e.K, w, h, e.T_cam_from_world, e.dist)
        return self._cameras[key]

    def image_info(self, scene_id: int, im_id: int) -> ImageInfo:
        """The scene_camera.json record of one image."""
        e = self._cam_entry(scene_id, im_id)
        return ImageInfo(
            int(scene_id), int(im_id), self.camera(scene_id, im_id), e.depth_scale, e.time_us
        )

    # --- images ----------------------------------------------------------------------------

    def rgb_path(self, scene_id: int, im_id: int) -> Path | None:
        """Path of the colour image (rgb/ or gray/, .png/.jpg/.jpeg), None when absent."""
        d = self.scene_dir(scene_id)
        for sub in RGB_DIRS:
            for ext in RGB_EXTS:
                p = d / sub / f"{int(im_id):06d}{ext}"
                if p.is_file():
                    return p
        return None

    def load_rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB (grey images are replicated to 3 channels)."""
        path = self.rgb_path(scene_id, im_id)
        if path is None:
            raise DatasetError(
                f"{self.scene_dir(scene_id)}: no image {int(im_id):06d}{{{','.join(RGB_EXTS)}}} "
                f"in {' or '.join(RGB_DIRS)}/"
            )
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"{path}: cannot decode image")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def depth_path(self, scene_id: int, im_id: int) -> Path | None:
        """Path of the depth image, None when absent."""
        d = self.scene_dir(scene_id) / "depth"
        for ext in DEPTH_EXTS:
            p = d / f"{int(im_id):06d}{ext}"
            if p.is_file():
                return p
        return None

    def load_depth(self, scene_id: int, im_id: int) -> np.ndarray | None:
        """(H, W) float32 depth in mm (value * depth_scale), 0 = missing; None when the dataset
        has no depth image for it."""
        path = self.depth_path(scene_id, im_id)
        if path is None:
            return None
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise DatasetError(f"{path}: cannot decode depth image")
        if raw.ndim != 2:
            raise DatasetError(f"{path}: depth must be single-channel, got shape {raw.shape}")
        scale = self._cam_entry(scene_id, im_id).depth_scale
        return raw.astype(np.float32) * np.float32(scale)

    def has_depth(self) -> bool:
        """True when every scene has a depth/ folder."""
        return bool(self._scene_dirs) and all(
            (d / "depth").is_dir() for d in self._scene_dirs.values()
        )

    # --- ground truth ----------------------------------------------------------------------

    def _scene_gt(self, scene_id: int) -> dict[int, list[tuple[int, np.ndarray]]]:
        scene_id = int(scene_id)
        if scene_id not in self._gt:
            path = self.scene_dir(scene_id) / "scene_gt.json"
            out: dict[int, list[tuple[int, np.ndarray]]] = {}
            if path.is_file():
                for im_id, lst in _image_lists(path):
                    items = []
                    for where, g in _objects(lst, f"{path} image '{im_id}' gt"):
                        obj_id = _integer(g, "obj_id", where)
                        T = T_from_bop(
                            _numbers(g, "cam_R_m2c", 9, where), _numbers(g, "cam_t_m2c", 3, where)
                        )
                        items.append((obj_id, T))
                    out[im_id] = items
            self._gt[scene_id] = out
        return self._gt[scene_id]

    def _scene_gt_info(self, scene_id: int) -> dict[int, list[GtInfo]] | None:
        scene_id = int(scene_id)
        if scene_id not in self._gt_info:
            path = self.scene_dir(scene_id) / "scene_gt_info.json"
            out: dict[int, list[GtInfo]] | None = None
            if path.is_file():
                out = {}
                for im_id, lst in _image_lists(path):
                    out[im_id] = [
                        GtInfo.from_bop_dict(e, f"{path} image '{im_id}' gt {k}")
                        for k, e in enumerate(lst)
                    ]
            self._gt_info[scene_id] = out
        return self._gt_info[scene_id]

    def gt(self, scene_id: int, im_id: int) -> list[GtInstance]:
        """Ground-truth instances of one image; [] when the scene has no scene_gt.json."""
        items = self._scene_gt(scene_id).get(int(im_id), [])
        infos_all = self._scene_gt_info(scene_id) if items else None
        infos = infos_all.get(int(im_id)) if infos_all is not None else None
        if infos is not None and len(infos) != len(items):
            d = self.scene_dir(scene_id)
            raise DatasetError(
                f"{d / 'scene_gt_info.json'} image '{im_id}': {len(infos)} entries, but "
                f"{d / 'scene_gt.json'} has {len(items)}"
            )
        return [
            GtInstance(k, obj_id, T.copy(), infos[k] if infos is not None else None)
            for k, (obj_id, T) in enumerate(items)
        ]

    def load_mask(
        self, scene_id: int, im_id: int, gt_idx: int, visible: bool = True
    ) -> np.ndarray | None:
        """(H, W) bool mask of instance `gt_idx`: visible part (mask_visib/) or full silhouette
        (mask/); None when the file is absent."""
        sub = "mask_visib" if visible else "mask"
        path = self.scene_dir(scene_id) / sub / f"{int(im_id):06d}_{int(gt_idx):06d}.png"
        if not path.is_file():
            return None
        m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise DatasetError(f"{path}: cannot decode mask")
        return m > 0

    # --- multi-view ------------------------------------------------------------------------

    def multiview_samples(
        self,
        cams: Sequence[int] | None = None,
        tol_us: int = DEFAULT_TOL_US,
        min_views: int | None = None,
    ) -> list[MultiViewSample]:
        """Multi-view samples of every recording, sorted by (recording, index); see
        `multiview_grouping` (this is its `samples`)."""
        return self.multiview_grouping(cams, tol_us, min_views).samples

    def multiview_grouping(
        self,
        cams: Sequence[int] | None = None,
        tol_us: int = DEFAULT_TOL_US,
        min_views: int | None = None,
    ) -> MultiViewGrouping:
        """Group the images of `cams` into multi-view samples, per recording.

        Args:
            cams: camera ids to use (default: every camera of the split); each must exist.
            tol_us: maximum time span of a sample, microseconds (MVPSP: 8 ms).
            min_views: None (default) or the number of cameras: complete samples only, one
                image of every camera (`group_complete`, the MVPSP reference loader's rule;
                a recording without some camera gives none). A smaller number: every image in
                one sample (`group_by_time`), samples with fewer views dropped (indices stay
                those before dropping).

        Images without `time_us` (all of a recording's) are grouped by im_id instead
        (`group_by_im_id`); a mix raises `DatasetError`.
        """
        if tol_us < 0:
            raise ValueError(f"tol_us must be >= 0, got {tol_us}")
        wanted = self._wanted_cameras(cams)
        if min_views is not None and not 1 <= min_views <= len(wanted):
            raise ValueError(
                f"min_views must be between 1 and the number of cameras ({len(wanted)}), "
                f"got {min_views}"
            )
        complete = min_views is None or min_views == len(wanted)
        by_rec: dict[int, list[int]] = {}
        for sid in self.scene_ids():
            rec, cam = split_scene_id(sid)
            if cam in wanted:
                by_rec.setdefault(rec, []).append(sid)
        out: list[MultiViewSample] = []
        n_images = 0
        incomplete: dict[int, list[int]] = {}
        for rec in sorted(by_rec):
            timed, untimed = self._recording_images(rec, by_rec[rec])
            n_images += len(timed) + len(untimed)
            present = {split_scene_id(sid)[1] for sid in by_rec[rec]}
            if wanted - present:
                incomplete[rec] = sorted(wanted - present)
            if complete:
                if timed:
                    groups = group_complete(timed, sorted(wanted), tol_us)
                else:
                    groups = [g for g in group_by_im_id(untimed) if len(g) == len(wanted)]
                out.extend(MultiViewSample(rec, i, g) for i, g in enumerate(groups))
            else:
                groups = group_by_time(timed, tol_us) if timed else group_by_im_id(untimed)
                assert min_views is not None
                out.extend(
                    MultiViewSample(rec, i, g) for i, g in enumerate(groups) if len(g) >= min_views
                )
        n_used = sum(len(s) for s in out)
        return MultiViewGrouping(
            out, n_images, n_images - n_used, tuple(sorted(wanted)), complete, incomplete
        )

    def _wanted_cameras(self, cams: Sequence[int] | None) -> set[int]:
        """`cams` as a set (None: every camera of the split); ValueError unless each exists."""
        all_cams = self.cameras()
        if cams is None:
            return set(all_cams)
        wanted = {int(c) for c in cams}
        if not wanted:
            raise ValueError("cams must name at least one camera (or be None for all)")
        missing = sorted(wanted - set(all_cams))
        if missing:
            raise ValueError(f"cams: {missing} not in the dataset (cameras: {all_cams})")
        return wanted

    def _recording_images(
        self, rec: int, scene_ids: Sequence[int]
    ) -> tuple[list[tuple[int, int, int, int]], list[tuple[int, int, int]]]:
        """The images of one recording's scenes: (cam, scene_id, im_id, time_us) of the timed,
        (cam, scene_id, im_id) of the untimed; `DatasetError` when both kinds occur."""
        timed: list[tuple[int, int, int, int]] = []
        untimed: list[tuple[int, int, int]] = []
        for sid in scene_ids:
            cam = split_scene_id(sid)[1]
            for im_id, e in self._scene_cams(sid).items():
                if e.time_us is None:
                    untimed.append((cam, sid, im_id))
                else:
                    timed.append((cam, sid, im_id, e.time_us))
        if timed and untimed:
            cam, sid, im_id = untimed[0]
            raise DatasetError(
                f"{self.scene_dir(sid) / 'scene_camera.json'} image '{im_id}': no 'time_us', "
                f"but other images of recording {rec} have one; cannot group views"
            )
        return timed, untimed

    def load_frameset(self, sample: MultiViewSample, depth: bool = True) -> FrameSet:
        """The views of `sample` in increasing cam_id order; `View.depth` is None when `depth`
        is False or the image has no depth file."""
        views = []
        for cam_id in sorted(sample.images):
            scene_id, im_id = sample.images[cam_id]
            info = self.image_info(scene_id, im_id)
            rgb = self.load_rgb(scene_id, im_id)
            cam = info.camera
            if rgb.shape[:2] != (cam.height, cam.width):
                raise DatasetError(
                    f"{self.rgb_path(scene_id, im_id)}: image is {rgb.shape[1]}x{rgb.shape[0]}, "
                    f"but its camera says {cam.width}x{cam.height}"
                )
            d = self.load_depth(scene_id, im_id) if depth else None
            if d is not None and d.shape != rgb.shape[:2]:
                raise DatasetError(
                    f"{self.depth_path(scene_id, im_id)}: depth shape {d.shape} != rgb shape "
                    f"{rgb.shape[:2]}"
                )
            t = info.time_us if info.time_us is not None else 0
            views.append(View(cam_id, cam, rgb, d, t, (scene_id, im_id)))
        return FrameSet(views)

    # --- models and targets ----------------------------------------------------------------

    def models_dir(self) -> Path:
        """The models folder: `models/`, else `models_eval/` (the published MVPSP tree has
        only the latter); `DatasetError` when neither exists."""
        for name in MODEL_DIRS:
            if (self.root / name).is_dir():
                return self.root / name
        raise DatasetError(
            f"{self.root}: no models folder ({' or '.join(n + '/' for n in MODEL_DIRS)}); "
            f"it has: {_listing(self.root)}"
        )

    def models_info(self) -> dict[int, ModelInfo]:
        """`models_info.json` of `models_dir()` as obj_id -> ModelInfo (mm)."""
        from toolsight.instruments.model_info import ModelInfo

        path = self.models_dir() / "models_info.json"
        out: dict[int, ModelInfo] = {}
        for obj_id, e in sorted(_int_keyed(read_json(path), path).items()):
            if not isinstance(e, dict):
                raise DatasetError(f"{path} object '{obj_id}': expected an object")
            try:
                out[obj_id] = ModelInfo.from_bop_dict(e, f"{path} object '{obj_id}'")
            except DatasetError:
                raise
            except (ValueError, TypeError) as err:
                raise DatasetError(
                    str(err) if str(path) in str(err) else f"{path}: {err}"
                ) from None
        return out

    def model_path(self, obj_id: int) -> Path:
        """`obj_{obj_id:06d}.ply` in `models_dir()`; `DatasetError` when it does not exist."""
        parent = self.models_dir()
        path = parent / f"obj_{int(obj_id):06d}.ply"
        if not path.is_file():
            raise DatasetError(
                f"{path}: model of object {obj_id} not found; {parent}: {_listing(parent)}"
            )
        return path

    def targets_path(self) -> Path | None:
        """The split's targets file: `{split}/test_targets*.json` (the MVPSP reference loader
        writes `test_wetlab/test_targets.json`), else the root's `test_targets_bop19.json`
        (BOP); None when there is none. Several in the split folder: `DatasetError`."""
        found = sorted(self._split_dir.glob("test_targets*.json"))
        if len(found) > 1:
            raise DatasetError(
                f"{self._split_dir}: several targets files ({', '.join(p.name for p in found)}); "
                "name one (toolsight eval --targets FILE)"
            )
        if found:
            return found[0]
        path = self.root / "test_targets_bop19.json"
        return path if path.is_file() else None

    def targets(self, path: str | Path | None = None) -> list[dict[str, int]] | None:
        """Targets entries {scene_id, im_id, obj_id, inst_count} of `path` (default:
        `targets_path()`), or None when there is no targets file."""
        path = Path(path) if path is not None else self.targets_path()
        if path is None:
            return None
        if not path.is_file():
            raise DatasetError(f"{path}: targets file not found")
        data = read_json(path)
        if not isinstance(data, list):
            raise DatasetError(f"{path}: expected a JSON list")
        out = []
        for where, e in _objects(data, f"{path} entry"):
            row = {}
            for key in ("scene_id", "im_id", "obj_id", "inst_count"):
                row[key] = _integer(e, key, where)
            out.append(row)
        return out
