"""The full path of an estimate job through the stages (as `Detector.detect` then
`PosePipeline.estimate` in process): detection of every instrument, `select_instances`, coarse
pose + gate + refinement per selected instance, then one verification of all final poses.

The worker keeps the stages' payloads: an instance's masks travel as RLE between the stages
and are decoded here only where pixels are needed (`select_instances` comparing the masks of
two instances whose boxes overlap).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from services.common.backends import pipeline_config
from services.common.codec import (
    InstancePayload,
    MaskletPayload,
    RLEPayload,
    decode_mask,
    instance_from_payload,
    pose_from_payload,
)
from services.common.stage_api import AssociateResponse, ProposeResponse, VerifyResponse
from services.worker.context import JobRun
from services.worker.stages import Posed, StageCalls
from toolsight.detection.types import Instance3D, Masklet
from toolsight.pose.pipeline import select_instances
from toolsight.pose.types import PoseResult


class _RLEMasklet(Masklet):
    """`codec.masklet_from_payload` with the mask decoded on first use."""

    def __init__(self, p: MaskletPayload) -> None:  # noqa: D107 - no dataclass __init__
        x, y, w, h = p.bbox_xywh
        self.cam_id = int(p.cam_id)
        self.bbox_xywh = (int(x), int(y), int(w), int(h))
        self.score = float(p.score)
        self.class_scores = {int(k): float(v) for k, v in p.class_scores}
        self.class_evidence = (
            None if p.class_evidence is None else {int(k): float(v) for k, v in p.class_evidence}
        )
        self._rle: RLEPayload = p.mask
        self._mask: np.ndarray | None = None

    @property
    def mask(self) -> np.ndarray:  # type: ignore[override]
        if self._mask is None:
            self._mask = decode_mask(self._rle)
        return self._mask


def instance_of(p: InstancePayload) -> Instance3D:
    """`codec.instance_from_payload` with each masklet's mask decoded on first use."""
    return instance_from_payload(p, _RLEMasklet)


@dataclass
class FullPath:
    """What the full path found and posed (empty when it did not run).

    Attributes:
        proposed: the proposals stage's answer per view.
        assoc: the association stage's answer (None when it did not run).
        n_instances: the 3D instances association found.
        selected: the instances posed (`select_instances`, restricted to the lost ones in
            tracking mode), best first.
        payloads: their stage payloads, aligned with `selected`.
        posed: their coarse and refined poses, aligned.
        verified: the verification of the refined poses (None without a selected instance).
        poses: the verified poses, aligned with `selected`.
    """

    proposed: list[ProposeResponse] = field(default_factory=list)
    assoc: AssociateResponse | None = None
    n_instances: int = 0
    selected: list[Instance3D] = field(default_factory=list)
    payloads: list[InstancePayload] = field(default_factory=list)
    posed: list[Posed] = field(default_factory=list)
    verified: VerifyResponse | None = None
    poses: list[PoseResult] = field(default_factory=list)


def run_full_path(stages: StageCalls, run: JobRun, only: set[int] | None) -> FullPath:
    """The full path for the instruments with obj_id in `only` (None: every instrument)."""
    t_full = time.perf_counter()
    # detection looks for every instrument even when only some are lost: with fewer
    # classes a tracked instrument's masklets could be taken for a lost one
    proposed, assoc = stages.detect(run)
    instances = [instance_of(p) for p in assoc.instances]
    payload_of = {id(i): p for i, p in zip(instances, assoc.instances, strict=True)}
    selected = select_instances(instances, pipeline_config(run.job.options.pose))
    if only is not None:
        selected = [i for i in selected if i.obj_id in only]
    payloads = [payload_of[id(i)] for i in selected]
    posed = stages.pose(run, payloads)
    verified = stages.verify(run, payloads, posed) if selected else None
    if run.job.track_id is not None:
        run.timings["full_path"] = time.perf_counter() - t_full
    poses = [pose_from_payload(q) for q in verified.poses] if verified is not None else []
    return FullPath(proposed, assoc, len(instances), selected, payloads, posed, verified, poses)
