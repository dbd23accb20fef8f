"""The estimate job: what the gateway queues on the estimate stream and the pipeline worker runs.

The gateway builds one `EstimateJob` from the validated request (`services.gateway.
estimate_jobs.submit_estimate`); its `to_payload()` is the job record's `request` (versioned
JSON); the worker reads it back with `EstimateJob.from_payload`. The options travel resolved
(the request's backends, else the deployment's) as one `JobOptions`; their defaults live in
`toolsight.pose.pipeline.PipelineConfig`, from which `PoseOptions` takes them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from services.common.stage_api import PoseOptions

#: version of the job payload (`v`).
JOB_PAYLOAD_VERSION = 1


class JobPayloadError(ValueError):
    """A job payload the worker cannot read (missing field, unknown version)."""


@dataclass(frozen=True)
class JobOptions:
    """The estimate options with every backend resolved.

    Attributes:
        proposer: masklet proposal backend name (`toolsight.detection.proposals`).
        descriptor: template/masklet descriptor backend name.
        pose: what the pose stages need (coarse backend, refine, use_depth, instance limits).
    """

    proposer: str
    descriptor: str
    pose: PoseOptions

    @property
    def use_depth(self) -> bool:
        return self.pose.use_depth

    def to_dict(self) -> dict[str, Any]:
        """The flat options (the payload's `options`; `config_of` hashes them)."""
        return {
            "proposer": self.proposer,
            "descriptor": self.descriptor,
            "coarse_backend": self.pose.coarse_backend,
            "refine": self.pose.refine,
            "use_depth": self.pose.use_depth,
            "max_instances_per_class": self.pose.max_instances_per_class,
            "min_instance_score": self.pose.min_instance_score,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> JobOptions:
        pose = PoseOptions.model_validate({k: d[k] for k in PoseOptions.model_fields if k in d})
        return cls(proposer=str(d["proposer"]), descriptor=str(d["descriptor"]), pose=pose)


@dataclass(frozen=True)
class EstimateJob:
    """One estimate job (a frame set and the instruments to look for in it).

    Attributes:
        job_id: the job's id (the client's idempotency key or a generated one).
        frameset_key: the frame set's id in the Redis frame store.
        cam_ids: the views' camera ids, in view order.
        cam_sizes: [width, height] px per view, aligned with `cam_ids`.
        instrument_ids: the instruments to look for, by obj_id (the stages' order).
        obj_ids: their obj_ids, aligned.
        names: their names, aligned.
        options: the resolved estimate options.
        requested_ids: the instruments in the order the client asked for (the answers' order).
        left_out: instruments not looked for and why (`LeftOutInstrument` dicts).
        instruments: provenance of each instrument (`InstrumentProvenance` dicts).
        track_id: tracking mode's track id, or None.
        rig_id: the rig the views' cameras come from, or None.
        submitted_at: epoch seconds of submission.
        deadline: epoch seconds after which the job is dropped (0: none).
    """

    job_id: str
    frameset_key: str
    cam_ids: list[int]
    cam_sizes: list[list[int]]
    instrument_ids: list[str]
    obj_ids: list[int]
    names: list[str]
    options: JobOptions
    requested_ids: list[str] = field(default_factory=list)
    left_out: list[dict[str, Any]] = field(default_factory=list)
    instruments: list[dict[str, Any]] = field(default_factory=list)
    track_id: str | None = None
    rig_id: str | None = None
    submitted_at: float = 0.0
    deadline: float = 0.0

    @property
    def by_obj(self) -> dict[int, tuple[str, str]]:
        """obj_id -> (instrument id, name)."""
        return {
            int(o): (i, n)
            for i, o, n in zip(self.instrument_ids, self.obj_ids, self.names, strict=True)
        }

    def to_payload(self) -> dict[str, Any]:
        """The JSON payload of the job record (`request`); the queue keeps the job id."""
        return {
            "v": JOB_PAYLOAD_VERSION,
            "frameset_key": self.frameset_key,
            "cam_ids": list(self.cam_ids),
            "cam_sizes": [list(s) for s in self.cam_sizes],
            "track_id": self.track_id,
            "rig_id": self.rig_id,
            "instrument_ids": list(self.instrument_ids),
            "obj_ids": list(self.obj_ids),
            "requested_ids": list(self.requested_ids),
            "left_out": list(self.left_out),
            "names": list(self.names),
            "options": self.options.to_dict(),
            "submitted_at": self.submitted_at,
            "instruments": list(self.instruments),
            "deadline": self.deadline,
        }

    @classmethod
    def from_payload(cls, job_id: str, payload: Mapping[str, Any]) -> EstimateJob:
        """The job of a record's `request` payload.

        Raises:
            JobPayloadError: an unknown version or a missing field.
        """
        v = payload.get("v", JOB_PAYLOAD_VERSION)
        if v != JOB_PAYLOAD_VERSION:
            raise JobPayloadError(f"estimate job payload version {v!r}, expected 1")
        try:
            ids = [str(i) for i in payload["instrument_ids"]]
            track_id = payload.get("track_id")
            rig_id = payload.get("rig_id")
            return cls(
                job_id=job_id,
                frameset_key=str(payload["frameset_key"]),
                cam_ids=[int(c) for c in payload["cam_ids"]],
                cam_sizes=[[int(v) for v in s] for s in payload.get("cam_sizes") or []],
                instrument_ids=ids,
                obj_ids=[int(o) for o in payload["obj_ids"]],
                names=[str(n) for n in payload["names"]],
                options=JobOptions.from_dict(payload["options"]),
                requested_ids=[str(i) for i in payload.get("requested_ids") or ids],
                left_out=list(payload.get("left_out") or []),
                instruments=list(payload.get("instruments") or []),
                track_id=None if track_id is None else str(track_id),
                rig_id=str(rig_id) if rig_id else None,
                submitted_at=float(payload.get("submitted_at") or 0.0),
                deadline=float(payload.get("deadline") or 0.0),
            )
        except KeyError as e:
            raise JobPayloadError(f"estimate job payload has no {e.args[0]!r}") from None
