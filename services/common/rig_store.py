"""Rigs in the model store (the source of truth, as for the instruments).

    <root>/rigs/<rig_id>/rig.json    name, written cameras, calibration state, revision

The calibration state is what `toolsight.calibration.online.RigCalibration` keeps: per-camera
world-frame corrections `E` (4x4), the targets of the last `window` frame sets (instrument id,
obj_id, `T_world_from_obj` in the corrected world, the observed masks as RLE; the views' cameras
are the rig's written ones), the flagged/moved cameras, and the last solve's per-camera figures.

Every change is a read-modify-write under an exclusive `flock` of `<root>/rigs/<rig_id>.lock`
(processes share it), so concurrent jobs on one rig are serialised and no update is lost; each
stored change increments `revision`. Rig ids (`rig_` + 16 hex digits) are generated here and
checked on every lookup, so no id can name a path outside the store.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from services.common.model_store import atomic_write_json, check_store_id, read_json_records

RIG_ID = re.compile(r"^rig_[0-9a-f]{16}$")
RIG_VERSION = 1


class UnknownRigError(LookupError):
    """No rig with that id (or a malformed id)."""


def check_rig_id(rig_id: str) -> str:
    return check_store_id(rig_id, RIG_ID, UnknownRigError, "rig")


def empty_calibration(cam_ids: list[int]) -> dict[str, Any]:
    """The calibration state of a new (or reset) rig: identity corrections, no targets."""
    return {
        "E": {str(c): np.eye(4).tolist() for c in cam_ids},
        "frames": [],
        "flagged": [],
        "moved": [],
        "resets": 0,
        "frame_sets": 0,
        "solves": 0,
        "cameras": {},
        "checks": {},
        "warnings": [],
        "job_ids": [],
    }


class RigStore:
    """Rigs under `<root>/rigs` (`root`: the model store)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.dir = Path(root) / "rigs"
        self.dir.mkdir(parents=True, exist_ok=True)

    def path(self, rig_id: str) -> Path:
        return self.dir / check_rig_id(rig_id) / "rig.json"

    @contextlib.contextmanager
    def locked(self, rig_id: str) -> Iterator[None]:
        """Exclusive inter-process lock of one rig."""
        with open(self.dir / f"{check_rig_id(rig_id)}.lock", "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def create(self, name: str, cameras: list[dict[str, Any]]) -> dict[str, Any]:
        """Store a new rig; `cameras`: validated camera dicts (cam_id, K 3x3, dist, width,
        height, T_cam_from_world 4x4), unique cam_ids."""
        rig_id = "rig_" + uuid.uuid4().hex[:16]
        cams = sorted(cameras, key=lambda c: int(c["cam_id"]))
        now = time.time()
        rec = {
            "version": RIG_VERSION,
            "id": rig_id,
            "name": name,
            "cameras": cams,
            "revision": 0,
            "calibration": empty_calibration([int(c["cam_id"]) for c in cams]),
            "created_at": now,
            "updated_at": now,
        }
        d = self.dir / rig_id
        d.mkdir()
        atomic_write_json(d / "rig.json", rec)
        return rec

    def get(self, rig_id: str) -> dict[str, Any]:
        try:
            return dict(json.loads(self.path(rig_id).read_text()))
        except FileNotFoundError:
            raise UnknownRigError(f"no rig {rig_id}") from None

    def list_all(self) -> list[dict[str, Any]]:
        """Every rig, by id."""
        return read_json_records(self.dir, RIG_ID, "rig.json")

    def update(
        self, rig_id: str, change: Callable[[dict[str, Any]], dict[str, Any] | None]
    ) -> dict[str, Any]:
        """Read, `change(record)` (returns the new record, or None: nothing to store), write:
        all under the rig's lock; a stored change increments `revision`."""
        with self.locked(rig_id):
            rec = self.get(rig_id)
            new = change(rec)
            if new is None:
                return rec
            new["revision"] = int(rec.get("revision", 0)) + 1
            new["updated_at"] = time.time()
            atomic_write_json(self.path(rig_id), new)
            return new

    def reset(self, rig_id: str) -> dict[str, Any]:
        """Forget the rig's corrections and targets (the written cameras stay)."""

        def change(rec: dict[str, Any]) -> dict[str, Any]:
            old = rec["calibration"]
            rec["calibration"] = empty_calibration([int(c["cam_id"]) for c in rec["cameras"]])
            rec["calibration"]["resets"] = int(old.get("resets", 0)) + 1
            return rec

        return self.update(rig_id, change)

    def delete(self, rig_id: str) -> None:
        d = self.dir / check_rig_id(rig_id)
        with self.locked(rig_id):
            if not (d / "rig.json").is_file():
                raise UnknownRigError(f"no rig {rig_id}")
            trash = self.dir / f".del-{rig_id}-{uuid.uuid4().hex[:6]}"
            os.replace(d, trash)
        shutil.rmtree(trash, ignore_errors=True)
        with contextlib.suppress(OSError):
            (self.dir / f"{rig_id}.lock").unlink()
