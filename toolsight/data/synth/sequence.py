"""Synthetic tracking sequences: recordings whose instruments move like hand-held tools.

`generate_sequence(out_dir, SynthConfig(...), SequenceMotion(...))` writes the same MVPSP-style
BOP dataset as `toolsight.data.synth.generate_dataset` (consecutive `im_id`s, `time_us` one
frame period apart per recording), but every registered instrument moves by a translation of
`step_mm` (uniform, mm) and a rotation of `step_deg` (uniform, degrees) between consecutive
frames (defaults 5-20 mm, 2-10 deg: a tool moved briskly at 30 Hz). Directions change smoothly
(`smoothness` keeps part of the previous direction), and a pull towards the instrument's first
position keeps it within `max_excursion_mm` of it, i.e. in view. Lying instruments slide and
turn on the drape (translation in xy, rotation about the vertical); held ones move and turn
freely, staying `min_clearance_mm` .. `max_height_mm` above the drape. Hands holding an
instrument follow it; free hands, distractors and the rig move as in `generate_dataset`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolsight.config_checks import check_at_least, check_positive, check_range
from toolsight.data.synth import scene as sc
from toolsight.data.synth.config import SynthConfig
from toolsight.data.synth.dataset import SynthSummary, generate_dataset
from toolsight.data.synth.recording import Recording, Track, carry_glove, move_free_gloves
from toolsight.geometry.se3 import make_T, rotation_exp


@dataclass(frozen=True)
class SequenceMotion:
    """Frame-to-frame motion of the registered instruments.

    Attributes:
        step_mm: (min, max) translation of the instrument's origin per frame, mm (uniform).
        step_deg: (min, max) rotation per frame, degrees (uniform).
        smoothness: in [0, 1): weight of the previous direction (translation and rotation axis)
            in the next one; 0 = independent random directions every frame.
        max_excursion_mm: beyond this distance (xy) from its first position an instrument is
            pulled back towards it (keeps it near the site and in view).
        min_clearance_mm: a held instrument's lowest point stays this far above the drape.
        max_height_mm: ... and its origin at most this far above the drape's centre height.
    """

    step_mm: tuple[float, float] = (5.0, 20.0)
    step_deg: tuple[float, float] = (2.0, 10.0)
    smoothness: float = 0.6
    max_excursion_mm: float = 60.0
    min_clearance_mm: float = 20.0
    max_height_mm: float = 260.0

    def __post_init__(self) -> None:
        for name in ("step_mm", "step_deg"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be (min, max) with 0 <= min <= max, got {(lo, hi)}")
        check_range(self, "smoothness", lo=0, hi=1, hi_open=True)
        check_positive(self, "max_excursion_mm", "max_height_mm")
        check_at_least(self, 0, "min_clearance_mm")


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else v


@dataclass
class _TrackState:
    track: Track
    start_xy: np.ndarray
    direction: np.ndarray  # (3,) unit translation direction, world
    axis: np.ndarray  # (3,) unit rotation axis, world (held instruments)
    yaw_sign: float


class SequenceMover:
    """`generate_dataset(..., motion=SequenceMover(SequenceMotion()))`: moves a recording's
    instruments by one frame of `SequenceMotion`. Keeps each track's direction between calls
    (state keyed by the track object), so one mover serves all recordings of a dataset."""

    def __init__(self, motion: SequenceMotion | None = None) -> None:
        self.motion = motion if motion is not None else SequenceMotion()
        self._state: dict[int, _TrackState] = {}

    def _state_of(self, tr: Track, rng: np.random.Generator) -> _TrackState:
        st = self._state.get(id(tr))
        if st is None or st.track is not tr:
            d = rng.normal(size=3)
            if tr.lying:
                d[2] = 0.0
            st = _TrackState(
                tr,
                tr.body.T_world_from_obj[:2, 3].copy(),
                _unit(d),
                _unit(rng.normal(size=3)),
                float(rng.choice([-1.0, 1.0])),
            )
            self._state[id(tr)] = st
        return st

    def __call__(self, scene: Recording, rng: np.random.Generator, cfg: SynthConfig) -> None:
        m = self.motion
        a = m.smoothness
        for tr in scene.tracks:
            st = self._state_of(tr, rng)
            T = tr.body.T_world_from_obj
            shape = tr.asset.shape
            step = rng.uniform(*m.step_mm)
            ang = np.radians(rng.uniform(*m.step_deg))
            d = a * st.direction + (1.0 - a) * _unit(rng.normal(size=3))
            off = T[:2, 3] - st.start_xy
            dist = float(np.linalg.norm(off))
            if dist > m.max_excursion_mm:  # turn back towards the first position
                d[:2] -= 2.0 * (dist - m.max_excursion_mm) / m.max_excursion_mm * off / dist
            if tr.lying:
                d[2] = 0.0
                st.direction = _unit(d)
                if rng.random() < 0.15:
                    st.yaw_sign = -st.yaw_sign
                xy = T[:2, 3] + step * st.direction[:2]
                R = sc.rotation_z(st.yaw_sign * ang) @ T[:3, :3]
                z = sc.settle_height(shape, R, xy, scene.drape)
            else:
                st.axis = _unit(a * st.axis + (1.0 - a) * _unit(rng.normal(size=3)))
                R = rotation_exp(st.axis * ang) @ T[:3, :3]
                drape_z = float(scene.drape.height(T[None, :2, 3])[0])
                if T[2, 3] - drape_z > m.max_height_mm:
                    d[2] = -abs(d[2]) - 0.5
                st.direction = _unit(d)
                p = T[:3, 3] + step * st.direction
                z_min = sc.settle_height(shape, R, p[:2], scene.drape, m.min_clearance_mm)
                xy, z = p[:2], max(float(p[2]), z_min)
                if z > p[2]:  # bounced off the drape: head up next
                    st.direction[2] = abs(st.direction[2])
            tr.body.T_world_from_obj = make_T(R, np.array([xy[0], xy[1], z]))
            carry_glove(tr)
        move_free_gloves(scene, rng, cfg)


def generate_sequence(
    out_dir: Path | str,
    config: SynthConfig | None = None,
    motion: SequenceMotion | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SynthSummary:
    """Render and write a tracking-sequence dataset (see the module docstring).

    Args:
        out_dir: dataset root (created; must not hold a dataset yet).
        config: scene, rig and sensor settings (`SynthConfig`; its `frames` is the sequence
            length per recording, its `motion_mm` / `motion_deg` only move the free hands).
        motion: instrument motion per frame; None = `SequenceMotion()` (5-20 mm, 2-10 deg).
        progress: called as progress(images_done, images_total).

    Raises:
        ValueError: bad config (naming the field), `out_dir` already holds a dataset, or the
            config's domain is "or" (its lying instruments rest on each other: no sequences).
    """
    if config is not None and config.domain != "standard":
        raise ValueError(
            f"domain {config.domain!r} has no tracking sequences (its lying instruments rest on "
            "each other and stay put); use domain 'standard'"
        )
    return generate_dataset(out_dir, config, progress=progress, motion=SequenceMover(motion))


__all__ = ["SequenceMotion", "SequenceMover", "generate_sequence"]
