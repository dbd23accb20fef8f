"""Versioned JSON payloads between services, and their conversion to/from core dataclasses.

Never pickle (docs/architecture.md code rule 11). Arrays travel as base64 of their raw
little-endian bytes + dtype + shape, so float64 round-trips bit-exactly (and NaN survives);
masks as COCO RLE (exact for booleans). Scalars that may be NaN are serialised as the strings
"NaN"/"Infinity".
"""

from __future__ import annotations

import base64
from collections.abc import Callable
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from toolsight.detection.types import Instance3D, Masklet
from toolsight.eval.coco_results import decode_rle, encode_rle
from toolsight.pose.types import CoarseEstimate, PoseResult, PoseStatus

#: Version of every internal payload; a stage refuses other versions (400).
PAYLOAD_VERSION = 1

_DTYPES = {
    "bool": np.dtype(bool),
    "uint8": np.dtype("<u1"),
    "uint16": np.dtype("<u2"),
    "int32": np.dtype("<i4"),
    "int64": np.dtype("<i8"),
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
}


class Payload(BaseModel):
    """Base of every payload model: NaN/inf floats as strings, unknown fields refused."""

    model_config = ConfigDict(ser_json_inf_nan="strings", extra="forbid")


class ArrayPayload(Payload):
    """An ndarray: `data` = base64 of the C-order little-endian bytes."""

    dtype: str = Field(description="one of bool, uint8, uint16, int32, int64, float32, float64")
    shape: list[int]
    data: str = Field(description="base64 of the raw bytes (C order, little endian)")


def dtype_name(arr: np.ndarray) -> str:
    for name, dt in _DTYPES.items():
        if arr.dtype == dt or (arr.dtype.kind == dt.kind and arr.dtype.itemsize == dt.itemsize):
            return name
    raise ValueError(f"unsupported array dtype {arr.dtype}")


def encode_array(arr: np.ndarray) -> ArrayPayload:
    a = np.asarray(arr)
    name = dtype_name(a)
    raw = np.ascontiguousarray(a, dtype=_DTYPES[name]).tobytes()
    return ArrayPayload(dtype=name, shape=list(a.shape), data=base64.b64encode(raw).decode())


def decode_array(p: ArrayPayload, where: str = "array") -> np.ndarray:
    if p.dtype not in _DTYPES:
        raise ValueError(f"{where}: unsupported dtype {p.dtype!r}")
    dt = _DTYPES[p.dtype]
    try:
        raw = base64.b64decode(p.data, validate=True)
    except ValueError:
        raise ValueError(f"{where}: data is not valid base64") from None
    n = int(np.prod(p.shape)) if p.shape else 1
    if any(s < 0 for s in p.shape) or len(raw) != n * dt.itemsize:
        raise ValueError(f"{where}: {len(raw)} bytes do not fit shape {p.shape} of {p.dtype}")
    return np.frombuffer(raw, dtype=dt).reshape(p.shape).astype(dt.newbyteorder("="))


def raw_bytes(arr: np.ndarray) -> tuple[bytes, dict[str, Any]]:
    """(raw bytes, {"dtype", "shape"}) for the blob store."""
    a = np.asarray(arr)
    name = dtype_name(a)
    return np.ascontiguousarray(a, dtype=_DTYPES[name]).tobytes(), {
        "dtype": name,
        "shape": list(a.shape),
    }


def from_raw_bytes(raw: bytes, meta: dict[str, Any], where: str) -> np.ndarray:
    name = str(meta["dtype"])
    if name not in _DTYPES:
        raise ValueError(f"{where}: unsupported dtype {name!r}")
    dt = _DTYPES[name]
    shape = [int(s) for s in meta["shape"]]
    if len(raw) != int(np.prod(shape)) * dt.itemsize:
        raise ValueError(f"{where}: {len(raw)} bytes do not fit shape {shape} of {name}")
    return np.frombuffer(raw, dtype=dt).reshape(shape).astype(dt.newbyteorder("="))


class RLEPayload(Payload):
    """COCO RLE of an (H, W) bool mask (column-major runs, compressed string)."""

    size: list[int] = Field(description="[H, W]")
    counts: str


def encode_mask(mask: np.ndarray) -> RLEPayload:
    r = encode_rle(mask)
    return RLEPayload(size=[int(s) for s in r["size"]], counts=str(r["counts"]))


def decode_mask(p: RLEPayload) -> np.ndarray:
    return decode_rle({"size": p.size, "counts": p.counts})


class MaskletPayload(Payload):
    """A scored masklet (`toolsight.detection.types.Masklet`)."""

    cam_id: int
    bbox_xywh: list[int] = Field(min_length=4, max_length=4)
    score: float
    class_scores: list[tuple[int, float]] = Field(
        default_factory=list, description="(obj_id, CNOS score) pairs in the masklet's order"
    )
    class_evidence: list[tuple[int, float]] | None = Field(
        default=None, description="(obj_id, class evidence) pairs; null: none (oracle scores)"
    )
    mask: RLEPayload


def masklet_to_payload(m: Masklet) -> MaskletPayload:
    return MaskletPayload(
        cam_id=int(m.cam_id),
        bbox_xywh=[int(v) for v in m.bbox_xywh],
        score=float(m.score),
        class_scores=[(int(k), float(v)) for k, v in m.class_scores.items()],
        class_evidence=None
        if m.class_evidence is None
        else [(int(k), float(v)) for k, v in m.class_evidence.items()],
        mask=encode_mask(m.mask),
    )


def masklet_from_payload(p: MaskletPayload) -> Masklet:
    x, y, w, h = p.bbox_xywh
    return Masklet(
        int(p.cam_id),
        decode_mask(p.mask),
        (int(x), int(y), int(w), int(h)),
        float(p.score),
        {int(k): float(v) for k, v in p.class_scores},
        None if p.class_evidence is None else {int(k): float(v) for k, v in p.class_evidence},
    )


class InstancePayload(Payload):
    """A 3D instance (`Instance3D`): centre (3,) float64 mm + one masklet per supporting view."""

    obj_id: int
    center_world: ArrayPayload
    score: float
    masklets: list[MaskletPayload]
    miss_distances: list[float] = Field(default_factory=list)
    masklet_scores: list[tuple[int, float]] = Field(default_factory=list)


def instance_to_payload(inst: Instance3D) -> InstancePayload:
    return InstancePayload(
        obj_id=int(inst.obj_id),
        center_world=encode_array(np.asarray(inst.center_world, dtype=np.float64)),
        score=float(inst.score),
        masklets=[masklet_to_payload(m) for m in inst.masklets.values()],
        miss_distances=[float(d) for d in inst.miss_distances],
        masklet_scores=[(int(k), float(v)) for k, v in inst.masklet_scores.items()],
    )


def instance_from_payload(
    p: InstancePayload, masklet: Callable[[MaskletPayload], Masklet] | None = None
) -> Instance3D:
    """The instance of `p`; `masklet` turns each masklet payload into a `Masklet`
    (default `masklet_from_payload`; the worker passes one that decodes the mask lazily)."""
    to_masklet = masklet_from_payload if masklet is None else masklet
    masklets = [to_masklet(m) for m in p.masklets]
    return Instance3D(
        int(p.obj_id),
        decode_array(p.center_world, "center_world"),
        float(p.score),
        {m.cam_id: m for m in masklets},
        [float(d) for d in p.miss_distances],
        {int(k): float(v) for k, v in p.masklet_scores},
    )


class CoarsePayload(Payload):
    """`toolsight.pose.types.CoarseEstimate` (the coarse -> refinement hand-over)."""

    obj_id: int
    T_world_from_obj: ArrayPayload
    score: float
    runner_up_margin: float
    candidates_T_world_from_obj: ArrayPayload
    candidate_scores: ArrayPayload
    cam_ids: ArrayPayload
    n_views: int
    seconds: float = 0.0
    message: str = ""


def coarse_to_payload(c: CoarseEstimate) -> CoarsePayload:
    return CoarsePayload(
        obj_id=c.obj_id,
        T_world_from_obj=encode_array(c.T_world_from_obj),
        score=c.score,
        runner_up_margin=c.runner_up_margin,
        candidates_T_world_from_obj=encode_array(c.candidates_T_world_from_obj),
        candidate_scores=encode_array(c.candidate_scores),
        cam_ids=encode_array(c.cam_ids),
        n_views=c.n_views,
        seconds=c.seconds,
        message=c.message,
    )


def coarse_from_payload(p: CoarsePayload) -> CoarseEstimate:
    return CoarseEstimate(
        obj_id=p.obj_id,
        T_world_from_obj=decode_array(p.T_world_from_obj, "T_world_from_obj"),
        score=p.score,
        runner_up_margin=p.runner_up_margin,
        candidates_T_world_from_obj=decode_array(
            p.candidates_T_world_from_obj, "candidates_T_world_from_obj"
        ),
        candidate_scores=decode_array(p.candidate_scores, "candidate_scores"),
        cam_ids=decode_array(p.cam_ids, "cam_ids"),
        n_views=p.n_views,
        seconds=p.seconds,
        message=p.message,
    )


class CamPose(Payload):
    cam_id: int
    T: ArrayPayload


class PosePayload(Payload):
    """`toolsight.pose.types.PoseResult`."""

    obj_id: int
    T_world_from_obj: ArrayPayload
    T_cam_from_obj: list[CamPose]
    coarse_score: float
    final_score: float
    score_margin: float
    contour_residual_px: list[tuple[int, float]]
    n_views: int
    status: str
    message: str = ""
    timings_s: dict[str, float] = Field(default_factory=dict)
    # default_factory: a NaN default would put a bare NaN into the OpenAPI document
    confidence: float = Field(
        default_factory=lambda: float("nan"),
        description="verified confidence in [0, 1] (`toolsight.pose.acceptance`); NaN: not "
        "verified",
    )
    verification: dict[str, float] = Field(
        default_factory=dict, description="the verification figures behind `confidence`"
    )
    expected_error_mm: float = Field(
        default_factory=lambda: float("nan"),
        description="expected position error from the contour residuals, mm "
        "(`toolsight.pose.residual_error`); NaN: not refined",
    )


def pose_to_payload(p: PoseResult) -> PosePayload:
    return PosePayload(
        obj_id=int(p.obj_id),
        T_world_from_obj=encode_array(np.asarray(p.T_world_from_obj, dtype=np.float64)),
        T_cam_from_obj=[
            CamPose(cam_id=int(k), T=encode_array(np.asarray(v, dtype=np.float64)))
            for k, v in p.T_cam_from_obj.items()
        ],
        coarse_score=float(p.coarse_score),
        final_score=float(p.final_score),
        score_margin=float(p.score_margin),
        contour_residual_px=[(int(k), float(v)) for k, v in p.contour_residual_px.items()],
        n_views=int(p.n_views),
        status=PoseStatus(p.status).value,
        message=p.message,
        timings_s={k: float(v) for k, v in p.timings_s.items()},
        confidence=float(p.confidence),
        verification={k: float(v) for k, v in p.verification.items()},
        expected_error_mm=float(p.expected_error_mm),
    )


def pose_from_payload(p: PosePayload) -> PoseResult:
    return PoseResult(
        obj_id=p.obj_id,
        T_world_from_obj=decode_array(p.T_world_from_obj, "T_world_from_obj"),
        T_cam_from_obj={c.cam_id: decode_array(c.T, "T_cam_from_obj") for c in p.T_cam_from_obj},
        coarse_score=p.coarse_score,
        final_score=p.final_score,
        score_margin=p.score_margin,
        contour_residual_px={int(k): float(v) for k, v in p.contour_residual_px},
        n_views=p.n_views,
        status=PoseStatus(p.status),
        message=p.message,
        timings_s=dict(p.timings_s),
        confidence=float(p.confidence),
        verification=dict(p.verification),
        expected_error_mm=float(p.expected_error_mm),
    )
