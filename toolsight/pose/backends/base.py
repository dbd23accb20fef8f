"""The interface of the coarse-pose backends (`toolsight.pose.backends`): what a backend and
its per-instance session provide, and the result of refining hypotheses in one view."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from toolsight.pose.types import PoseView
from toolsight.render.base import Renderer

if TYPE_CHECKING:
    from toolsight.instruments.instrument import Instrument


@dataclass
class RefineOutput:
    """Result of refining N hypotheses in one view.

    Attributes:
        T_cam_from_obj: (N, 4, 4) float64 refined poses in that view's camera frame, mm.
        weight: (N,) float64 >= 0 confidence of each refined pose in this view (used as the
            averaging weight), or None for equal weights.
        information: (N, 6, 6) float64 information matrix of the refined pose in this camera's
            frame, for the perturbation (rotation vector about the object origin in camera axes,
            rad; translation in camera axes, mm), or None. When every view provides it the driver
            can fuse views by information-weighted averaging.
    """

    T_cam_from_obj: np.ndarray
    weight: np.ndarray | None = None
    information: np.ndarray | None = None


@dataclass(frozen=True)
class SessionInputs:
    """What a coarse backend prepares for one instance (`CoarseBackend.open_session`).

    Attributes:
        renderer: the renderer the session renders with; the backend uploads
            `instrument.render_mesh` under `mesh_key` when the renderer lacks it.
        mesh_key: the instrument's render key (`Instrument.render_key`).
        instrument: the instrument posed.
        views: the views that see the instance (masks, optional RGB / depth).
        use_depth: use the views' depth where there is depth.
    """

    renderer: Renderer
    mesh_key: str
    instrument: Instrument
    views: Sequence[PoseView]
    use_depth: bool

    def upload_mesh(self) -> None:
        """Add the instrument's mesh to the renderer under `mesh_key` unless it is there."""
        if not self.renderer.has_mesh(self.mesh_key):
            self.renderer.add_mesh(self.mesh_key, self.instrument.render_mesh)


class CoarseSession(Protocol):
    """Per-instance state of a backend (crops, distance maps, observed point clouds, ...)."""

    @property
    def n_views(self) -> int: ...

    def prescore(self, T_cam_from_obj: np.ndarray) -> np.ndarray | None:
        """(N, V, 4, 4) hypotheses per view -> (N, V) float64 cheap scores, or None."""
        ...

    def refine(self, view_index: int, T_cam_from_obj: np.ndarray) -> RefineOutput:
        """Refine (N, 4, 4) hypotheses in view `view_index`'s camera frame."""
        ...

    def score(self, T_cam_from_obj: np.ndarray) -> np.ndarray:
        """(N, V, 4, 4) -> (N, V) float64 scores of all (hypothesis, view) pairs in one call."""
        ...


class CoarseBackend(Protocol):
    """A coarse-pose backend; `open_session` is called once per instance."""

    name: str

    def open_session(self, inputs: SessionInputs) -> CoarseSession:
        """Prepare the views of one instance (masks, optional RGB / depth) for refinement."""
        ...


__all__ = ["CoarseBackend", "CoarseSession", "RefineOutput", "SessionInputs"]
