"""Pose-stage result types."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from toolsight.geometry.camera import Camera


class PoseStatus(str, Enum):
    """Outcome of pose estimation for one instance; never report a pose without one."""

    OK = "ok"
    NOT_CONVERGED = "not_converged"
    REJECTED = "rejected"


@dataclass
class PoseResult:
    """Pose of one 3D instance.

    Attributes:
        obj_id: instrument id.
        T_world_from_obj: (4, 4) mm.
        T_cam_from_obj: cam_id -> (4, 4) mm, for every view of the frame set.
        coarse_score, final_score: higher is better; their scale is backend-specific.
        score_margin: best minus runner-up coarse score.
        contour_residual_px: cam_id -> median contour reprojection error after refinement (px).
        n_views: number of views used.
        status: ok / not_converged / rejected.
        message: why, when status is not ok.
        timings_s: stage name -> seconds.
        T_world_from_obj_coarse: (4, 4) mm coarse pose before refinement, or None when unknown.
        candidate: index of the coarse candidate the reported pose was refined from
            (`CoarseEstimate.candidates_T_world_from_obj`; 0 = the best coarse pose, also
            when the result came from its end-for-end flip, `CandidateSelection`).
        n_refined: contour refinements run for this instance (0 without refinement).
        confidence: probability that the pose is right from the image verification
            (`toolsight.pose.acceptance`), nan when it was not verified.
        verification: the verification figures behind `confidence` (`PoseEvidence.as_dict`;
            `image_confidence` is the verified confidence before the residual factor).
        expected_error_mm: expected position error from the contour residuals (residual x
            depth / focal length, RMS over the views, `toolsight.pose.residual_error`), mm;
            nan when not refined.
    """

    obj_id: int
    T_world_from_obj: np.ndarray
    T_cam_from_obj: dict[int, np.ndarray]
    coarse_score: float
    final_score: float
    score_margin: float
    contour_residual_px: dict[int, float]
    n_views: int
    status: PoseStatus
    message: str = ""
    timings_s: dict[str, float] = field(default_factory=dict)
    T_world_from_obj_coarse: np.ndarray | None = None
    candidate: int = 0
    n_refined: int = 0
    confidence: float = float("nan")
    verification: dict[str, float] = field(default_factory=dict)
    expected_error_mm: float = float("nan")


@dataclass(frozen=True)
class CoarseEstimate:
    """Coarse pose of one 3D instance: the hand-over between `PosePipeline.coarse_instance`
    and `PosePipeline.refine_instance` (docs/architecture.md steps 5 -> 6), e.g. between two
    services.

    Only plain numpy arrays, floats, ints and a string, so it serialises losslessly
    (`to_dict` / `from_dict`).

    Attributes:
        obj_id: instrument id.
        T_world_from_obj: (4, 4) float64, mm, the best coarse hypothesis (all nan when
            `n_views == 0`).
        score: its multi-view coarse score (backend scale, higher is better; nan if none).
        runner_up_margin: score minus that of the best candidate that differs from it modulo
            symmetry (nan if none).
        candidates_T_world_from_obj: (C, 4, 4) float64, mm, mutually different scored
            candidates, best first (row 0 = `T_world_from_obj`); C = 0 when `n_views == 0`.
        candidate_scores: (C,) float64, their coarse scores.
        cam_ids: (V,) int64, the views the coarse pose used.
        n_views: V.
        seconds: wall time of the coarse step, s.
        message: why there is no pose (empty when there is one).
    """

    obj_id: int
    T_world_from_obj: np.ndarray
    score: float
    runner_up_margin: float
    candidates_T_world_from_obj: np.ndarray
    candidate_scores: np.ndarray
    cam_ids: np.ndarray
    n_views: int
    seconds: float = 0.0
    message: str = ""

    def __post_init__(self) -> None:
        T = np.asarray(self.T_world_from_obj, dtype=np.float64)
        C = np.asarray(self.candidates_T_world_from_obj, dtype=np.float64).reshape(-1, 4, 4)
        s = np.asarray(self.candidate_scores, dtype=np.float64).reshape(-1)
        cams = np.asarray(self.cam_ids, dtype=np.int64).reshape(-1)
        if T.shape != (4, 4):
            raise ValueError(f"T_world_from_obj must have shape (4, 4), got {T.shape}")
        if len(s) != len(C):
            raise ValueError(
                f"candidate_scores has {len(s)} entries but candidates_T_world_from_obj {len(C)}"
            )
        if len(cams) != int(self.n_views):
            raise ValueError(f"cam_ids has {len(cams)} entries but n_views is {self.n_views}")
        object.__setattr__(self, "T_world_from_obj", T)
        object.__setattr__(self, "candidates_T_world_from_obj", C)
        object.__setattr__(self, "candidate_scores", s)
        object.__setattr__(self, "cam_ids", cams)
        object.__setattr__(self, "obj_id", int(self.obj_id))
        object.__setattr__(self, "n_views", int(self.n_views))
        for name in ("score", "runner_up_margin", "seconds"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def ok(self) -> bool:
        """There is a pose to refine."""
        return self.n_views > 0 and bool(np.all(np.isfinite(self.T_world_from_obj)))

    def to_dict(self) -> dict[str, object]:
        """JSON-ready dict (nested lists; nan stays float nan, use a JSON encoder that allows
        it or replace it)."""
        return {
            "obj_id": self.obj_id,
            "T_world_from_obj": self.T_world_from_obj.tolist(),
            "score": self.score,
            "runner_up_margin": self.runner_up_margin,
            "candidates_T_world_from_obj": self.candidates_T_world_from_obj.tolist(),
            "candidate_scores": self.candidate_scores.tolist(),
            "cam_ids": self.cam_ids.tolist(),
            "n_views": self.n_views,
            "seconds": self.seconds,
            "message": self.message,
        }

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> CoarseEstimate:
        """Inverse of `to_dict`; a missing key raises ValueError naming it."""
        need = (
            "obj_id",
            "T_world_from_obj",
            "score",
            "runner_up_margin",
            "candidates_T_world_from_obj",
            "candidate_scores",
            "cam_ids",
            "n_views",
        )
        missing = [k for k in need if k not in d]
        if missing:
            raise ValueError(f"CoarseEstimate: missing field(s) {missing}")
        return cls(
            obj_id=int(d["obj_id"]),  # type: ignore[call-overload]
            T_world_from_obj=np.asarray(d["T_world_from_obj"], dtype=np.float64),
            score=float(d["score"]),  # type: ignore[arg-type]
            runner_up_margin=float(d["runner_up_margin"]),  # type: ignore[arg-type]
            candidates_T_world_from_obj=np.asarray(
                d["candidates_T_world_from_obj"], dtype=np.float64
            ).reshape(-1, 4, 4),
            candidate_scores=np.asarray(d["candidate_scores"], dtype=np.float64),
            cam_ids=np.asarray(d["cam_ids"], dtype=np.int64),
            n_views=int(d["n_views"]),  # type: ignore[call-overload]
            seconds=float(d.get("seconds", 0.0)),  # type: ignore[arg-type]
            message=str(d.get("message", "")),
        )


@dataclass
class PoseView:
    """What the pose stage sees of one instance in one view.

    Attributes:
        cam_id: camera id.
        camera: calibrated camera (`T_cam_from_world`, K, size; distortion allowed — the pose
            stage works on ideal pixels, see `Camera.undistort_points`).
        mask: (H, W) bool modal masklet of the instance in this view.
        rgb: (H, W, 3) uint8 or None.
        depth: (H, W) float32 mm (0 = missing) or None for RGB only.
        weight: weight of this view's residuals in the contour refinement (1 = as every
            view; lower for a camera the calibration check flags, `toolsight.calibration`).
    """

    cam_id: int
    camera: Camera
    mask: np.ndarray
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    weight: float = 1.0
