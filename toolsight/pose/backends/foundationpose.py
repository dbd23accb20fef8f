"""`foundationpose` coarse-pose backend: FoundationPose's ONNX refiner and scorer behind the
`CoarseBackend` / `CoarseSession` interface of `toolsight.pose.backends`.

- `prescore`: None (FoundationPose has no cheap score), so the driver refines every hypothesis.
- `refine(view, T (N, 4, 4))`: `steps_per_call` refiner passes in that view (160x160 crops,
  re-rendered every pass); the driver's `iterations` rounds x `steps_per_call` = the number of
  FoundationPose iterations (5 to register).
- `score(T (N, V, 4, 4))`: ONE scorer pass over all N*V (hypothesis, view) pairs; (N, V) logits.

Every view needs RGB and depth. With `CoarsePoseConfig`, use `backend="foundationpose"`,
`iterations=5` and `score_k=0` (score every refined hypothesis, as FoundationPose does; the
driver's default `score_k` only scores the first few when there is no pre-score).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from toolsight.models.foundationpose import (
    FoundationPoseConfig,
    FoundationPoseRefiner,
    FoundationPoseScorer,
    FPObservation,
    prepare_observation,
)
from toolsight.pose.backends.base import RefineOutput, SessionInputs
from toolsight.render.base import Renderer

if TYPE_CHECKING:
    from typing import Unpack  # annotations only (Python 3.11+)

    from toolsight.models.onnx_session import RuntimeOptions

_Network = TypeVar("_Network", FoundationPoseRefiner, FoundationPoseScorer)


class FoundationPoseBackend:
    """FoundationPose refiner + scorer loaded once from a models directory.

    Args:
        models_dir: directory with the refiner and scorer files (Isaac ROS `refine_model.onnx`
            + `score_model.onnx`, or TAO `refiner_net.onnx` + `score_net.onnx`; also searched
            in its `foundationpose/` subfolder).
        refiner_path, scorer_path: explicit files instead of the directory search.
        family: "auto", "isaac" or "tao" (needed when both families are in the directory).
        config: FoundationPose pre/post-processing constants.
        steps_per_call: refiner passes per `refine` call.
        **runtime: ONNX Runtime `providers` (None/"cpu", "cuda", "auto" or a list) and
            `threads` (intra-op), the same for both networks.
    Raises:
        ModelFileError / ModelContractError (toolsight.models.onnx_session) for missing or
        mismatching files; OnnxRuntimeUnavailableError without onnxruntime.
    """

    name = "foundationpose"

    def __init__(
        self,
        models_dir: str | Path | None = None,
        *,
        refiner_path: str | Path | None = None,
        scorer_path: str | Path | None = None,
        family: str = "auto",
        config: FoundationPoseConfig | None = None,
        steps_per_call: int = 1,
        **runtime: Unpack[RuntimeOptions],
    ) -> None:
        if int(steps_per_call) < 1:
            raise ValueError(f"steps_per_call must be >= 1, got {steps_per_call}")
        self.config = config or FoundationPoseConfig()
        self.steps_per_call = int(steps_per_call)

        def load(model: type[_Network], path: str | Path | None) -> _Network:
            return model(models_dir, model_path=path, family=family, config=self.config, **runtime)

        self.refiner = load(FoundationPoseRefiner, refiner_path)
        self.scorer = load(FoundationPoseScorer, scorer_path)

    def open_session(self, inputs: SessionInputs) -> FoundationPoseSession:
        """Prepare the views (undistortion, depth filtering, back-projection).

        Raises:
            ValueError: `use_depth` is False or a view lacks RGB or depth (FoundationPose
            compares RGB and XYZ maps).
        """
        if not inputs.use_depth:
            raise ValueError(
                "the 'foundationpose' backend needs depth (use_depth=False was requested); "
                "use the 'classical' backend for RGB-only pose"
            )
        obs: list[FPObservation] = []
        for v in inputs.views:
            if v.rgb is None or v.depth is None:
                raise ValueError(
                    f"view {v.cam_id}: the 'foundationpose' backend needs RGB and depth in "
                    f"every view (rgb={'ok' if v.rgb is not None else 'missing'}, "
                    f"depth={'ok' if v.depth is not None else 'missing'})"
                )
            obs.append(prepare_observation(v.camera, v.rgb, v.depth, self.config))
        inputs.upload_mesh()
        mesh = inputs.instrument.render_mesh
        lo, hi = np.asarray(mesh.bounds, dtype=np.float64)
        diameter = float(inputs.instrument.diameter)
        return FoundationPoseSession(
            self, inputs.renderer, inputs.mesh_key, diameter, (lo + hi) / 2.0, obs
        )


@dataclass(eq=False)
class FoundationPoseSession:
    """Prepared views of one instance; see `toolsight.pose.backends.CoarseSession`.

    Attributes:
        backend: the networks; renderer: with `mesh_key` uploaded.
        diameter: mesh diameter, mm; model_center: (3,) mesh bbox centre, object frame, mm.
        observations: the prepared views (`prepare_observation`).
    """

    backend: FoundationPoseBackend
    renderer: Renderer
    mesh_key: str
    diameter: float
    model_center: np.ndarray
    observations: list[FPObservation]

    @property
    def n_views(self) -> int:
        return len(self.observations)

    def prescore(self, T_cam_from_obj: np.ndarray) -> np.ndarray | None:
        """No cheap score: every hypothesis is refined."""
        return None

    def refine(self, view_index: int, T_cam_from_obj: np.ndarray) -> RefineOutput:
        """`steps_per_call` FoundationPose refiner passes of (N, 4, 4) hypotheses in one view."""
        T = self.backend.refiner.refine_observation(
            self.renderer,
            self.mesh_key,
            self.diameter,
            self.observations[view_index],
            T_cam_from_obj,
            self.backend.steps_per_call,
            model_center=self.model_center,
        )
        return RefineOutput(T_cam_from_obj=T)

    def score(self, T_cam_from_obj: np.ndarray) -> np.ndarray:
        """(N, V, 4, 4) -> (N, V) scorer logits from one pass over all N*V pairs."""
        return self.backend.scorer.score_pairs(
            self.renderer,
            self.mesh_key,
            self.diameter,
            self.observations,
            T_cam_from_obj,
            model_center=self.model_center,
        )


__all__ = ["FoundationPoseBackend", "FoundationPoseSession"]
