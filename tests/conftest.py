"""Fixtures shared by the test modules (a module may define its own to override one), the one
OpenGL check (`require_gl`, the `gl` marker) and the `services` marker of tests/services/."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh

from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.frameset import FrameSet, View
from toolsight.data.synth import SynthConfig
from toolsight.data.synth.sequence import SequenceMotion, generate_sequence
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at
from toolsight.instruments.instrument import Instrument
from toolsight.render import RenderItem, create_renderer
from toolsight.render.base import Renderer
from toolsight.versions import UNAVAILABLE, gl_renderer

SERVICES = Path(__file__).resolve().parent / "services"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test under tests/services/ is marked `services` (they start real processes)."""
    for item in items:
        if SERVICES in item.path.parents:
            item.add_marker(pytest.mark.services)


def require_gl() -> None:
    """Skip the calling test when no OpenGL (EGL) context can be created on this machine (fail
    it under CI, where scripts/setup.sh installs Mesa). Every test that renders checks this
    one condition: through a renderer fixture that calls it, or the `gl` marker."""
    found = gl_renderer()  # probed once per process
    if found.startswith(UNAVAILABLE):
        why = f"needs an OpenGL (EGL) context: {found}"
        if os.environ.get("CI"):
            pytest.fail(why)
        pytest.skip(why)


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("gl") is not None:
        require_gl()


@contextmanager
def renderer_with(meshes: Mapping[str, trimesh.Trimesh]) -> Iterator[Renderer]:
    """An offscreen EGL renderer with `meshes` added under their keys (after `require_gl`),
    released on leaving."""
    require_gl()
    r = create_renderer("egl")
    try:
        for key, mesh in meshes.items():
            r.add_mesh(key, mesh)
        yield r
    finally:
        r.release()


@pytest.fixture(scope="module")
def renderer() -> Iterator[Renderer]:
    """One offscreen EGL renderer per test module."""
    with renderer_with({}) as r:
        yield r


def ring_cameras(
    n: int = 5, distance: float = 1000.0, el_deg: tuple[float, float] = (35.0, 60.0)
) -> list[Camera]:
    """n 640x480 cameras on a ring `distance` mm from the origin, looking at it, 15 degrees
    plus 360/n apart in azimuth, alternately `el_deg[0]` and `el_deg[1]` degrees up."""
    K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    el0, el_step = el_deg[0], el_deg[1] - el_deg[0]
    cams = []
    for i in range(n):
        az = np.radians(360.0 * i / n + 15.0)
        el = np.radians(el0 + el_step * (i % 2))
        eye = distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        cams.append(Camera(K, 640, 480, inverse(look_at(eye, np.zeros(3), np.array([0, 0, 1.0])))))
    return cams


def _plane_depth(cam: Camera, z_world: float = -5.0) -> np.ndarray:
    """Depth (mm) of the plane z = z_world (world) seen by `cam`."""
    h, w = cam.height, cam.width
    ys, xs = np.mgrid[0:h, 0:w]
    rays = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3).astype(float)
    d_cam = rays @ np.linalg.inv(cam.K).T
    d_w = d_cam @ cam.T_world_from_cam[:3, :3].T
    s = (z_world - cam.center_world[2]) / d_w[:, 2]
    return (s * d_cam[:, 2]).reshape(h, w).astype(np.float32)


PlaneScene = Callable[
    [Renderer, "Instrument | None", np.ndarray, int], tuple[FrameSet, dict[int, np.ndarray]]
]


@pytest.fixture(scope="session")
def plane_scene() -> PlaneScene:
    """make(renderer, instrument or None, T_world_from_obj, seed) -> (5-view RGB-D frame set of
    the instrument lying on a noisy grey plane 5 mm below the origin, GT masks per cam_id)."""

    def make(
        renderer: Renderer, ins: Instrument | None, T: np.ndarray, seed: int = 0
    ) -> tuple[FrameSet, dict[int, np.ndarray]]:
        rng = np.random.default_rng(seed)
        views, masks = [], {}
        for cam_id, cam in enumerate(ring_cameras(5, 700.0, (50.0, 65.0))):
            rgb = rng.integers(90, 120, size=(cam.height, cam.width, 3), dtype=np.uint8)
            depth = _plane_depth(cam)
            if ins is not None:
                key = f"gt_{ins.name}"
                if not renderer.has_mesh(key):
                    renderer.add_mesh(key, ins.render_mesh)
                out = renderer.render([RenderItem(key, cam.T_cam_from_world @ T)], cam)
                assert out.rgb is not None
                rgb = np.where(out.mask[..., None], out.rgb, rgb).astype(np.uint8)
                depth = np.where(out.mask, out.depth, depth).astype(np.float32)
                masks[cam_id] = out.mask.copy()
            views.append(View(cam_id, cam, rgb, depth))
        return FrameSet(views), masks

    return make


def uncluttered(instruments: tuple[str, ...], **settings: Any) -> SynthConfig:
    """A synthetic dataset's settings: one recording of one frame set (unless `settings` say
    otherwise, with seed, image size, cameras, ...), every one of `instruments` in every frame,
    and nothing else on the drape: no distractors, poles or occluders."""
    n = len(instruments)
    empty = {"distractors": (0, 0), "poles": (0, 0), "occluders": (0, 0)}
    return SynthConfig(
        instruments=instruments,
        instruments_per_frame=(n, n),
        **{"recordings": 1, "frames": 1, **empty, **settings},
    )


TwoToolSequence = Callable[..., BopMultiViewDataset]


@pytest.fixture(scope="session")
def two_tool_sequence() -> TwoToolSequence:
    """make(out, frames, seed, clutter=True) -> a synthetic sequence (`SequenceMotion()`) of one
    recording with scalpel and forceps in every frame, never in the air, no occluders
    (`clutter=False`: no distractors or poles either), written to `out`."""

    def make(out: Path, frames: int, seed: int, clutter: bool = True) -> BopMultiViewDataset:
        require_gl()  # the generator renders
        bare: dict[str, Any] = {} if clutter else {"distractors": (0, 0), "poles": (0, 0)}
        cfg = SynthConfig(
            recordings=1,
            frames=frames,
            seed=seed,
            instruments=("scalpel", "forceps"),
            instruments_per_frame=(2, 2),
            occluders=(0, 0),
            air_prob=0.0,
            **bare,
        )
        generate_sequence(out, cfg, SequenceMotion())
        return BopMultiViewDataset(out)

    return make
