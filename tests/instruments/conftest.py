"""Checks shared by the tests of the bundled instrument sets."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from toolsight.instruments import Instrument

#: (3, 3) rotations by 90 and 180 degrees about x, y and z.
AXIS_TURNS: tuple[np.ndarray, ...] = tuple(
    Rotation.from_rotvec(axis * angle).as_matrix()
    for axis in np.eye(3)
    for angle in (np.pi / 2, np.pi)
)


def assert_not_invariant(inst: Instrument, rotations: Iterable[np.ndarray]) -> None:
    """The shape of `inst` maps onto itself under none of the (3, 3) `rotations`: some vertex
    lands more than 1 mm from every vertex."""
    v = inst.vertices
    tree = cKDTree(v)
    for R in rotations:
        d, _ = tree.query(v @ R.T)
        assert d.max() > 1.0, (inst.name, np.round(R, 3))


def assert_atlas_mesh(inst: Instrument) -> None:
    """`inst.mesh` carries the 1024x1024 RGB texture atlas with one UV per vertex, strictly
    inside (0, 1), and has 1000..5000 faces."""
    vis = inst.mesh.visual
    assert isinstance(vis, trimesh.visual.TextureVisuals), inst.name
    assert vis.material.image.size == (1024, 1024) and vis.material.image.mode == "RGB"
    assert vis.uv.shape == (len(inst.mesh.vertices), 2)
    assert np.all((vis.uv > 0.0) & (vis.uv < 1.0))
    assert 1000 <= len(inst.mesh.faces) <= 5000, inst.name
