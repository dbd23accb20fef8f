"""Pieces of the tiny hand-made multi-view datasets of tests/eval/ (test_evaluate.py,
test_answers.py): three 320x240 cameras looking at the origin, model infos and convex-hull masks
of trimesh meshes, the box and cylinder both datasets show (and how an instant of them is
written), and a file-less dataset of given ground-truth poses."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import cast

import cv2
import numpy as np
import trimesh

from toolsight.data.bop import BopMultiViewWriter, GtInstance, scene_id_of
from toolsight.data.bop_types import MultiViewSample
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at, make_T, rotation_exp, transform_points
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


#: obj ids: a 40x20x10 mm box (no symmetry), a cylinder symmetric about z.
BOX, CYL = 1, 2


def box_and_cylinder() -> dict[int, trimesh.Trimesh]:
    """The meshes of `BOX` and `CYL`."""
    return {
        BOX: trimesh.creation.box((40.0, 20.0, 10.0)),
        CYL: trimesh.creation.cylinder(radius=5.0, height=60.0, sections=48),
    }


def keep_a_few(mask: np.ndarray, fraction: float = 0.05) -> np.ndarray:
    """`mask` with only its first `fraction` of pixels (row-major order) kept, at least one."""
    ys, xs = np.nonzero(mask)
    keep = np.zeros_like(mask)
    n_keep = max(1, int(fraction * len(xs)))
    keep[ys[:n_keep], xs[:n_keep]] = True
    return keep


#: (the GT poses (obj_id, T_cam_from_obj), the visible masks) per (scene_id, im_id).
TinyGt = dict[tuple[int, int], tuple[list[tuple[int, np.ndarray]], list[np.ndarray]]]


def write_box_and_cylinder(
    root: Path,
    rec: int,
    n_instants: int,
    meshes: dict[int, trimesh.Trimesh],
    hide: Callable[[int, int, list[np.ndarray]], None],
) -> TinyGt:
    """A BOP dataset at `root` of the `meshes` (PLY models, `CYL` symmetric about z) and
    `n_instants` frame sets of recording `rec` in every `tiny_cameras` view: the box and the
    cylinder (in front of it) at their poses of each instant, black images, convex-hull masks;
    `hide(t, cam_id, visib)` may edit a view's visible masks (box, cylinder) before it is
    written."""
    out: TinyGt = {}
    with BopMultiViewWriter(root) as w:
        w.write_models(
            [
                (o, model_info(m, o == CYL), cast(bytes, m.export(file_type="ply")))
                for o, m in meshes.items()
            ]
        )
        for t in range(n_instants):
            rot = {BOX: [0.2, 0.1 * t, 0.3], CYL: [1.2, 0.3, 0.1 * t]}
            at = {BOX: [-30.0 + 5 * t, 0.0, 0.0], CYL: [35.0, -10.0 * t, 10.0]}
            T_w = {o: make_T(rotation_exp(np.array(rot[o])), np.array(at[o])) for o in (BOX, CYL)}
            for c, cam in tiny_cameras().items():
                amodal = [hull_mask(cam, T_w[o], meshes[o]) for o in (BOX, CYL)]
                visib = [amodal[0] & ~amodal[1], amodal[1].copy()]
                hide(t, c, visib)
                poses = [(o, cam.T_cam_from_world @ T_w[o]) for o in (BOX, CYL)]
                w.add_image(
                    scene_id_of(rec, c),
                    t,
                    cam,
                    np.zeros((H, W, 3), np.uint8),
                    None,
                    time_us=100_000 * t + 1000 * c,
                    gt=poses,
                    masks=amodal,
                    masks_visib=visib,
                )
                out[(scene_id_of(rec, c), t)] = (poses, visib)
    return out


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


#: Two poses of the box side by side, 100 mm apart and 400 mm in front of a camera.
TWO_BOXES = (
    make_T(np.eye(3), np.array([-50.0, 0.0, 400.0])),
    make_T(np.eye(3), np.array([50.0, 0.0, 400.0])),
)


def two_boxes(scene_ids: tuple[int, ...]) -> FilelessDataset:
    """One frame set: the box at both `TWO_BOXES` poses in image 0 of each of `scene_ids`
    (camera k: `scene_ids[k]`); no gt_info, no files."""
    boxes = [GtInstance(k, BOX, T, None) for k, T in enumerate(TWO_BOXES)]
    return FilelessDataset(
        {(sid, 0): boxes for sid in scene_ids},
        [MultiViewSample(1, 0, {c: (sid, 0) for c, sid in enumerate(scene_ids)})],
        {BOX: model_info(box_and_cylinder()[BOX], False)},
    )
