"""Instruments placed at random over the site and seen by a rig, for the calibration tests
(test_self_calibration.py, test_check_and_online.py): where one is put, the masks the true
cameras see of it, and the initial pose a pose stage would give."""

from __future__ import annotations

import numpy as np

from toolsight.calibration.corrections import exp_about
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import make_T, random_rotation
from toolsight.pose.types import PoseView
from toolsight.render import RenderItem
from toolsight.render.base import Renderer


def random_placement(rng: np.random.Generator) -> np.ndarray:
    """T_world_from_obj (mm): a random rotation, x and y within 150 mm of the site's centre,
    30 to 150 mm above it."""
    xy = rng.uniform(-150, 150, 2)
    return make_T(random_rotation(rng), np.array([xy[0], xy[1], rng.uniform(30, 150)]))


def seen_views(
    renderer: Renderer,
    key: str,
    T_world_from_obj: np.ndarray,
    true: dict[int, Camera],
    believed: dict[int, Camera],
) -> list[PoseView]:
    """The mesh `key`'s masks rendered in the `true` cameras, each in a view that carries the
    camera as the rig `believed` it; views of 200 px or less left out."""
    views = []
    for c, cam in true.items():
        r = renderer.render(
            [RenderItem(key, cam.T_cam_from_world @ T_world_from_obj)], cam, rgb=False
        )
        if r.mask.sum() > 200:
            views.append(PoseView(c, believed[c], r.mask))
    return views


def nudged(rng: np.random.Generator, T_world_from_obj: np.ndarray) -> np.ndarray:
    """The pose off by ~0.3 deg and ~1 mm about the object's origin (as a pose stage gives)."""
    delta = np.r_[rng.normal(0, 0.005, 3), rng.normal(0, 1.0, 3)]
    return exp_about(delta, T_world_from_obj[:3, 3]) @ T_world_from_obj
