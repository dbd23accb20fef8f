"""BOP `models_info` entries (diameter, extents, symmetries) for an instrument."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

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

    def to_bop_dict(self) -> dict[str, object]:
        """The BOP `models_info.json` entry."""
        out: dict[str, object] = {
            "diameter": float(self.diameter),
            "min_x": float(self.min_xyz[0]),
            "min_y": float(self.min_xyz[1]),
            "min_z": float(self.min_xyz[2]),
            "size_x": float(self.size_xyz[0]),
            "size_y": float(self.size_xyz[1]),
            "size_z": float(self.size_xyz[2]),
        }
        if self.symmetries_discrete:
            out["symmetries_discrete"] = [
                [float(v) for v in np.asarray(S, dtype=np.float64).reshape(-1)]
                for S in self.symmetries_discrete
            ]
        if self.symmetries_continuous:
            out["symmetries_continuous"] = [
                {"axis": [float(a) for a in s.axis], "offset": [float(o) for o in s.offset]}
                for s in self.symmetries_continuous
            ]
        return out

    @classmethod
    def from_bop_dict(cls, entry: dict[str, Any], where: str = "models_info") -> ModelInfo:
        """Parse a BOP `models_info.json` entry; `where` names it in error messages."""
        try:
            diameter = float(entry["diameter"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{where}: 'diameter' (mm) is required") from None

        def _get(k: str) -> float:
            return float(entry.get(k, 0.0))

        disc = []
        for i, S in enumerate(entry.get("symmetries_discrete", []) or []):
            arr = np.asarray(S, dtype=np.float64).reshape(-1)
            if arr.size != 16:
                raise ValueError(
                    f"{where}: symmetries_discrete[{i}] needs 16 values, got {arr.size}"
                )
            disc.append(arr.reshape(4, 4))
        cont = []
        for i, s in enumerate(entry.get("symmetries_continuous", []) or []):
            try:
                axis = tuple(float(a) for a in s["axis"])
                offset = tuple(float(o) for o in s.get("offset", (0.0, 0.0, 0.0)))
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"{where}: symmetries_continuous[{i}] needs 'axis' (3)") from None
            if len(axis) != 3 or len(offset) != 3:
                raise ValueError(f"{where}: symmetries_continuous[{i}] axis/offset need 3 values")
            cont.append(ContinuousSymmetry(axis, offset))
        return cls(
            diameter=diameter,
            min_xyz=(_get("min_x"), _get("min_y"), _get("min_z")),
            size_xyz=(_get("size_x"), _get("size_y"), _get("size_z")),
            symmetries_discrete=tuple(disc),
            symmetries_continuous=tuple(cont),
        )


def symmetry_transforms(info: ModelInfo, max_sym_disc_step: float = 0.01) -> np.ndarray:
    """All symmetry transforms (K, 4, 4) of an object, identity first, as bop_toolkit's
    `get_symmetry_transformations`: continuous symmetries are discretised so that a point at the
    model's radius moves by at most `max_sym_disc_step * diameter` per step."""
    syms = [np.eye(4)] + [np.asarray(S, dtype=np.float64) for S in info.symmetries_discrete]
    out = list(syms)
    if info.symmetries_continuous:
        n = max(int(np.ceil(np.pi / max_sym_disc_step)), 1)  # bop_toolkit misc.py
        from scipy.spatial.transform import Rotation

        cont = []
        for s in info.symmetries_continuous:
            axis = np.asarray(s.axis, dtype=np.float64)
            axis = axis / np.linalg.norm(axis)
            offset = np.asarray(s.offset, dtype=np.float64)
            for i in range(1, n):
                R = Rotation.from_rotvec(axis * (i * 2.0 * np.pi / n)).as_matrix()
                T = np.eye(4)
                T[:3, :3] = R
                T[:3, 3] = offset - R @ offset
                cont.append(T)
        out = [S_c @ S_d for S_d in syms for S_c in [np.eye(4)] + cont]
    return np.stack(out)
