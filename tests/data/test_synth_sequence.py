"""Synthetic tracking sequences: per-frame motion within the requested ranges, BOP layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.data._configs import small_config
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import SynthConfig
from toolsight.data.synth.sequence import SequenceMotion, generate_sequence


@pytest.fixture(scope="module")
def sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("seq") / "ds"
    cfg = SynthConfig(
        **small_config((160, 120), frames=5, seed=11),
        cameras=(1, 4),
        instruments_per_frame=(2, 2),
        distractors=(0, 0),
        occluders=(0, 0),
    )
    generate_sequence(out, cfg, SequenceMotion(step_mm=(8.0, 12.0), step_deg=(3.0, 6.0)))
    return out


def _world_poses(ds: BopMultiViewDataset) -> dict[int, list[np.ndarray]]:
    out: dict[int, list[np.ndarray]] = {}
    for s in ds.multiview_samples():
        sid, im = s.images[min(s.images)]
        cam = ds.camera(sid, im)
        for g in ds.gt(sid, im):
            out.setdefault(g.obj_id, []).append(
                np.linalg.inv(cam.T_cam_from_world) @ g.T_cam_from_obj
            )
    return out


def test_steps_lie_in_the_requested_ranges(sequence: Path) -> None:
    ds = BopMultiViewDataset(sequence)
    poses = _world_poses(ds)
    assert len(poses) == 2
    for Ts in poses.values():
        assert len(Ts) == 5
        for a, b in zip(Ts[:-1], Ts[1:], strict=True):
            R = a[:3, :3].T @ b[:3, :3]
            deg = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
            mm = np.linalg.norm(b[:3, 3] - a[:3, 3])
            assert 3.0 - 1e-6 <= deg <= 6.0 + 1e-6
            # lying instruments slide in xy; settling on the drape changes z a little
            assert 7.5 <= mm <= 13.5, mm


def test_frames_are_consecutive_samples(sequence: Path) -> None:
    ds = BopMultiViewDataset(sequence)
    samples = ds.multiview_samples()
    assert [s.index for s in samples] == list(range(5))
    for s in samples:
        assert sorted(s.images) == [1, 4]
        assert {im for _, im in s.images.values()} == {s.index}
        times = [ds.image_info(*img).time_us for img in s.images.values()]
        assert all(t is not None and 0 <= t - s.index * 33333 < 8000 for t in times)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"step_mm": (20.0, 5.0)}, "step_mm"),
        ({"step_deg": (-1.0, 2.0)}, "step_deg"),
        ({"smoothness": 1.0}, "smoothness"),
        ({"max_excursion_mm": 0.0}, "max_excursion_mm"),
    ],
)
def test_bad_motion_names_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SequenceMotion(**kwargs)  # type: ignore[arg-type]
