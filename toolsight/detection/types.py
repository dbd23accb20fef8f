"""Detection-stage data types shared by proposals, scoring, association and the pose stage."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass
class Masklet:
    """A class-agnostic mask proposal in one view.

    Attributes:
        cam_id: the view's camera id.
        mask: (H, W) bool, full image size.
        bbox_xywh: (x, y, w, h) int pixels of the mask's bounding box.
        score: proposal quality in [0, 1] (e.g. SAM2 predicted IoU, or the classical proposer's).
        class_scores: obj_id -> CNOS score S_c(m, o) once scored, else empty.
        class_evidence: obj_id -> the descriptor's class evidence for the same classes as
            `class_scores` (the top-k mean cosine similarity, before the proposal-quality factor
            `ScoringConfig.proposal_weight`); None when the scores do not come from a
            descriptor (e.g. the IoU oracle). Multi-view pooling pools this evidence only
            (`AssociationConfig.member_blend`).
    """

    cam_id: int
    mask: np.ndarray
    bbox_xywh: tuple[int, int, int, int]
    score: float = 1.0
    class_scores: dict[int, float] = field(default_factory=dict)
    class_evidence: dict[int, float] | None = None

    @property
    def bbox_center(self) -> np.ndarray:
        """(2,) float pixel coordinates of the bbox centre (OpenCV pixel-centre convention)."""
        x, y, w, h = self.bbox_xywh
        return np.array([x + (w - 1) / 2.0, y + (h - 1) / 2.0])

    @property
    def best_class(self) -> tuple[int, float] | None:
        if not self.class_scores:
            return None
        obj_id = max(self.class_scores, key=lambda k: self.class_scores[k])
        return obj_id, self.class_scores[obj_id]

    @classmethod
    def from_mask(cls, cam_id: int, mask: np.ndarray, score: float = 1.0) -> Masklet:
        m = np.asarray(mask).astype(bool)
        x, y, w, h = cv2.boundingRect(m.view(np.uint8))  # bbox of the non-zero pixels
        if w == 0 or h == 0:
            raise ValueError(f"view {cam_id}: masklet mask is empty")
        return cls(cam_id, m, (int(x), int(y), int(w), int(h)), score)


@dataclass
class Instance3D:
    """A 3D instance: a cluster of masklets of one class across views (docs/architecture.md step 4).

    Attributes:
        obj_id: instrument id.
        center_world: (3,) mm, triangulated centre (mean of the cluster's pair midpoints).
        score: cluster score (e.g. best pair score S_p, or re-scored by multi-view support).
        masklets: cam_id -> the one masklet of that view.
        miss_distances: ray miss distances (mm) of the accepted pairs, for calibration sanity.
        masklet_scores: cam_id -> detection score of that view's masklet (e.g. its own S_c for
            the instance's class times the multi-view support factor); a view not listed uses
            `score` (see `detection_score`).
    """

    obj_id: int
    center_world: np.ndarray
    score: float
    masklets: dict[int, Masklet]
    miss_distances: list[float] = field(default_factory=list)
    masklet_scores: dict[int, float] = field(default_factory=dict)

    def detection_score(self, cam_id: int) -> float:
        """Score of the 2D detection this instance gives in view `cam_id`."""
        return float(self.masklet_scores.get(cam_id, self.score))

    @property
    def cam_ids(self) -> list[int]:
        return sorted(self.masklets)
