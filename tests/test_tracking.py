"""Tracking mode: convergence on a synthetic sequence, fallback when lost, reported paths,
errors, and `toolsight track` writing a CSV that `toolsight eval` reads."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from toolsight.cli import main
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.frameset import FrameSet
from toolsight.data.synth import SynthConfig
from toolsight.data.synth.sequence import SequenceMotion, generate_sequence
from toolsight.eval.bop_results import read_bop_csv
from toolsight.eval.pose_errors import adds
from toolsight.instruments.instrument import Instrument
from toolsight.pose.contour import refine_contour
from toolsight.pose.types import PoseResult, PoseStatus, PoseView
from toolsight.predict import gt_masks_of_sample, load_dataset_instruments
from toolsight.render.base import Renderer
from toolsight.tracking import (
    FullEstimate,
    Tracker,
    TrackingConfig,
    TrackingError,
    TrackPath,
)

FRAMES = 4


@pytest.fixture(scope="module")
def sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("track") / "ds"
    cfg = SynthConfig(
        recordings=1,
        frames=FRAMES,
        seed=21,
        instruments=("retractor",),
        instruments_per_frame=(1, 1),
        occluders=(0, 0),
        air_prob=0.0,
    )
    generate_sequence(out, cfg, SequenceMotion())
    return out


@pytest.fixture(scope="module")
def data(
    sequence: Path,
) -> tuple[BopMultiViewDataset, list[Instrument], list[FrameSet], list[np.ndarray]]:
    ds = BopMultiViewDataset(sequence)
    samples = ds.multiview_samples()
    assert len(samples) == FRAMES
    framesets = [ds.load_frameset(s) for s in samples]
    gts = []
    for s in samples:
        sid, im = s.images[0]
        (g,) = ds.gt(sid, im)
        gts.append(np.linalg.inv(ds.camera(sid, im).T_cam_from_world) @ g.T_cam_from_obj)
    return ds, load_dataset_instruments(ds), framesets, gts


def _start(tracker: Tracker, data, obj_id: int) -> str:  # type: ignore[no-untyped-def]
    ds, _, framesets, gts = data
    masks = gt_masks_of_sample(ds, ds.multiview_samples()[0])[obj_id]
    return tracker.start(framesets[0], obj_id, gts[0], masks=masks)


@pytest.mark.parametrize("method", ["sparse", "render"])
def test_tracks_a_moving_instrument_within_tolerance(data, renderer, method: str) -> None:  # type: ignore[no-untyped-def]
    ds, instruments, framesets, gts = data
    (ins,) = instruments
    calls: list[Sequence[int]] = []

    def fallback(fs: FrameSet, obj_ids: Sequence[int]) -> dict[int, FullEstimate]:
        calls.append(obj_ids)
        return {}

    tracker = Tracker(instruments, renderer, TrackingConfig(method=method), fallback=fallback)
    tid = _start(tracker, data, ins.obj_id)
    pts = np.asarray(ins.mesh.vertices)[::20]
    moved = [np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(gts[:-1], gts[1:], strict=True)]
    assert min(moved) >= 4.5  # the sequence really moves
    for fs, T_gt in zip(framesets[1:], gts[1:], strict=True):
        (u,) = tracker.update(fs)
        assert u.track_id == tid and u.obj_id == ins.obj_id
        assert u.path == TrackPath.TRACKED, u.message
        assert u.status == PoseStatus.OK
        assert (0.3 if method == "sparse" else 0.5) < u.confidence <= 1.0
        assert u.n_views == 5
        assert adds(u.T_world_from_obj, T_gt, pts) < 2.0
        assert set(u.T_cam_from_obj) == set(fs.cam_ids)
        stages = {"segment", "refine"} if method == "render" else {"predict", "refine"}
        assert stages | {"total"} <= set(u.timings_s)
    assert calls == []
    # without tracking (previous pose held) the error would be the motion itself
    assert adds(gts[-2], gts[-1], pts) > 4.0


class _CountingRenderer:
    """Delegates to a renderer, counting `render_many` calls."""

    def __init__(self, inner: Renderer) -> None:
        self.inner, self.calls = inner, 0

    def __getattr__(self, name: str):  # type: ignore[no-untyped-def]
        return getattr(self.inner, name)

    def render_many(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        self.calls += 1
        return self.inner.render_many(*args, **kwargs)


def test_refine_contour_reuses_an_initial_render(data, renderer) -> None:  # type: ignore[no-untyped-def]
    """`initial_render` made at the start pose replaces the first round's render (same result,
    one render fewer); made elsewhere, or for other views, it is ignored."""
    ds, instruments, framesets, gts = data
    (ins,) = instruments
    key = f"obj{ins.obj_id}:{ins.mesh_hash[:16]}"
    if not renderer.has_mesh(key):
        renderer.add_mesh(key, ins.render_mesh)
    masks = gt_masks_of_sample(ds, ds.multiview_samples()[1])[ins.obj_id]
    views = [PoseView(v.cam_id, v.camera, masks[v.cam_id], v.rgb, None) for v in framesets[1].views]
    T0 = gts[1].copy()
    T0[:3, 3] += [3.0, -2.0, 1.5]
    first = refine_contour(renderer, key, ins.info, views, T0)
    cr = first.final_render
    assert cr is not None and cr.cam_ids == tuple(v.cam_id for v in views)
    assert len(cr.rendered) == len(views) and all(r is not None for r in cr.rendered)
    start = cr.T_world_from_obj
    if first.stop_reason != "tolerance":
        assert np.array_equal(start, first.T_world_from_obj)
    counting = _CountingRenderer(renderer)
    plain = refine_contour(counting, key, ins.info, views, start)  # type: ignore[arg-type]
    n_plain, counting.calls = counting.calls, 0
    reused = refine_contour(counting, key, ins.info, views, start, initial_render=cr)  # type: ignore[arg-type]
    assert counting.calls == n_plain - 1
    assert np.array_equal(reused.T_world_from_obj, plain.T_world_from_obj)
    assert reused.history == plain.history
    assert reused.residual_px == plain.residual_px
    counting.calls = 0
    moved = start.copy()
    moved[0, 3] += 1.0
    refine_contour(counting, key, ins.info, views, moved, initial_render=cr)  # type: ignore[arg-type]
    n_moved, counting.calls = counting.calls, 0
    refine_contour(counting, key, ins.info, views, moved)  # type: ignore[arg-type]
    assert n_moved == counting.calls  # not at the start pose: rendered again
    counting.calls = 0
    refine_contour(counting, key, ins.info, views[:3], start, initial_render=cr)  # type: ignore[arg-type]
    n_sub, counting.calls = counting.calls, 0
    refine_contour(counting, key, ins.info, views[:3], start)  # type: ignore[arg-type]
    assert n_sub == counting.calls  # other views: rendered again


@pytest.mark.parametrize(
    "reuse",
    [
        {"reuse_renders": False},
        {"reuse_renders": True, "reuse_prediction_render": False},
        {"reuse_renders": True, "reuse_prediction_render": True},
    ],
)
def test_reusing_renders_tracks_like_rendering_again(data, renderer, reuse) -> None:  # type: ignore[no-untyped-def]
    """`reuse_renders` with and without `reuse_prediction_render` (default: both) and
    rendering anew all track the sequence; each reuse renders less."""
    ds, instruments, framesets, gts = data
    (ins,) = instruments
    pts = np.asarray(ins.mesh.vertices)[::20]
    calls = {}
    for k, opts in enumerate((reuse, {"reuse_renders": False})):
        counting = _CountingRenderer(renderer)
        tracker = Tracker(instruments, counting, TrackingConfig(method="render", **opts))  # type: ignore[arg-type]
        _start(tracker, data, ins.obj_id)
        counting.calls = 0
        for fs, T_gt in zip(framesets[1:], gts[1:], strict=True):
            (u,) = tracker.update(fs)
            assert u.path == TrackPath.TRACKED, u.message
            assert adds(u.T_world_from_obj, T_gt, pts) < 2.0
        calls[k] = counting.calls
    n_updates = len(framesets) - 1
    if not reuse["reuse_renders"]:
        assert calls[0] == calls[1]
    elif not reuse.get("reuse_prediction_render", True):
        assert calls[0] < calls[1]
    else:  # at least the first refinement's first render of every update is saved too
        assert calls[0] <= calls[1] - n_updates


def _fallback_with_gt(data, calls: list[Sequence[int]]):  # type: ignore[no-untyped-def]
    ds, instruments, framesets, gts = data
    (ins,) = instruments

    def fallback(fs: FrameSet, obj_ids: Sequence[int]) -> dict[int, FullEstimate]:
        calls.append(list(obj_ids))
        i = next(k for k, f in enumerate(framesets) if f is fs)
        pose = PoseResult(
            obj_id=ins.obj_id,
            T_world_from_obj=gts[i],
            T_cam_from_obj={v.cam_id: v.camera.T_cam_from_world @ gts[i] for v in fs.views},
            coarse_score=1.0,
            final_score=0.97,
            score_margin=0.0,
            contour_residual_px={},
            n_views=len(fs.views),
            status=PoseStatus.OK,
        )
        return {ins.obj_id: FullEstimate(pose)}

    return fallback


@pytest.mark.parametrize("shift_mm", [3000.0, 150.0])
def test_lost_instrument_triggers_the_fallback(data, renderer, shift_mm: float) -> None:  # type: ignore[no-untyped-def]
    """The track's last pose is far from the instrument (out of every view, or a jump of
    150 mm): the tracker lets go and the fallback's pose restarts the track."""
    ds, instruments, framesets, gts = data
    (ins,) = instruments
    calls: list[Sequence[int]] = []
    tracker = Tracker(instruments, renderer, fallback=_fallback_with_gt(data, calls))
    tid = _start(tracker, data, ins.obj_id)
    far = gts[0].copy()
    far[:3, 3] += np.array([1.0, 0.5, 0.0]) / np.linalg.norm([1.0, 0.5, 0.0]) * shift_mm
    # restart from frame 0's observation but at the wrong place: colour models stay learnt
    tracker._tracks[tid].T = far  # noqa: SLF001 (simulate a jump between frames)
    (u,) = tracker.update(framesets[1])
    assert u.path == TrackPath.FULL
    assert calls == [[ins.obj_id]]
    assert u.message  # why the tracker let go
    np.testing.assert_allclose(u.T_world_from_obj, gts[1])
    assert u.confidence == pytest.approx(0.97)
    # the restarted track is tracked again on the next frame
    (u2,) = tracker.update(framesets[2])
    assert u2.path == TrackPath.TRACKED, u2.message
    assert len(calls) == 1


def test_lost_without_fallback_reports_lost(data, renderer) -> None:  # type: ignore[no-untyped-def]
    ds, instruments, framesets, gts = data
    (ins,) = instruments
    tracker = Tracker(instruments, renderer)
    tid = _start(tracker, data, ins.obj_id)
    far = gts[0].copy()
    far[:3, 3] += 3000.0
    tracker._tracks[tid].T = far  # noqa: SLF001
    (u,) = tracker.update(framesets[1])
    assert u.path == TrackPath.LOST
    assert u.status == PoseStatus.REJECTED
    assert not np.isfinite(u.T_world_from_obj).any()
    assert u.confidence == 0.0
    assert "no fallback" in u.message
    assert "0 usable contour lines" in u.message  # nothing of it projects into any view


def test_bad_inputs_name_the_argument(data, renderer) -> None:  # type: ignore[no-untyped-def]
    ds, instruments, framesets, gts = data
    (ins,) = instruments
    tracker = Tracker(instruments, renderer)
    with pytest.raises(TrackingError, match="Tracker.start"):
        tracker.update(framesets[0])
    with pytest.raises(TrackingError, match="obj_id 999"):
        tracker.start(framesets[0], 999, gts[0])
    with pytest.raises(TrackingError, match="T_world_from_obj"):
        tracker.start(framesets[0], ins.obj_id, np.eye(3))
    with pytest.raises(TrackingError, match="T_world_from_obj"):
        tracker.start(framesets[0], ins.obj_id, np.full((4, 4), np.nan))
    with pytest.raises(TrackingError, match=r"masks\[0\]"):
        tracker.start(framesets[0], ins.obj_id, gts[0], masks={0: np.zeros((3, 3), bool)})
    with pytest.raises(TrackingError, match="frameset"):
        tracker.start("not a frameset", ins.obj_id, gts[0])  # type: ignore[arg-type]
    with pytest.raises(TrackingError, match="track_id 'x'"):
        tracker.pose_of("x")
    with pytest.raises(TrackingError, match="obj_ids must be unique"):
        Tracker([ins, ins], renderer)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"velocity_gain": -0.1}, "velocity_gain"),
        ({"search_mm": 0.0}, "search_mm"),
        ({"color_bins": 12}, "color_bins"),
        ({"bg_ring_px": (5, 5)}, "bg_ring_px"),
        ({"model_update": 1.5}, "model_update"),
        ({"min_mask_px": 0}, "min_mask_px"),
    ],
)
def test_bad_config_names_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(TrackingError, match=field):
        TrackingConfig(**kwargs)  # type: ignore[arg-type]


def test_cli_track_writes_an_evaluable_csv(sequence: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    csv = tmp_path / "track.csv"
    rc = main(["track", "--dataset", str(sequence), "--out", str(csv)])
    assert rc == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("rec 0 sample")]
    assert len(lines) == FRAMES
    assert " full " in lines[0]  # the first frame: full estimation
    assert all(" tracked " in ln for ln in lines[1:]), out
    rows = read_bop_csv(csv)
    assert len(rows) == FRAMES * 5
    rc = main(["eval", "--dataset", str(sequence), "--results", str(csv)])
    assert rc == 0
    assert "ADD" in capsys.readouterr().out


def test_cli_track_unknown_dataset(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(["track", "--dataset", str(tmp_path / "nope"), "--out", str(tmp_path / "x.csv")])
    assert rc == 2
    assert "error" in capsys.readouterr().err


def test_cli_synth_sequence(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "seq"
    argv = ["synth", "--out", str(out), "--sequence", "--recordings", "1", "--frames", "2"]
    argv += ["--width", "160", "--height", "120", "--seed", "3", "--motion-mm", "9,11"]
    assert main(argv) == 0
    ds = BopMultiViewDataset(out)
    s0, s1 = ds.multiview_samples()
    sid, _ = s0.images[0]
    for g0, g1 in zip(ds.gt(sid, 0), ds.gt(sid, 1), strict=True):
        assert g0.obj_id == g1.obj_id
        step = np.linalg.norm(g1.T_cam_from_obj[:3, 3] - g0.T_cam_from_obj[:3, 3])
        assert 8.5 <= step <= 11.5  # settling on the drape changes z a little
    rc = main(["synth", "--out", str(tmp_path / "bad"), "--sequence", "--motion-mm", "20,5"])
    assert rc == 2
    assert "step_mm" in capsys.readouterr().err
