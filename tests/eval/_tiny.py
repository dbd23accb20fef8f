"""Pieces of the tiny hand-made multi-view datasets of tests/eval/ (test_evaluate.py,
test_answers.py): three 320x240 cameras looking at the origin, model infos and convex-hull masks
of trimesh meshes, and a file-less dataset of given ground-truth poses."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import trimesh

from toolsight.data.bop import GtInstance
from toolsight.data.bop_types import MultiViewSample
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at, transform_points
from toolsight.instruments.model_info import ContinuousSymmetry, ModelInfo

W, H = 320, 240
K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
#: Camera centres (mm) of cameras 0, 1, 2, each looking at the origin with -y up.
EYES = {0: (0.0, 0.0, -350.0), 1: (120.0, 0.0, -330.0), 2: (-100.0, 60.0, -320.0)}


def tiny_cameras() -> dict[int, Camera]:
    """cam_id -> the W x H camera at `EYES[cam_id]` looking at the origin."""
    up = np.array([0, -1.0, 0])
    return {
        c: Camera(K, W, H, inverse(look_at(np.array(eye), np.zeros(3), up)))
        for c, eye in EYES.items()
    }


def model_info(mesh: trimesh.Trimesh, symmetric: bool) -> ModelInfo:
    """The mesh's diameter and bounding box; `symmetric`: continuous symmetry about z."""
    v = np.asarray(mesh.vertices)
    d = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=2)))
    lo, hi = v.min(axis=0), v.max(axis=0)
    sym = (ContinuousSymmetry((0.0, 0.0, 1.0)),) if symmetric else ()
    return ModelInfo(d, tuple(lo), tuple(hi - lo), symmetries_continuous=sym)


def hull_mask(cam: Camera, T_world_from_obj: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """(H, W) bool: the convex hull of the mesh's projected vertices."""
    uv, _ = cam.project(transform_points(T_world_from_obj, np.asarray(mesh.vertices)))
    hull = cv2.convexHull(np.round(uv).astype(np.int32))
    m = np.zeros((H, W), np.uint8)
    cv2.fillConvexPoly(m, hull, 1)
    return m.astype(bool)


class FilelessDataset:
    """The dataset calls of the evaluation with no files: GT instances per (scene_id, im_id)
    (without gt_info), the frame sets, the model infos; masks are None and model points must
    be given."""

    def __init__(
        self,
        gt: dict[tuple[int, int], list[GtInstance]],
        samples: list[MultiViewSample],
        models_info: dict[int, ModelInfo],
    ) -> None:
        self._gt, self._samples, self._models_info = gt, samples, models_info

    def gt(self, scene_id: int, im_id: int) -> list[GtInstance]:
        return self._gt.get((scene_id, im_id), [])

    def load_mask(self, scene_id: int, im_id: int, gt_idx: int, visible: bool = True) -> None:
        return None

    def multiview_samples(self, cams: object = None, tol_us: int = 8000) -> list[MultiViewSample]:
        return list(self._samples)

    def models_info(self) -> dict[int, ModelInfo]:
        return self._models_info

    def model_path(self, obj_id: int) -> Path:
        raise AssertionError("model_points are given")
