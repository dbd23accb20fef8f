"""The `/v1/estimate` request of numpy images and calibrated cameras (multipart parts).

Images are sent as PNG (lossless: the gateway decodes exactly the arrays given). RGB is
`(H, W, 3) uint8` in RGB order (or `(H, W) uint8` grey); depth `(H, W) uint16` with the camera's
`depth_scale` (mm per unit) or `(H, W)` float in mm (NaN / <= 0 = missing), sent as 16-bit PNG.
The PNG writer is the format's minimum (zlib from the standard library; PNG spec sections 5,
11.2.2, 12.7) so the client needs no imaging library.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: one multipart file part: (field name, (file name, bytes, content type))
FilePart = tuple[str, tuple[str | None, bytes, str]]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: float depth (mm) is sent at 0.1 mm per unit when it fits in 16 bits (6553.5 mm), else 1 mm
_FINE_DEPTH_SCALE = 0.1


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


def png_bytes(image: np.ndarray, compress_level: int = 1) -> bytes:
    """PNG file of `(H, W, 3) uint8` (RGB), `(H, W) uint8` (grey) or `(H, W) uint16` (grey)."""
    a = np.asarray(image)
    if a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3:
        bit_depth, colour_type = 8, 2
    elif a.dtype == np.uint8 and a.ndim == 2:
        bit_depth, colour_type = 8, 0
    elif a.dtype == np.uint16 and a.ndim == 2:
        bit_depth, colour_type = 16, 0
        a = a.astype(">u2")  # PNG samples are big-endian
    else:
        raise ValueError(
            f"png_bytes needs (H, W, 3) uint8, (H, W) uint8 or (H, W) uint16, got "
            f"{a.shape} {a.dtype}"
        )
    h, w = a.shape[:2]
    if h < 1 or w < 1:
        raise ValueError(f"png_bytes needs a non-empty image, got {a.shape}")
    rows = np.ascontiguousarray(a).reshape(h, -1).view(np.uint8)
    raw = np.zeros((h, rows.shape[1] + 1), dtype=np.uint8)  # filter byte 0 (None) per row
    raw[:, 1:] = rows
    header = struct.pack(">IIBBBBB", w, h, bit_depth, colour_type, 0, 0, 0)
    return (
        _PNG_SIGNATURE
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(raw.tobytes(), compress_level))
        + _chunk(b"IEND", b"")
    )


@dataclass(frozen=True)
class Camera:
    """A calibrated camera: `K` (3, 3) px, `T_cam_from_world` (4, 4) mm (OpenCV camera axes:
    x right, y down, z forward), OpenCV distortion `dist` (4/5/8/12/14 values) or None,
    `depth_scale` mm per unit of a uint16 depth image, optional image size (checked)."""

    K: np.ndarray
    T_cam_from_world: np.ndarray
    dist: np.ndarray | None = None
    depth_scale: float = 1.0
    width: int | None = None
    height: int | None = None

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any], where: str) -> Camera:
        """A camera of the rig file / `cameras=` form: `K`, `T_cam_from_world`, optional
        `dist`, `depth_scale`, `width`, `height`."""
        for key in ("K", "T_cam_from_world"):
            if key not in m:
                raise ValueError(f"{where}: needs {key!r}")
        dist = m.get("dist")
        return cls(
            K=np.asarray(m["K"], dtype=np.float64),
            T_cam_from_world=np.asarray(m["T_cam_from_world"], dtype=np.float64),
            dist=None if dist is None or len(dist) == 0 else np.asarray(dist, dtype=np.float64),
            depth_scale=float(m.get("depth_scale", 1.0)),
            width=None if m.get("width") is None else int(m["width"]),
            height=None if m.get("height") is None else int(m["height"]),
        )


def rig_cameras(rig: str | Path | Mapping[str, Any]) -> dict[int, Camera]:
    """cam_id -> Camera of a rig file (`toolsight rig import ... --out rig.json`:
    `{"cameras": [{"cam_id", "K", "dist", "width", "height", "T_cam_from_world"}]}`) or of
    that document already loaded."""
    where = str(rig) if isinstance(rig, (str, Path)) else "rig"
    doc = json.loads(Path(rig).read_text()) if isinstance(rig, (str, Path)) else rig
    cams = doc.get("cameras") if isinstance(doc, Mapping) else None
    if not isinstance(cams, list) or not cams:
        raise ValueError(f"{where}: needs a non-empty 'cameras' list")
    out: dict[int, Camera] = {}
    for i, c in enumerate(cams):
        if not isinstance(c, Mapping) or "cam_id" not in c:
            raise ValueError(f"{where}: cameras[{i}] needs a 'cam_id'")
        out[int(c["cam_id"])] = Camera.from_mapping(c, f"{where}: cameras[{i}]")
    return out


def _camera(cam: Camera | Mapping[str, Any], where: str) -> Camera:
    return cam if isinstance(cam, Camera) else Camera.from_mapping(cam, where)


def _finite(a: np.ndarray, shape: tuple[int, ...], where: str) -> list[Any]:
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{where} must be finite with shape {shape}, got {a.shape}")
    out: list[Any] = a.tolist()
    return out


def _depth_part(depth: np.ndarray, cam: Camera, where: str) -> tuple[bytes, float]:
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"{where} must be (H, W) (uint16 units or float mm), got {d.shape}")
    if d.dtype == np.uint16:
        return png_bytes(d), cam.depth_scale
    if not np.issubdtype(d.dtype, np.floating):
        raise ValueError(
            f"{where} must be uint16 (units of depth_scale) or float mm, got {d.dtype}"
        )
    mm = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float64)
    scale = _FINE_DEPTH_SCALE if mm.max(initial=0.0) <= 65535 * _FINE_DEPTH_SCALE else 1.0
    if mm.max(initial=0.0) / scale > 65535:
        raise ValueError(f"{where}: depth beyond 65535 mm cannot be sent")
    return png_bytes(np.rint(mm / scale).astype(np.uint16)), scale


def estimate_parts(
    images: Mapping[int, np.ndarray],
    cameras: Mapping[int, Camera | Mapping[str, Any]],
    depths: Mapping[int, np.ndarray] | None = None,
    timestamps_us: Mapping[int, int] | None = None,
) -> tuple[list[dict[str, Any]], list[FilePart]]:
    """(the request's `views`, the image parts) of one frame set; cam ids are the keys of
    `images`, each needs its camera (extra cameras are ignored)."""
    if not images:
        raise ValueError("images: needs at least one camera's image")
    views: list[dict[str, Any]] = []
    parts: list[FilePart] = []
    extra_depth = sorted(set(depths or {}) - set(images))
    if extra_depth:
        raise ValueError(f"depths: cams {extra_depth} have no image in `images`")
    for cam_id in sorted(images):
        if int(cam_id) < 0:
            raise ValueError(f"images: cam ids must be >= 0, got {cam_id}")
        if cam_id not in cameras:
            raise ValueError(
                f"cameras: no camera for cam {cam_id} (images has cams {sorted(images)}, "
                f"cameras {sorted(cameras)})"
            )
        cam = _camera(cameras[cam_id], f"cameras[{cam_id}]")
        img = np.asarray(images[cam_id])
        if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
            raise ValueError(
                f"images[{cam_id}] must be (H, W, 3) uint8 RGB (or (H, W) uint8 grey), got "
                f"{img.shape} {img.dtype}"
            )
        h, w = img.shape[:2]
        if (cam.width, cam.height) != (None, None) and (cam.width, cam.height) != (w, h):
            raise ValueError(
                f"images[{cam_id}] is {w}x{h} px, its camera says {cam.width}x{cam.height}"
            )
        view: dict[str, Any] = {
            "cam_id": int(cam_id),
            "K": _finite(np.asarray(cam.K, dtype=np.float64), (3, 3), f"cameras[{cam_id}].K"),
            "T_cam_from_world": _finite(
                np.asarray(cam.T_cam_from_world, dtype=np.float64),
                (4, 4),
                f"cameras[{cam_id}].T_cam_from_world",
            ),
            "width": w,
            "height": h,
            "timestamp_us": int((timestamps_us or {}).get(cam_id, 0)),
        }
        if cam.dist is not None and np.asarray(cam.dist).size:
            view["dist"] = [float(v) for v in np.asarray(cam.dist, dtype=np.float64).ravel()]
        parts.append((f"rgb_{cam_id}", (f"rgb_{cam_id}.png", png_bytes(img), "image/png")))
        if depths is not None and cam_id in depths:
            depth = np.asarray(depths[cam_id])
            if depth.shape[:2] != (h, w):
                raise ValueError(
                    f"depths[{cam_id}] is {depth.shape[:2]}, its image is {(h, w)} (H, W)"
                )
            data, scale = _depth_part(depth, cam, f"depths[{cam_id}]")
            parts.append((f"depth_{cam_id}", (f"depth_{cam_id}.png", data, "image/png")))
            view["depth_scale"] = scale
        views.append(view)
    return views, parts


def multipart_body(request: Mapping[str, Any], parts: list[FilePart]) -> list[FilePart]:
    """The multipart form of an `EstimateRequest` JSON and its image parts."""
    body = json.dumps(dict(request)).encode()
    return [("request", (None, body, "application/json")), *parts]
