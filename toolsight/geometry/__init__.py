"""Geometry: SE(3), cameras, triangulation, rotation averaging, symmetry-aware errors."""

from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import (
    compose,
    inverse,
    make_T,
    rotation_exp,
    rotation_log,
    transform_points,
)

__all__ = [
    "Camera",
    "compose",
    "inverse",
    "make_T",
    "rotation_exp",
    "rotation_log",
    "transform_points",
]
