"""Contour-refinement diagnostics at a given pose: which observed contour points the occlusion-
aware refinement uses, which its occlusion filter drops, and where the model outline projects.

`refine_contour` keeps only counts and the dropped points of its best round; overlays need the
points themselves. `contour_diagnostics` recomputes them for any pose with the refinement's own
functions (`prepare_observed`, `render_all`, `model_view`, `Round.match_full`), so at the pose
`refine_contour` returned the dropped points are the ones of `ContourViewStats.dropped_uv` (the
render is deterministic). The only difference: the refinement's final (shrunk) match gate comes
from its last LM round; here it is shrunk once from the matches at the given pose
(`shrunk_gates`), which is the same rule applied at the final pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from toolsight.instruments.model_info import ModelInfo
from toolsight.pose.contour_config import ContourRefineConfig
from toolsight.pose.contour_solver import Problem, Rig, Round, shrunk_gates
from toolsight.pose.contour_views import (
    bbox_corners,
    check_views,
    model_view,
    prepare_observed,
    render_all,
)
from toolsight.pose.types import PoseView
from toolsight.render.base import Renderer

__all__ = ["ContourViewDiagnostics", "contour_diagnostics"]


@dataclass
class ContourViewDiagnostics:
    """Contour points of one view at one pose, all in ideal (undistorted) pixels of that view.

    Attributes:
        cam_id: the view's camera id.
        used_uv: (P, 2) float64 observed contour points matched to a model point within the
            (shrunk) gate: the points the refinement's cost is made of.
        dropped_uv: (Q, 2) observed points with a model point within the initial gate that the
            occlusion filter drops (their normal disagrees with the model outline's).
        outlier_uv: (R, 2) observed points matched within the initial gate but beyond the
            shrunk one.
        unmatched_uv: (S, 2) observed points without any model point within the initial gate.
        model_uv: (M, 2) projected model contour points (X_mask kept by the limb test).
        residual_px: median |contour distance| of the used points, pixels (nan if none).
    """

    cam_id: int
    used_uv: np.ndarray
    dropped_uv: np.ndarray
    outlier_uv: np.ndarray
    unmatched_uv: np.ndarray
    model_uv: np.ndarray
    residual_px: float

    @property
    def n_observed(self) -> int:
        """All observed contour points considered (after subsampling)."""
        return int(
            self.used_uv.shape[0]
            + self.dropped_uv.shape[0]
            + self.outlier_uv.shape[0]
            + self.unmatched_uv.shape[0]
        )


def contour_diagnostics(
    renderer: Renderer,
    mesh_key: str,
    model_info: ModelInfo,
    views: Sequence[PoseView],
    T_world_from_obj: np.ndarray,
    config: ContourRefineConfig | None = None,
) -> dict[int, ContourViewDiagnostics]:
    """Classify every observed contour point of `views` at pose `T_world_from_obj`.

    Args:
        renderer: renderer with the instance's mesh registered under `mesh_key`.
        mesh_key: key of the mesh (object frame, mm).
        model_info: the instrument's models_info (bounding box for the render crops, diameter
            for the match gate).
        views: the instance's views (as passed to `refine_contour`).
        T_world_from_obj: (4, 4) pose, mm.
        config: the refinement settings to reproduce (default `ContourRefineConfig()`).

    Returns:
        cam_id -> the view's diagnostics; a view whose render is empty (object outside it)
        has every observed point in `unmatched_uv`.

    Raises:
        ValueError: a non-finite or mis-shaped pose, an unknown mesh key, bad views.
    """
    cfg = config if config is not None else ContourRefineConfig()
    T = np.asarray(T_world_from_obj, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_from_obj must be a finite (4, 4) array, got shape {T.shape}")
    if not renderer.has_mesh(mesh_key):
        raise ValueError(f"mesh_key {mesh_key!r} is not registered in the renderer")
    check_views(views)
    corners, center_obj = bbox_corners(model_info)
    observed = [prepare_observed(v, cfg) for v in views]
    rig = Rig(observed)
    rendered = render_all(renderer, mesh_key, observed, T, corners, cfg)
    models = [
        model_view(rd, ov, T, float(model_info.diameter), cfg)
        for rd, ov in zip(rendered, observed, strict=True)
    ]
    rnd = Round(rig, models, cfg)
    n_views = len(observed)
    obs_idx, mod_idx, dropped = rnd.match_full(T, np.full(n_views, np.inf))
    problem = Problem(rnd, obs_idx, mod_idx, center_obj, with_depth=False)
    dist = problem.contour_distance(problem(T)[0]) if obs_idx.size else np.zeros(0)
    gates = (
        shrunk_gates(dist, problem.view, n_views, cfg)
        if cfg.gate_shrink > 0
        else np.full(n_views, np.inf)
    )
    inlier = dist <= np.minimum(gates, rnd.gate0)[problem.view]
    uv_model = rig.project(T, rnd.X, rnd.start)
    classified = np.zeros(rig.uv.shape[0], dtype=bool)
    classified[obs_idx] = True
    classified[dropped] = True
    out: dict[int, ContourViewDiagnostics] = {}
    for i, ov in enumerate(observed):
        sel = problem.view == i
        used = obs_idx[sel & inlier]
        outl = obs_idx[sel & ~inlier]
        drop_i = dropped[rig.view[dropped] == i]
        o0, o1 = rig.start[i], rig.start[i + 1]
        unmatched = np.arange(o0, o1)[~classified[o0:o1]]
        d = dist[sel & inlier]
        m0, m1 = rnd.start[i], rnd.start[i + 1]
        mv = uv_model[m0:m1]
        out[ov.cam_id] = ContourViewDiagnostics(
            cam_id=ov.cam_id,
            used_uv=rig.uv[used].copy(),
            dropped_uv=rig.uv[drop_i].copy(),
            outlier_uv=rig.uv[outl].copy(),
            unmatched_uv=rig.uv[unmatched].copy(),
            model_uv=mv[np.all(np.isfinite(mv), axis=1)].copy(),
            residual_px=float(np.median(d)) if d.size else float("nan"),
        )
    return out
