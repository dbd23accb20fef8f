"""BOP `models_info` entries (diameter, extents, symmetries) for an instrument."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ContinuousSymmetry:
    """Rotation symmetry about `axis` through `offset` (object frame, mm), BOP form."""

    axis: tuple[float, float, float]
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ModelInfo:
    """BOP models_info for one object, mm.

    diameter: max distance between two model vertices. min_xyz/size_xyz: bbox corner and size.
    symmetries_discrete: list of (4, 4) transforms (besides identity) mapping the model onto itself.
    symmetries_continuous: continuous rotational symmetries.
    """

    diameter: float
    min_xyz: tuple[float, float, float]
    size_xyz: tuple[float, float, float]
    symmetries_discrete: tuple[np.ndarray, ...] = field(default_factory=tuple)
    symmetries_continuous: tuple[ContinuousSymmetry, ...] = field(default_factory=tuple)

    @property
    def is_symmetric(self) -> bool:
        return bool(self.symmetries_discrete) or bool(self.symmetries_continuous)
