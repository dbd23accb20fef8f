"""Tracking state between frame sets (`POST /v1/estimate` with a `track_id`).

The services are stateless: per track id, the tracks of `toolsight.tracking.Tracker` (per
instrument: last accepted pose, the pose before it for the velocity, the colour models per
camera) travel as `TrackPayload`s and are stored in Redis with a TTL, so any worker and any
refinement replica can serve the next frame set.

Layout (namespace `ns`):
    ns:track:<track_id>   JSON `TrackStateRecord` (expires `TOOLSIGHT_TRACK_TTL_S` after its
                          last write)

Colour models are (color_bins**3,) float64 histograms, mostly zeros: they travel sparse
(indices + values), bit-exact.
"""

from __future__ import annotations

import re
import time
from collections.abc import Sequence

import numpy as np
import redis
from pydantic import Field

from services.common.codec import (
    ArrayPayload,
    CamPose,
    Payload,
    RLEPayload,
    decode_array,
    encode_array,
)
from toolsight.tracking import TrackState

#: Allowed track ids (letters, digits, `_ . : -`, 1-64 characters).
TRACK_ID_PATTERN = r"^[A-Za-z0-9_.:\-]{1,64}$"
_TRACK_ID = re.compile(TRACK_ID_PATTERN)


class SparseVectorPayload(Payload):
    """A 1-D float64 vector of length `size`: `value` at `index`, zero elsewhere."""

    size: int = Field(ge=0)
    index: ArrayPayload = Field(description="int32 (N,) positions of the non-zero entries")
    value: ArrayPayload = Field(description="float64 (N,) their values")


def encode_sparse(x: np.ndarray) -> SparseVectorPayload:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    idx = np.flatnonzero(a).astype(np.int32)
    return SparseVectorPayload(size=a.size, index=encode_array(idx), value=encode_array(a[idx]))


def decode_sparse(p: SparseVectorPayload, where: str) -> np.ndarray:
    idx = decode_array(p.index, f"{where}.index").astype(np.int64)
    val = decode_array(p.value, f"{where}.value").astype(np.float64)
    if idx.shape != val.shape or idx.ndim != 1:
        raise ValueError(f"{where}: index and value must be (N,) arrays of the same length")
    if idx.size and (idx.min() < 0 or idx.max() >= p.size):
        raise ValueError(f"{where}: index outside [0, {p.size})")
    out = np.zeros(p.size, np.float64)
    out[idx] = val
    return out


class ColourModelPayload(Payload):
    """One camera's colour models of a track (RGB histograms of the object and around it)."""

    cam_id: int
    fg: SparseVectorPayload
    bg: SparseVectorPayload


class TrackPayload(Payload):
    """One track of `Tracker.export_tracks`."""

    track_id: str
    obj_id: int
    T_world_from_obj: ArrayPayload = Field(description="(4, 4) float64 last accepted pose, mm")
    T_before: ArrayPayload | None = Field(
        None, description="(4, 4) float64 accepted pose of the frame before, mm (velocity)"
    )
    models: list[ColourModelPayload]


def track_to_payload(st: TrackState) -> TrackPayload:
    """A `Tracker.export_tracks` entry as a payload."""
    return TrackPayload(
        track_id=st.track_id,
        obj_id=st.obj_id,
        T_world_from_obj=encode_array(np.asarray(st.T_world_from_obj, dtype=np.float64)),
        T_before=None if st.T_before is None else encode_array(np.asarray(st.T_before, np.float64)),
        models=[
            ColourModelPayload(cam_id=int(c), fg=encode_sparse(fg), bg=encode_sparse(bg))
            for c, (fg, bg) in st.models.items()
        ],
    )


def track_from_payload(p: TrackPayload) -> TrackState:
    """The `Tracker.restore_tracks` entry of a payload (the tracker checks its shapes)."""
    w = f"track {p.track_id}"
    return TrackState(
        track_id=p.track_id,
        obj_id=p.obj_id,
        T_world_from_obj=decode_array(p.T_world_from_obj, f"{w}.T_world_from_obj"),
        T_before=None if p.T_before is None else decode_array(p.T_before, f"{w}.T_before"),
        models={
            m.cam_id: (
                decode_sparse(m.fg, f"{w}.models[{m.cam_id}].fg"),
                decode_sparse(m.bg, f"{w}.models[{m.cam_id}].bg"),
            )
            for m in p.models
        },
    )


class CamMask(Payload):
    cam_id: int
    mask: RLEPayload


class TrackStart(Payload):
    """Start (or restart) a track at a pose, e.g. a full-path result."""

    obj_id: int
    T_world_from_obj: ArrayPayload = Field(description="(4, 4) float64, mm")
    masks: list[CamMask] = Field(
        default_factory=list, description="modal masks of the pose's views (teach the colours)"
    )


class TrackUpdatePayload(Payload):
    """`toolsight.tracking.TrackUpdate`."""

    track_id: str
    obj_id: int
    path: str = Field(description="tracked | lost (the stage runs no fallback)")
    T_world_from_obj: ArrayPayload
    T_cam_from_obj: list[CamPose] = Field(default_factory=list, description="empty when lost")
    confidence: float
    status: str
    message: str = ""
    coverage: float
    matched_fraction: float
    residual_px: float
    n_views: int
    timings_s: dict[str, float] = Field(default_factory=dict)


class TrackStateRecord(Payload):
    """What Redis holds per track id: the tracks and what they belong to (a request with other
    instruments or cameras starts afresh)."""

    v: int = 1
    instrument_ids: list[str]
    cam_ids: list[int]
    cam_sizes: list[list[int]] = Field(description="[width, height] per cam_id, px")
    tracks: list[TrackPayload]
    frames: int = Field(0, description="frame sets of this track id so far")
    updated_at: float = 0.0


def check_track_id(track_id: str) -> str:
    if not isinstance(track_id, str) or not _TRACK_ID.match(track_id):
        raise ValueError(f"track_id must match {TRACK_ID_PATTERN}, got {track_id!r}")
    return track_id


class TrackStore:
    """Get / put `TrackStateRecord`s under `namespace` with a TTL (seconds)."""

    def __init__(self, client: redis.Redis, namespace: str, ttl_s: int) -> None:
        self.r = client
        self.ns = namespace
        self.ttl_s = int(ttl_s)

    def _key(self, track_id: str) -> str:
        return f"{self.ns}:track:{check_track_id(track_id)}"

    def get(self, track_id: str) -> TrackStateRecord | None:
        """The stored state, or None (never stored, expired, or unreadable)."""
        raw = self.r.get(self._key(track_id))
        if raw is None:
            return None
        try:
            return TrackStateRecord.model_validate_json(raw)
        except ValueError:
            return None

    def put(self, track_id: str, rec: TrackStateRecord) -> None:
        rec = rec.model_copy(update={"updated_at": time.time()})
        self.r.set(self._key(track_id), rec.model_dump_json(), ex=self.ttl_s)

    def delete(self, track_id: str) -> None:
        self.r.delete(self._key(track_id))


def state_matches(
    rec: TrackStateRecord,
    instrument_ids: Sequence[str],
    cam_ids: Sequence[int],
    cam_sizes: Sequence[Sequence[int]],
) -> str | None:
    """None when `rec` belongs to this request's instruments and cameras, else why not."""
    if sorted(rec.instrument_ids) != sorted(instrument_ids):
        return f"instruments changed ({sorted(rec.instrument_ids)} -> {sorted(instrument_ids)})"
    have = {c: list(s) for c, s in zip(rec.cam_ids, rec.cam_sizes, strict=False)}
    want = {int(c): [int(v) for v in s] for c, s in zip(cam_ids, cam_sizes, strict=False)}
    if have != want:
        return f"cameras changed ({have} -> {want})"
    return None
