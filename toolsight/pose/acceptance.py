"""Which final poses are reported `ok`: a calibrated confidence from image evidence.

`toolsight.pose.verify` measures how well each final pose agrees with the images; this module
turns those figures into a confidence (a logistic model fitted on tuning data), keeps one pose
per physical object, and gives every registered instrument one answer per frame set:

- `ok`: a pose whose confidence reaches `VerifiedAcceptance.min_confidence`;
- `rejected`: candidates were posed, none verified (the reason names the figures);
- `absent`: the detection stage found no candidate of that instrument.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from toolsight.pose.residual_error import ResidualDiscount
from toolsight.pose.types import PoseResult, PoseStatus
from toolsight.pose.verify import PoseEvidence


class AnswerStatus(str, Enum):
    """The answer for one registered instrument in one frame set."""

    OK = "ok"
    REJECTED = "rejected"
    ABSENT = "absent"


#: Feature order of the logistic models (`features`).
FEATURES_DEPTH = (
    "depth_agree",
    "see_through",
    "mask_iou",
    "final_score",
    "edge_peak",
    "appearance",
    "seeing_fraction",
)
FEATURES_RGB = ("mask_iou", "final_score", "edge_peak", "appearance", "seeing_fraction")


def feature_names(with_depth: bool, with_appearance: bool) -> tuple[str, ...]:
    """The features of one of the four models (depth or not, appearance or not)."""
    names = FEATURES_DEPTH if with_depth else FEATURES_RGB
    return names if with_appearance else tuple(n for n in names if n != "appearance")


@dataclass(frozen=True)
class VerifiedAcceptance:
    """The acceptance rule: confidence = sigmoid(w0 + w . features), `ok` at `min_confidence`.

    The weights are a logistic regression fitted on tuning seeds only (docs/answers.md,
    `benchmarks/fit_acceptance.py`): 419 RGB-D poses of the detection pipeline on seeds 21,
    23, 27, 29 (standard) and 25, 31 (hard mode), 9 frame sets each, plus 289 RGB-only poses
    of seeds 21, 27, 25, 31 for the RGB model; label = ADD(-S) < 0.1 d against the ground
    truth. The largest weights are the appearance and the mask IoU; depth agreement counts,
    the see-through fraction less (steel's biased depth makes both noisy). A pose whose seeing
    views have observed depth at `min_depth_valid` or more of its visible pixels uses a depth
    model, any other an RGB one; a pose without an appearance figure (an untextured model,
    `toolsight.instruments.appearance`) uses the "plain" model of its kind, fitted on the same
    poses without that feature.

    Attributes:
        depth_weights: (w0, w for each of `FEATURES_DEPTH`).
        rgb_weights: (w0, w for each of `FEATURES_RGB`).
        depth_plain_weights, rgb_plain_weights: the same without the appearance feature.
        min_confidence: `ok` at or above this confidence.
        min_depth_valid: the depth model needs this fraction of visible pixels with depth.
        max_overlap: two poses whose renders overlap by more than this (intersection over the
            smaller, median over the views that see both) are one physical object: the less
            confident one is rejected.
        min_seeing: a pose seen (rendered, visible) in fewer views is rejected.
        one_per_instrument: at most one `ok` pose per instrument (the most confident); a
            registered instrument is one physical object on the table.
        residual: how the expected error from the contour residuals
            (`PoseResult.expected_error_mm`) lowers the reported confidence
            (`ResidualDiscount`, `reported_confidence`). `ok` stays the image model's decision:
            a pose 2 mm off is still the right instrument at the right place (ADD(-S) < 0.1 d).
    """

    depth_weights: tuple[float, ...] = (-7.468, 1.958, -0.741, 3.62, 1.838, 1.22, 3.546, 0.245)
    rgb_weights: tuple[float, ...] = (-6.328, 3.494, 1.858, 1.892, 3.963, 0.196)
    depth_plain_weights: tuple[float, ...] = (-7.428, 2.631, -0.977, 5.032, 1.715, 0.949, 0.403)
    rgb_plain_weights: tuple[float, ...] = (-6.17, 5.272, 1.755, 2.168, 0.355)
    min_confidence: float = 0.5
    min_depth_valid: float = 0.3
    max_overlap: float = 0.5
    min_seeing: int = 1
    one_per_instrument: bool = True
    residual: ResidualDiscount = field(default_factory=ResidualDiscount)

    def __post_init__(self) -> None:
        for name, depth, app in (
            ("depth_weights", True, True),
            ("rgb_weights", False, True),
            ("depth_plain_weights", True, False),
            ("rgb_plain_weights", False, False),
        ):
            n = len(feature_names(depth, app)) + 1
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} needs {n} values, got {len(getattr(self, name))}")
        if not 0 <= self.min_confidence <= 1:
            raise ValueError(f"min_confidence must be in [0, 1], got {self.min_confidence}")

    def weights(self, with_depth: bool, with_appearance: bool) -> tuple[float, ...]:
        """(w0, w for each of `feature_names(with_depth, with_appearance)`)."""
        if with_depth:
            return self.depth_weights if with_appearance else self.depth_plain_weights
        return self.rgb_weights if with_appearance else self.rgb_plain_weights


def features(
    pose: PoseResult,
    ev: PoseEvidence,
    n_views: int,
    with_depth: bool,
    with_appearance: bool = True,
) -> np.ndarray:
    """Feature vector of one pose (`feature_names` order); a missing figure (nan) counts as 0
    (the least favourable value of all but `see_through`, whose missing value means no depth
    contradicts the pose)."""
    vals = {
        "depth_agree": ev.depth_agree,
        "see_through": ev.see_through,
        "mask_iou": ev.mask_iou,
        "final_score": pose.final_score,
        "edge_peak": ev.edge_peak,
        "appearance": ev.appearance,
        "seeing_fraction": ev.n_seeing / max(n_views, 1),
    }
    names = feature_names(with_depth, with_appearance)
    x = np.array([vals[n] for n in names], dtype=np.float64)
    return np.where(np.isfinite(x), x, 0.0)


def confidence(
    pose: PoseResult, ev: PoseEvidence, n_views: int, acc: VerifiedAcceptance
) -> tuple[float, bool]:
    """(confidence in [0, 1], whether a depth model was used) of one pose."""
    with_depth = bool(np.isfinite(ev.depth_valid) and ev.depth_valid >= acc.min_depth_valid)
    with_app = bool(np.isfinite(ev.appearance))
    w = np.asarray(acc.weights(with_depth, with_app))
    z = float(w[0] + w[1:] @ features(pose, ev, n_views, with_depth, with_app))
    return float(1.0 / (1.0 + np.exp(-z))), with_depth


def reported_confidence(image_confidence: float, error_mm: float, acc: VerifiedAcceptance) -> float:
    """The image model's confidence c lowered by the residual factor q of `error_mm`
    (`VerifiedAcceptance.residual`): m + (c - m) q at or above m = `min_confidence`
    (an `ok` pose stays at or above m), c q below."""
    q = acc.residual.factor(error_mm)
    m, c = acc.min_confidence, image_confidence
    return m + (c - m) * q if c >= m else c * q


def _reason(ev: PoseEvidence, conf: float, acc: VerifiedAcceptance) -> str:
    return (
        f"verification: confidence {conf:.2f} < {acc.min_confidence} (depth agreement "
        f"{ev.depth_agree:.2f}, mask IoU {ev.mask_iou:.2f}, edge support {ev.edge_peak:.2f}, "
        f"appearance {ev.appearance:.2f}, seen in {ev.n_seeing} views)"
    )


def accept_poses(
    poses: Sequence[PoseResult],
    evidence: Sequence[PoseEvidence],
    overlap: np.ndarray,
    n_views: int,
    acc: VerifiedAcceptance,
) -> list[PoseResult]:
    """`poses` with status, confidence and message set by the verification (same order).

    A pose already `rejected` (no coarse pose, no usable view) stays so; otherwise `ok` when its
    confidence reaches `acc.min_confidence`, it is seen in `acc.min_seeing` views and no more
    confident `ok` pose overlaps it (`overlap`, (P, P) from `verify_poses`); else `rejected`.
    """
    if len(poses) != len(evidence):
        raise ValueError(f"{len(poses)} poses but {len(evidence)} evidence entries")
    out: list[PoseResult] = []
    conf = np.zeros(len(poses))
    for i, (p, ev) in enumerate(zip(poses, evidence, strict=True)):
        c, with_depth = (0.0, False)
        if p.status != PoseStatus.REJECTED and ev.n_seeing >= acc.min_seeing:
            c, with_depth = confidence(p, ev, n_views, acc)
        figures = {**ev.as_dict(), "model": 1.0 if with_depth else 0.0, "image_confidence": c}
        c_status, c = c, reported_confidence(c, p.expected_error_mm, acc)
        conf[i] = c
        if p.status == PoseStatus.REJECTED:
            out.append(replace(p, confidence=0.0, verification=figures))
        elif ev.n_seeing < acc.min_seeing:
            msg = f"verification: seen in {ev.n_seeing} views (min {acc.min_seeing})"
            out.append(
                replace(
                    p, status=PoseStatus.REJECTED, message=msg, confidence=0.0, verification=figures
                )
            )
        elif c_status >= acc.min_confidence:
            out.append(
                replace(p, status=PoseStatus.OK, message="", confidence=c, verification=figures)
            )
        else:
            out.append(
                replace(
                    p,
                    status=PoseStatus.REJECTED,
                    message=_reason(ev, c_status, acc),
                    confidence=c,
                    verification=figures,
                )
            )
    # one pose per physical object (the most confident ok pose keeps the place) and, unless
    # configured otherwise, one per instrument
    kept: list[int] = []
    for i in sorted(range(len(out)), key=lambda k: -conf[k]):
        if out[i].status != PoseStatus.OK:
            continue
        clash = next((j for j in kept if overlap[i, j] > acc.max_overlap), None)
        same = next((j for j in kept if out[j].obj_id == out[i].obj_id), None)
        if clash is not None:
            msg = (
                f"verification: same place as the more confident obj_id {out[clash].obj_id} "
                f"(overlap {overlap[i, clash]:.2f} > {acc.max_overlap})"
            )
        elif same is not None and acc.one_per_instrument:
            msg = (
                f"verification: obj_id {out[i].obj_id} is already reported at another place "
                f"with confidence {conf[same]:.2f}"
            )
        else:
            kept.append(i)
            continue
        out[i] = replace(out[i], status=PoseStatus.REJECTED, message=msg)
    return out


@dataclass(frozen=True)
class InstrumentAnswer:
    """One registered instrument's answer for one frame set.

    Attributes:
        obj_id: the instrument.
        status: ok / rejected / absent (`AnswerStatus`).
        pose: index into the frame set's poses of the `ok` pose (or of the best rejected one),
            None when absent.
        confidence: the chosen pose's confidence (0 when absent).
        reason: why it is not `ok` ("" when it is).
    """

    obj_id: int
    status: AnswerStatus
    pose: int | None = None
    confidence: float = 0.0
    reason: str = ""


def answers(obj_ids: Sequence[int], poses: Sequence[PoseResult]) -> list[InstrumentAnswer]:
    """One answer per registered instrument (in `obj_ids` order) from the verified poses."""
    out = []
    for o in obj_ids:
        idx = [i for i, p in enumerate(poses) if p.obj_id == o]
        if not idx:
            out.append(InstrumentAnswer(o, AnswerStatus.ABSENT, reason="not detected in any view"))
            continue
        best = max(idx, key=lambda i: (poses[i].status == PoseStatus.OK, poses[i].confidence))
        p = poses[best]
        if p.status == PoseStatus.OK:
            out.append(InstrumentAnswer(o, AnswerStatus.OK, best, p.confidence))
        else:
            out.append(InstrumentAnswer(o, AnswerStatus.REJECTED, best, p.confidence, p.message))
    return out


__all__ = [
    "feature_names",
    "FEATURES_DEPTH",
    "FEATURES_RGB",
    "AnswerStatus",
    "InstrumentAnswer",
    "VerifiedAcceptance",
    "accept_poses",
    "answers",
    "confidence",
    "features",
    "reported_confidence",
]
