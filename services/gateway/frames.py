"""Validation and decoding of an estimate request's views into a core `FrameSet`.

Images are decoded exactly as the BOP reader does (`cv2.imdecode` colour -> RGB; depth
`uint16 * float32(depth_scale)`), so a frame set posted here equals the one
`BopMultiViewDataset.load_frameset` reads from the same files.
"""

from __future__ import annotations

import io
from collections.abc import Mapping

import cv2
import numpy as np

from services.gateway.schemas import EstimateRequest, ViewInput
from toolsight.data.frameset import FrameSet, View
from toolsight.geometry.camera import Camera
from toolsight.geometry.conventions import T_from_bop


class RequestError(ValueError):
    """Bad estimate input; `field` names it (e.g. `views[2].K`, part `rgb_3`)."""

    def __init__(self, field: str, message: str, status: int = 422) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.status = status


def _matrix(value: object, shape: tuple[int, int], field: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RequestError(field, f"must be a {shape[0]}x{shape[1]} matrix of numbers") from None
    if a.size != shape[0] * shape[1] or a.ndim not in (1, 2) or (a.ndim == 2 and a.shape != shape):
        n = shape[0] * shape[1]
        raise RequestError(
            field,
            f"must be {shape[0]}x{shape[1]} or {n} flat values, got shape {list(a.shape)}",
        )
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise RequestError(field, "must be finite")
    return a


def _check_rotation(R: np.ndarray, field: str) -> None:
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > 1e-5 or float(np.linalg.det(R)) <= 0:
        raise RequestError(
            field, f"is not a rotation (|R R^T - I| = {err:.2g}, det = {np.linalg.det(R):.4g})"
        )


def _extrinsics(v: ViewInput, where: str) -> np.ndarray:
    if v.T_cam_from_world is not None:
        if v.cam_R_w2c is not None or v.cam_t_w2c is not None:
            raise RequestError(where, "give T_cam_from_world or cam_R_w2c/cam_t_w2c, not both")
        T = _matrix(v.T_cam_from_world, (4, 4), f"{where}.T_cam_from_world")
        if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise RequestError(f"{where}.T_cam_from_world", "last row must be [0, 0, 0, 1]")
        _check_rotation(T[:3, :3], f"{where}.T_cam_from_world")
        return T
    if v.cam_R_w2c is None or v.cam_t_w2c is None:
        raise RequestError(where, "needs T_cam_from_world, or cam_R_w2c and cam_t_w2c")
    R = _matrix(v.cam_R_w2c, (3, 3), f"{where}.cam_R_w2c")
    _check_rotation(R, f"{where}.cam_R_w2c")
    t = np.asarray(v.cam_t_w2c, dtype=np.float64)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise RequestError(f"{where}.cam_t_w2c", "must be 3 finite numbers (mm)")
    return T_from_bop(R.reshape(-1), t)


def _intrinsics(v: ViewInput, where: str) -> np.ndarray:
    if v.K is None:
        raise RequestError(f"{where}.K", "needs K (3x3 intrinsics), or a request rig_id")
    K = _matrix(v.K, (3, 3), f"{where}.K")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RequestError(f"{where}.K", f"focal lengths must be > 0, got {K[0, 0]}, {K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise RequestError(f"{where}.K", "must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    return K


_PNG = b"\x89PNG\r\n\x1a\n"
_JPEG = b"\xff\xd8\xff"


def check_image(
    data: bytes, part: str, max_pixels: int | None, formats: tuple[str, ...] = ("PNG", "JPEG")
) -> tuple[int, int]:
    """(width, height) of a PNG/JPEG read from its header, before any decoding, after checking
    it is complete: PNG chunk CRCs up to IEND, a JPEG that decodes without truncation.

    Raises:
        RequestError: 413 beyond `max_pixels`; 422 not PNG/JPEG, corrupt or truncated.
    """
    from PIL import Image

    kind = "PNG" if data.startswith(_PNG) else "JPEG" if data.startswith(_JPEG) else None
    if kind is None or kind not in formats:
        raise RequestError(part, f"not a {' or '.join(formats)} file")
    try:
        with Image.open(io.BytesIO(data), formats=[kind]) as im:
            w, h = im.size
            if max_pixels is not None and w * h > max_pixels:
                raise RequestError(
                    part, f"{w}x{h} = {w * h} pixels, the limit is {max_pixels}", status=413
                )
            if kind == "PNG":
                im.verify()  # every chunk's CRC, through IEND
            else:
                im.load()  # raises on a truncated JPEG (libjpeg would pad it silently)
    except RequestError:
        raise
    except Image.DecompressionBombError as e:  # far beyond any sane limit
        raise RequestError(part, f"too many pixels: {e}", status=413) from None
    except Exception as e:  # noqa: BLE001 - PIL raises many types for corrupt files
        raise RequestError(part, f"corrupt or truncated {kind}: {e}") from None
    return int(w), int(h)


def check_depth_format(data: bytes, part: str) -> None:
    """A depth part must be a single-channel 16-bit PNG (read from its header).

    Raises:
        RequestError: 422 naming the part and the mode it has.
    """
    from PIL import Image

    with Image.open(io.BytesIO(data), formats=["PNG"]) as im:
        mode = im.mode
    if mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise RequestError(part, f"depth must be a single-channel 16-bit PNG, got mode {mode}")


def decode_rgb(data: bytes, part: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB from PNG/JPEG bytes (as `BopMultiViewDataset.load_rgb`)."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise RequestError(part, "cannot decode the image (PNG or JPEG expected)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_depth(data: bytes, depth_scale: float, part: str) -> np.ndarray:
    """(H, W) float32 mm from a 16-bit PNG (as `BopMultiViewDataset.load_depth`)."""
    raw = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if raw is None:
        raise RequestError(part, "cannot decode the depth image (16-bit PNG expected)")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise RequestError(
            part, f"depth must be single-channel uint16, got {raw.dtype} with shape {raw.shape}"
        )
    return raw.astype(np.float32) * np.float32(depth_scale)


def frameset_from_request(
    req: EstimateRequest, files: Mapping[str, bytes], max_pixels: int | None = None
) -> FrameSet:
    """Validate `req` against the uploaded parts and build the frame set (views by cam_id,
    restricted to `options.views`). Images larger than `max_pixels` are refused (413) from
    their header, before decoding.

    Raises:
        RequestError: the message names the field or part (count mismatch, missing or unused
            part, bad K, non-rotation R, undecodable, corrupt or oversized image, size
            different from the declared width/height or from the RGB, duplicate cam_id).
    """
    wanted = _wanted_views(req)
    used: set[str] = set()
    views = []
    for i, v in sorted(enumerate(req.views), key=lambda p: p[1].cam_id):
        where = f"views[{i}]"
        rgb_part, depth_part = _view_parts(v, where, files, len(req.views))
        used.update(p for p in (rgb_part, depth_part) if p is not None)
        K = _intrinsics(v, where)
        T = _extrinsics(v, where)
        dist = np.asarray(v.dist if v.dist is not None else [], dtype=np.float64)
        if dist.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise RequestError(f"{where}.dist", f"needs 4, 5, 8, 12 or 14 numbers, got {dist.size}")
        _check_image_sizes(v, where, files, rgb_part, depth_part, max_pixels)
        if wanted is not None and v.cam_id not in wanted:
            continue
        rgb = decode_rgb(files[rgb_part], rgb_part)
        depth = None
        if depth_part is not None and req.options.use_depth:
            depth = decode_depth(files[depth_part], v.depth_scale, depth_part)
            if depth.shape != rgb.shape[:2]:
                raise RequestError(
                    depth_part, f"depth is {depth.shape[::-1]} but rgb is {rgb.shape[1::-1]}"
                )
        cam = Camera(K, rgb.shape[1], rgb.shape[0], T, dist)
        views.append(View(v.cam_id, cam, rgb, depth, int(v.timestamp_us)))
    extra = sorted(set(files) - used)
    if extra:
        raise RequestError(
            "files",
            f"{len(files)} image parts for {len(req.views)} views: parts {extra} are not "
            f"referenced by any view (expected {sorted(used)})",
        )
    return FrameSet(views)


def _wanted_views(req: EstimateRequest) -> list[int] | None:
    """`options.views` checked against the views' cam_ids (unique, known, not empty)."""
    ids = [v.cam_id for v in req.views]
    if len(set(ids)) != len(ids):
        raise RequestError("views", f"cam_id values must be unique, got {ids}")
    wanted = req.options.views
    if wanted is not None:
        unknown = sorted(set(wanted) - set(ids))
        if unknown:
            raise RequestError("options.views", f"cam_ids {unknown} are not among views {ids}")
        if not wanted:
            raise RequestError("options.views", "must not be empty")
    return wanted


def _view_parts(
    v: ViewInput, where: str, files: Mapping[str, bytes], n_views: int
) -> tuple[str, str | None]:
    """(the view's RGB part, its depth part or None), both sent."""
    rgb_part = v.rgb or f"rgb_{v.cam_id}"
    if rgb_part not in files:
        raise RequestError(
            f"{where}.rgb",
            f"no file part named {rgb_part!r} was sent ({len(files)} image parts for "
            f"{n_views} views)",
        )
    depth_part = v.depth or (f"depth_{v.cam_id}" if f"depth_{v.cam_id}" in files else None)
    if depth_part is not None and depth_part not in files:
        raise RequestError(f"{where}.depth", f"no file part named {depth_part!r} was sent")
    return rgb_part, depth_part


def _check_image_sizes(
    v: ViewInput,
    where: str,
    files: Mapping[str, bytes],
    rgb_part: str,
    depth_part: str | None,
    max_pixels: int | None,
) -> None:
    """The images' sizes from their headers: the declared width/height, depth = RGB, within
    `max_pixels`; the depth's format (also when use_depth is off)."""
    w, h = check_image(files[rgb_part], rgb_part, max_pixels)
    for name, declared, got in (("width", v.width, w), ("height", v.height, h)):
        if declared is not None and declared != got:
            raise RequestError(
                f"{where}.{name}", f"declared {declared} px but {rgb_part} is {w}x{h}"
            )
    if depth_part is not None:
        dw, dh = check_image(files[depth_part], depth_part, max_pixels, formats=("PNG",))
        if (dw, dh) != (w, h):
            raise RequestError(depth_part, f"depth is {dw}x{dh} but {rgb_part} is {w}x{h}")
        check_depth_format(files[depth_part], depth_part)  # also when use_depth is off
