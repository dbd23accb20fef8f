"""Typed answers of the gateway: instruments and estimate results with numpy 4x4 poses.

Every pose is `T_a_from_b` as a (4, 4) float64 array in mm (`x_a = T @ x_b`, OpenCV camera
axes), or None where the API has no pose. `raw` keeps the JSON answer as received.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np


def pose_T(pose: Mapping[str, Any] | None) -> np.ndarray | None:
    """(4, 4) float64 mm of an API `Pose` (its `matrix`); None when there is no pose."""
    if pose is None:
        return None
    return np.asarray(pose["matrix"], dtype=np.float64).reshape(4, 4)


def _quat(pose: Mapping[str, Any] | None) -> np.ndarray | None:
    return None if pose is None else np.asarray(pose["quaternion_xyzw"], dtype=np.float64)


@dataclass(frozen=True)
class RawAnswer:
    """A successful estimate call as received: its JSON, the request's and the answer's
    sizes (bytes) and the wall time of the last attempt (s)."""

    json: dict[str, Any]
    request_bytes: int
    response_bytes: int
    seconds: float


@dataclass(frozen=True)
class Instrument:
    """A registered instrument (`GET /v1/instruments/{id}`); status pending, rendering, ready
    or failed (`error` says why)."""

    id: str
    name: str
    obj_id: int
    status: str
    progress: float
    units: str
    error: str | None
    models_info: dict[str, Any] | None
    raw: dict[str, Any] = field(repr=False)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Instrument:
        return cls(
            id=str(d["id"]),
            name=str(d["name"]),
            obj_id=int(d["obj_id"]),
            status=str(d["status"]),
            progress=float(d.get("progress", 0.0)),
            units=str(d.get("units", "mm")),
            error=d.get("error"),
            models_info=d.get("models_info"),
            raw=dict(d),
        )


@dataclass(frozen=True)
class InstanceView:
    """One camera's view of an instance: `T_cam_from_obj` (4, 4) mm, the modal mask as COCO
    RLE with its box (pixels), the 2D detection score and the contour residual."""

    cam_id: int
    T_cam_from_obj: np.ndarray | None
    bbox_xywh: tuple[int, int, int, int] | None
    mask_rle: dict[str, Any] | None
    detection_score: float | None
    contour_residual_px: float | None

    def mask(self) -> np.ndarray | None:
        """(H, W) bool of `mask_rle` (needs pycocotools); None without a mask."""
        if self.mask_rle is None:
            return None
        from pycocotools import mask as mask_utils

        rle = {"size": list(self.mask_rle["size"]), "counts": self.mask_rle["counts"].encode()}
        return np.asarray(mask_utils.decode(rle), dtype=bool)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> InstanceView:
        box = d.get("bbox_xywh")
        return cls(
            cam_id=int(d["cam_id"]),
            T_cam_from_obj=pose_T(d.get("T_cam_from_obj")),
            bbox_xywh=None if box is None else (int(box[0]), int(box[1]), int(box[2]), int(box[3])),
            mask_rle=d.get("mask_rle"),
            detection_score=d.get("detection_score"),
            contour_residual_px=d.get("contour_residual_px"),
        )


@dataclass(frozen=True)
class Instance:
    """A posed instance (every posed candidate, rejected ones included): status `ok`,
    `rejected` or `not_converged` (`message` says why), `confidence` in [0, 1],
    `T_world_from_obj` (4, 4) mm and its rotation as a unit quaternion (x, y, z, w), w >= 0."""

    instance_id: int
    instrument_id: str
    obj_id: int
    name: str
    status: str
    confidence: float | None
    score: float | None
    detection_score: float
    message: str
    path: str
    T_world_from_obj: np.ndarray | None
    quaternion_xyzw: np.ndarray | None
    views: tuple[InstanceView, ...]
    diagnostics: dict[str, Any] = field(repr=False)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Instance:
        return cls(
            instance_id=int(d["instance_id"]),
            instrument_id=str(d["instrument_id"]),
            obj_id=int(d["obj_id"]),
            name=str(d["name"]),
            status=str(d["status"]),
            confidence=d.get("confidence"),
            score=d.get("score"),
            detection_score=float(d["detection_score"]),
            message=str(d.get("message", "")),
            path=str(d.get("path", "full")),
            T_world_from_obj=pose_T(d.get("T_world_from_obj")),
            quaternion_xyzw=_quat(d.get("T_world_from_obj")),
            views=tuple(InstanceView.from_json(v) for v in d.get("views", [])),
            diagnostics=dict(d.get("diagnostics", {})),
        )


@dataclass(frozen=True)
class Answer:
    """One requested instrument's answer: `ok` (in view, pose verified: `instance_id` indexes
    `EstimateResult.instances`), `rejected` (posed, not verified) or `absent`."""

    instrument_id: str
    obj_id: int
    name: str
    status: str
    instance_id: int | None
    confidence: float
    reason: str

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Answer:
        iid = d.get("instance_id")
        return cls(
            instrument_id=str(d["instrument_id"]),
            obj_id=int(d["obj_id"]),
            name=str(d["name"]),
            status=str(d["status"]),
            instance_id=None if iid is None else int(iid),
            confidence=float(d.get("confidence", 0.0)),
            reason=str(d.get("reason", "")),
        )


@dataclass(frozen=True)
class EstimateResult:
    """`POST /v1/estimate`'s answer: one `Answer` per requested instrument (request order),
    the posed `instances`, per stage `timings_s`, `left_out` instruments (not ready),
    `provenance`, `tracking` (with a track id) and the JSON as received (`raw`)."""

    job_id: str
    answers: tuple[Answer, ...]
    instances: tuple[Instance, ...]
    timings_s: dict[str, float]
    left_out: tuple[dict[str, Any], ...]
    provenance: dict[str, Any] | None = field(repr=False)
    tracking: dict[str, Any] | None
    raw: dict[str, Any] = field(repr=False)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> EstimateResult:
        return cls(
            job_id=str(d["job_id"]),
            answers=tuple(Answer.from_json(a) for a in d.get("answers", [])),
            instances=tuple(Instance.from_json(i) for i in d.get("instances", [])),
            timings_s={str(k): float(v) for k, v in d.get("timings_s", {}).items()},
            left_out=tuple(dict(x) for x in d.get("left_out", [])),
            provenance=d.get("provenance"),
            tracking=d.get("tracking"),
            raw=dict(d),
        )

    def ok(self) -> dict[str, Instance]:
        """Instrument id -> its verified instance, for the answers that are `ok`."""
        return {
            a.instrument_id: self.instances[a.instance_id]
            for a in self.answers
            if a.status == "ok" and a.instance_id is not None
        }

    def pose(self, instrument: str) -> np.ndarray | None:
        """`T_world_from_obj` (4, 4) mm of an instrument (its id or name) when its answer is
        `ok`; None otherwise."""
        for a in self.answers:
            if instrument in (a.instrument_id, a.name) and a.status == "ok":
                assert a.instance_id is not None
                return self.instances[a.instance_id].T_world_from_obj
        return None


@dataclass(frozen=True)
class Job:
    """An accepted asynchronous job (`POST /v1/jobs/estimate` -> 202)."""

    job_id: str
    status: str
    status_url: str
