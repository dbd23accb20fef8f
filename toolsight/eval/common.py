"""What pose evaluation (`toolsight.eval.evaluate`) and answer evaluation
(`toolsight.eval.answers`) share: the dataset interface read, the settings, the model points and
the visible ground truth of an image (`evaluate` re-exports the public names)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import trimesh

from toolsight.config_checks import check_at_least, check_positive
from toolsight.data.bop_reader import DEFAULT_TOL_US
from toolsight.data.bop_types import GtInstance, MultiViewSample
from toolsight.eval.bop_results import PoseEstimate, read_bop_csv
from toolsight.instruments.model_info import ModelInfo, symmetry_transforms


class EvalDataset(Protocol):
    """What the evaluation reads from a dataset (`toolsight.data.bop.BopMultiViewDataset`)."""

    def gt(self, scene_id: int, im_id: int) -> Sequence[GtInstance]: ...

    def load_mask(
        self, scene_id: int, im_id: int, gt_idx: int, visible: bool = True
    ) -> np.ndarray | None: ...

    def multiview_samples(
        self, cams: Sequence[int] | None = None, tol_us: int = DEFAULT_TOL_US
    ) -> Sequence[MultiViewSample]: ...

    def models_info(self) -> Mapping[int, ModelInfo]: ...

    def model_path(self, obj_id: int) -> Path: ...


def load_model_points(
    path: str | Path, max_points: int = 1000, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Vertices (N, 3) float64 mm of a PLY model (mesh or point cloud), at most `max_points`:
    a uniform subsample without replacement drawn with `rng` (default: a fixed-seed generator,
    so that repeated evaluations use the same points)."""
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    loaded = trimesh.load(str(path), process=False)
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_geometry()
    verts = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) == 0:
        raise ValueError(f"{path}: model has no vertices")
    if len(verts) > max_points:
        gen = rng if rng is not None else np.random.default_rng(0)
        verts = verts[np.sort(gen.choice(len(verts), size=max_points, replace=False))]
    return verts


@dataclass(frozen=True)
class PoseEvalConfig:
    """Pose evaluation settings.

    visib_fract_min: GTs less visible than this are not targets (BOP: 0.1).
    add_frac_diameter: ADD(-S) recall threshold as a fraction of the object diameter.
    max_mm, max_deg: the n mm / n° recall test.
    max_model_points: model vertices used for ADD(-S) (deterministic subsample).
    tol_us: time tolerance of a multi-view sample, microseconds.
    max_sym_disc_step: discretisation of continuous symmetries (`symmetry_transforms`).
    """

    visib_fract_min: float = 0.1
    add_frac_diameter: float = 0.1
    max_mm: float = 5.0
    max_deg: float = 5.0
    max_model_points: int = 1000
    tol_us: int = DEFAULT_TOL_US
    max_sym_disc_step: float = 0.01

    def __post_init__(self) -> None:
        finite = ("visib_fract_min", "add_frac_diameter", "max_mm", "max_deg")
        check_at_least(self, 0, *finite, finite=True)
        check_at_least(self, 1, "max_model_points")
        check_at_least(self, 0, "tol_us")
        check_positive(self, "max_sym_disc_step")


def _cams_tuple(cams: Sequence[int] | None) -> tuple[int, ...] | None:
    return None if cams is None else tuple(sorted(int(c) for c in cams))


@dataclass(frozen=True, eq=False)
class _Model:
    pts: np.ndarray
    symmetric: bool
    syms: np.ndarray
    diameter: float


def _read_estimates(results: Sequence[PoseEstimate] | str | Path) -> list[PoseEstimate]:
    """Estimates given as a list, or the path of a BOP19 results CSV."""
    return read_bop_csv(results) if isinstance(results, str | Path) else list(results)


def _model_loader(
    dataset: EvalDataset, cfg: PoseEvalConfig, model_points: Mapping[int, np.ndarray] | None
) -> Callable[[int], _Model]:
    """obj_id -> its `_Model` (points, symmetries, diameter), each loaded on first use:
    `model_points[obj_id]` when given, else the dataset's PLY vertices (`load_model_points`)."""
    infos = dataset.models_info()
    models: dict[int, _Model] = {}

    def model(obj_id: int) -> _Model:
        if obj_id not in models:
            if obj_id not in infos:
                raise ValueError(f"object {obj_id} has ground truth but no models_info entry")
            info = infos[obj_id]
            if model_points is not None and obj_id in model_points:
                pts = np.asarray(model_points[obj_id], dtype=np.float64)
            else:
                pts = load_model_points(dataset.model_path(obj_id), cfg.max_model_points)
            models[obj_id] = _Model(
                pts,
                info.is_symmetric,
                symmetry_transforms(info, cfg.max_sym_disc_step),
                float(info.diameter),
            )
        return models[obj_id]

    return model


def _visible_gt(
    dataset: EvalDataset, scene_id: int, im_id: int, visib_fract_min: float
) -> dict[int, list[GtInstance]]:
    """obj_id -> the image's GT instances with visib_fract >= `visib_fract_min` (every
    instance when it has no scene_gt_info entry), in scene_gt order."""
    groups: dict[int, list[GtInstance]] = {}
    for g in dataset.gt(scene_id, im_id):
        if g.info is not None and g.info.visib_fract < visib_fract_min:
            continue
        groups.setdefault(int(g.obj_id), []).append(g)
    return groups


def _num(v: float | None, fmt: str = ".2f") -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return format(v, fmt)
