"""Checks shared by the tests of the bundled instrument sets."""

from __future__ import annotations

import numpy as np
import trimesh

from toolsight.instruments import Instrument


def assert_atlas_mesh(inst: Instrument) -> None:
    """`inst.mesh` carries the 1024x1024 RGB texture atlas with one UV per vertex, strictly
    inside (0, 1), and has 1000..5000 faces."""
    vis = inst.mesh.visual
    assert isinstance(vis, trimesh.visual.TextureVisuals), inst.name
    assert vis.material.image.size == (1024, 1024) and vis.material.image.mode == "RGB"
    assert vis.uv.shape == (len(inst.mesh.vertices), 2)
    assert np.all((vis.uv > 0.0) & (vis.uv < 1.0))
    assert 1000 <= len(inst.mesh.faces) <= 5000, inst.name
