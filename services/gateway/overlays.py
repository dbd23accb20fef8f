"""Per-camera overlay PNGs of finished estimate jobs, and template previews of instruments.

Overlays are rendered by the gateway, lazily: the first request for any view of a done job
renders every view of it (`toolsight.viz.sample_overlays`, the same drawing as
`toolsight predict --viz`) from

- the stored job record (request: frame set key, instruments, options; result: per instance
  status, score, `T_world_from_obj`, per-view `mask_rle` and the coarse pose in
  `diagnostics.T_world_from_obj_coarse`),
- the frame set, which is only in Redis for `TOOLSIGHT_FRAME_TTL_S` seconds after submission,
- the instruments' meshes from the model store,

and caches the PNGs in Redis under `ns:overlay:<job_id>:<variant>` (a hash cam_id -> PNG bytes)
for the job's TTL (`TOOLSIGHT_JOB_TTL_S`). Only jobs somebody looks at cost rendering time or
memory, the estimate path stays as fast as before, and a job first asked for after its frames
expired answers 404 saying so (`OverlayUnavailableError`).

Rendering runs on the gateway's compute thread (its GL context lives there; `ServiceContext.run`).
"""

from __future__ import annotations

import io
import logging
import time
from collections import OrderedDict
from typing import Any

import numpy as np
import redis

from services.common.frames import FramesExpiredError, FrameStore
from services.common.model_store import ModelStore, UnknownInstrumentError
from toolsight.render import Renderer, create_renderer

log = logging.getLogger("services.gateway")


class OverlayUnavailableError(LookupError):
    """No overlay can be made (unknown view, frames expired, job not done); `status` is the
    HTTP status to answer with and `field` the request field it concerns."""

    def __init__(self, message: str, status: int = 404, field: str = "job_id") -> None:
        super().__init__(message)
        self.status = status
        self.field = field


def overlay_key(namespace: str, job_id: str, coarse: bool) -> str:
    return f"{namespace}:overlay:{job_id}:{'coarse' if coarse else 'final'}"


def _matrix(value: Any) -> np.ndarray | None:
    if value is None:
        return None
    m = value.get("matrix") if isinstance(value, dict) else value
    if m is None:
        return None
    a = np.asarray(m, dtype=np.float64)
    return a if a.shape == (4, 4) and np.all(np.isfinite(a)) else None


def result_to_core(
    result: dict[str, Any], frame_shape: dict[int, tuple[int, int]]
) -> tuple[list[Any], list[Any]]:
    """(poses, instances) — `PoseResult` and `Instance3D` lists, poses[i] of instances[i] — of an
    `EstimateResult` (as JSON), for `toolsight.viz.sample_overlays`.

    Args:
        result: the job's `EstimateResult` as stored (JSON types).
        frame_shape: cam_id -> (H, W) of the frame set's views (a mask of another size is an
            inconsistent record and raises ValueError).
    """
    from toolsight.detection.types import Instance3D, Masklet
    from toolsight.eval.coco_results import decode_rle
    from toolsight.pose.types import PoseResult, PoseStatus

    poses, instances = [], []
    for inst in result["instances"]:
        obj_id = int(inst["obj_id"])
        score = float(inst["detection_score"])
        masklets: dict[int, Masklet] = {}
        for v in inst["views"]:
            cam = int(v["cam_id"])
            if v.get("mask_rle") is None or cam not in frame_shape:
                continue
            mask = np.asarray(decode_rle(v["mask_rle"]), dtype=bool)
            if mask.shape != frame_shape[cam]:
                raise ValueError(
                    f"instance {inst['instance_id']} view {cam}: mask is {mask.shape}, the "
                    f"frame is {frame_shape[cam]}"
                )
            if not mask.any():
                continue
            m = Masklet.from_mask(cam, mask)
            m.class_scores = {obj_id: score}
            masklets[cam] = m
        diag = inst.get("diagnostics") or {}
        instances.append(
            Instance3D(
                obj_id=obj_id,
                center_world=np.asarray(diag.get("center_world_mm", [0.0, 0.0, 0.0]), float),
                score=score,
                masklets=masklets,
            )
        )
        T = _matrix(inst.get("T_world_from_obj"))
        nan = float("nan")
        poses.append(
            PoseResult(
                obj_id=obj_id,
                T_world_from_obj=T if T is not None else np.full((4, 4), np.nan),
                T_cam_from_obj={},
                coarse_score=nan,
                final_score=float(inst["score"]) if inst.get("score") is not None else nan,
                score_margin=nan,
                contour_residual_px={},
                n_views=int(diag.get("n_views", len(masklets))),
                status=PoseStatus(inst["status"]),
                message=str(inst.get("message", "")),
                T_world_from_obj_coarse=_matrix(diag.get("T_world_from_obj_coarse")),
            )
        )
    return poses, instances


class OverlayRenderer:
    """Renders and caches job overlays; call `png` only from one thread (the compute thread)."""

    def __init__(
        self,
        r: redis.Redis,
        namespace: str,
        frames: FrameStore,
        store: ModelStore,
        job_ttl_s: int,
        frame_ttl_s: int,
    ) -> None:
        self.r = r
        self.ns = namespace
        self.frames = frames
        self.store = store
        self.job_ttl_s = int(job_ttl_s)
        self.frame_ttl_s = int(frame_ttl_s)
        self._renderer: Renderer | None = None
        self._meshes: OrderedDict[str, Any] = OrderedDict()  # mesh key -> ModelInfo

    def _render_ctx(self) -> Renderer:
        if self._renderer is None:
            self._renderer = create_renderer("egl")
        return self._renderer

    def _mesh(self, instrument_id: str) -> tuple[str, Any] | None:
        """(mesh key, ModelInfo) of an instrument, uploaded once; None when it is gone."""
        try:
            meta = self.store.get(instrument_id)
            key = f"{instrument_id}@{meta['created_at']}"
            if key in self._meshes:
                self._meshes.move_to_end(key)
                return key, self._meshes[key]
            ins = self.store.instrument(meta)
        except (UnknownInstrumentError, OSError, ValueError) as e:
            log.warning("overlay without the model of %s: %s", instrument_id, e)
            return None
        renderer = self._render_ctx()
        renderer.add_mesh(key, ins.mesh)
        self._meshes[key] = ins.info
        while len(self._meshes) > 32:
            old, _ = self._meshes.popitem(last=False)
            renderer.remove_mesh(old)
        return key, ins.info

    def cached(self, job_id: str, cam_id: int, coarse: bool) -> bytes | None:
        got = self.r.hget(overlay_key(self.ns, job_id, coarse), str(cam_id))
        return bytes(got) if got is not None else None  # type: ignore[arg-type]

    def png(self, rec: dict[str, Any], cam_id: int, coarse: bool = False) -> bytes:
        """The overlay PNG of view `cam_id` of the job record `rec` (rendering every view of
        the job on first use).

        Raises:
            OverlayUnavailableError: the job is not done, has no such view, or its frames
                expired before its overlays were first rendered.
        """
        job_id = str(rec["job_id"])
        status = rec.get("status")
        if status in ("queued", "running"):
            raise OverlayUnavailableError(
                f"job {job_id} is {status}; its overlays exist once it is done", status=409
            )
        if status != "done" or not rec.get("result"):
            raise OverlayUnavailableError(
                f"job {job_id} {status or 'has no result'}"
                + (f" ({rec.get('error')})" if rec.get("error") else "")
                + ": no poses, no overlay"
            )
        req = rec["request"]
        cam_ids = [int(c) for c in req["cam_ids"]]
        if cam_id not in cam_ids:
            raise OverlayUnavailableError(
                f"job {job_id} has no view with cam_id {cam_id}; its views: {cam_ids}",
                field="cam_id",
            )
        hit = self.cached(job_id, cam_id, coarse)
        if hit is not None:
            return hit
        t0 = time.perf_counter()
        pngs = self._render(job_id, req, rec["result"], coarse)
        key = overlay_key(self.ns, job_id, coarse)
        pipe = self.r.pipeline(transaction=True)
        pipe.hset(key, mapping={str(c): v for c, v in pngs.items()})
        pipe.expire(key, self.job_ttl_s)
        pipe.execute()
        log.info(
            "overlays rendered",
            extra={
                "fields": {
                    "job_id": job_id,
                    "views": len(pngs),
                    "seconds": round(time.perf_counter() - t0, 3),
                }
            },
        )
        return pngs[cam_id]

    def _render(
        self, job_id: str, req: dict[str, Any], result: dict[str, Any], coarse: bool
    ) -> dict[int, bytes]:
        from toolsight.pose.pipeline import PipelineConfig
        from toolsight.viz import encode_png, sample_overlays

        try:
            frameset = self.frames.get(str(req["frameset_key"]))
        except FramesExpiredError:
            raise OverlayUnavailableError(
                f"the overlays of job {job_id} expired: its frames were kept for "
                f"{self.frame_ttl_s} s after submission (TOOLSIGHT_FRAME_TTL_S) and overlays are "
                "rendered on the first request while the frames are stored"
            ) from None
        mesh_keys: dict[int, str] = {}
        infos: dict[int, Any] = {}
        names: dict[int, str] = {}
        ids = zip(req["instrument_ids"], req["obj_ids"], req["names"], strict=True)
        for iid, obj_id, name in ids:
            names[int(obj_id)] = str(name)
            got = self._mesh(str(iid))
            if got is not None:
                mesh_keys[int(obj_id)], infos[int(obj_id)] = got
        shapes = {v.cam_id: (v.camera.height, v.camera.width) for v in frameset.views}
        poses, instances = result_to_core(result, shapes)
        config = PipelineConfig()
        refined = bool(req.get("options", {}).get("refine", True))
        images = sample_overlays(
            frameset,
            self._render_ctx(),
            poses,
            instances,
            mesh_keys,
            model_infos=infos if refined else None,  # no contour points without refinement
            names=names,
            contour_config=config.contour,
            coarse=coarse,
            min_mask_px=config.min_mask_px,
        )
        return {c: encode_png(img) for c, img in images.items()}


def template_preview_png(
    store: ModelStore, meta: dict[str, Any], n: int = 8, cell_px: int = 96
) -> bytes:
    """A strip of `n` of the instrument's rendered templates (RGB crops, evenly spaced over the
    view sphere, each zoomed to its silhouette in a `cell_px` square, 2 rows), read from the
    model store's template cache.

    Raises:
        OverlayUnavailableError: the instrument is not ready or its templates are not cached.
    """
    from toolsight.detection.templates import TemplateCache
    from toolsight.viz import encode_png, tile_images

    iid = meta["id"]
    if meta.get("status") != "ready" or not (meta.get("templates") or {}).get("cache_key"):
        raise OverlayUnavailableError(
            f"instrument {iid} is {meta.get('status')}: its templates are not rendered yet",
            status=409,
            field="instrument_id",
        )
    npz, _ = TemplateCache(store.templates_dir).paths(str(meta["templates"]["cache_key"]))
    try:
        data = npz.read_bytes()
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            rgb = np.asarray(z["rgb"])
            mask = np.asarray(z["mask"])
    except (OSError, KeyError, ValueError) as e:
        raise OverlayUnavailableError(
            f"instrument {iid}: template cache entry {npz.name} unreadable ({e})",
            field="instrument_id",
        ) from None
    if rgb.ndim != 4 or len(rgb) == 0:
        raise OverlayUnavailableError(f"instrument {iid}: no templates", field="instrument_id")
    picks = np.unique(np.linspace(0, len(rgb) - 1, min(n, len(rgb))).round().astype(int))
    crops = []
    for i in picks:
        c = rgb[i].astype(np.uint8).copy()
        m = mask[i].astype(bool)
        c[~m] = (40, 44, 52)  # dark background like the viewer's
        crops.append(_zoom(c, m, cell_px))
    return encode_png(tile_images(crops, cols=(len(crops) + 1) // 2))


def _zoom(rgb: np.ndarray, mask: np.ndarray, cell_px: int) -> np.ndarray:
    """The square around the mask (5 % margin) of an (S, S, 3) crop, resized to `cell_px`."""
    import cv2

    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return np.asarray(cv2.resize(rgb, (cell_px, cell_px), interpolation=cv2.INTER_AREA))
    cx, cy = (xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0
    half = max(xs.max() - xs.min(), ys.max() - ys.min(), 8) * 0.55
    S = rgb.shape[0]
    x0, y0 = int(max(cx - half, 0)), int(max(cy - half, 0))
    x1, y1 = int(min(cx + half + 1, S)), int(min(cy + half + 1, S))
    c = rgb[y0:y1, x0:x1]
    side = max(c.shape[:2])
    sq = np.full((side, side, 3), (40, 44, 52), np.uint8)
    oy, ox = (side - c.shape[0]) // 2, (side - c.shape[1]) // 2
    sq[oy : oy + c.shape[0], ox : ox + c.shape[1]] = c
    interp = cv2.INTER_AREA if side > cell_px else cv2.INTER_LINEAR
    return np.asarray(cv2.resize(sq, (cell_px, cell_px), interpolation=interp))
