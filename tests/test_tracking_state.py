"""`Tracker.export_tracks` / `restore_tracks`: a tracker restored from another's exported state
(also through the services' JSON payloads) gives the same update, bit for bit; bad state is
refused naming the entry and leaves the tracker unchanged."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from services.common.tracks import TrackPayload, track_from_payload, track_to_payload
from tests.conftest import TwoToolSequence
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.frameset import FrameSet
from toolsight.instruments.instrument import Instrument
from toolsight.predict import gt_masks_of_sample, load_dataset_instruments
from toolsight.tracking import Tracker, TrackingConfig, TrackingError, TrackPath


@pytest.fixture(scope="module")
def data(
    tmp_path_factory: pytest.TempPathFactory, two_tool_sequence: TwoToolSequence
) -> tuple[BopMultiViewDataset, list[Instrument], list[FrameSet], list[dict[int, np.ndarray]]]:
    out: Path = tmp_path_factory.mktemp("trackstate") / "ds"
    ds = two_tool_sequence(out, frames=3, seed=22)
    samples = ds.multiview_samples()
    framesets = [ds.load_frameset(s) for s in samples]
    gts = []
    for s in samples:
        sid, im = s.images[0]
        W = np.linalg.inv(ds.camera(sid, im).T_cam_from_world)
        gts.append({g.obj_id: W @ g.T_cam_from_obj for g in ds.gt(sid, im)})
    return ds, load_dataset_instruments(ds), framesets, gts


def _tracker(data, renderer) -> Tracker:  # type: ignore[no-untyped-def]
    ds, instruments, framesets, gts = data
    tracker = Tracker(instruments, renderer, TrackingConfig())
    masks = gt_masks_of_sample(ds, ds.multiview_samples()[0])
    for obj_id, T in sorted(gts[0].items()):
        tracker.start(framesets[0], obj_id, T, masks=masks[obj_id])
    return tracker


def test_restored_tracker_gives_the_same_update(data, renderer) -> None:  # type: ignore[no-untyped-def]
    _, instruments, framesets, _ = data
    a = _tracker(data, renderer)
    assert all(u.path == TrackPath.TRACKED for u in a.update(framesets[1]))
    state = a.export_tracks()
    assert [st.track_id for st in state] == a.track_ids and len(state) == 2
    assert all(st.T_before is not None and len(st.models) == 5 for st in state)
    # through the services' JSON payloads (sparse histograms), as Redis stores them
    wire = [json.loads(track_to_payload(d).model_dump_json()) for d in state]
    b = Tracker(instruments, renderer, TrackingConfig())
    b.restore_tracks([track_from_payload(TrackPayload.model_validate(w)) for w in wire])
    assert b.track_ids == a.track_ids
    ua, ub = a.update(framesets[2]), b.update(framesets[2])
    for x, y in zip(ua, ub, strict=True):
        assert x.track_id == y.track_id and x.path == y.path == TrackPath.TRACKED
        np.testing.assert_array_equal(x.T_world_from_obj, y.T_world_from_obj)
        assert x.confidence == y.confidence
    for sa, sb in zip(a.export_tracks(), b.export_tracks(), strict=True):
        np.testing.assert_array_equal(sa.T_world_from_obj, sb.T_world_from_obj)
        for cam, (fg, bg) in sa.models.items():
            np.testing.assert_array_equal(fg, sb.models[cam][0])
            np.testing.assert_array_equal(bg, sb.models[cam][1])
    # the export is a copy: changing it does not change the tracker
    state[0].T_world_from_obj[0, 3] += 100.0
    assert not np.array_equal(a.pose_of(state[0].track_id), state[0].T_world_from_obj)


def test_bad_state_is_refused_and_leaves_the_tracker_unchanged(data, renderer) -> None:  # type: ignore[no-untyped-def]
    a = _tracker(data, renderer)
    good = a.export_tracks()
    before = a.track_ids
    cases = [
        (replace(good[0], obj_id=999), "obj_id 999"),
        (replace(good[0], T_world_from_obj=np.full((4, 4), np.nan)), "T_world_from_obj"),
        (replace(good[0], T_before=np.eye(3)), "T_before"),
        (replace(good[0], models={0: (np.zeros(7), np.zeros(7))}), "models[0]"),
        ({"track_id": "x"}, "malformed"),
    ]
    for bad, needle in cases:
        with pytest.raises(TrackingError, match=needle.replace("[", r"\[")):
            a.restore_tracks([good[1], bad])  # type: ignore[list-item]
        assert a.track_ids == before
    with pytest.raises(TrackingError, match="twice"):
        a.restore_tracks([good[0], good[0]])
    a.restore_tracks([])
    assert a.track_ids == []


def test_demo_forwards_the_track_id_and_prints_paths(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    """`toolsight demo --via-services --track-id X` passes it to `services.demo`, whose
    per-sample printout shows each instance's path and the tracking summary."""
    import toolsight.cli as cli
    from services.demo import build_parser, print_result

    seen: list[list[str]] = []
    monkeypatch.setattr(cli.child, "run_child", lambda cmd: seen.append(cmd) or 0)
    assert cli.main(["demo", "--via-services", "--track-id", "rig-1"]) == 0
    (cmd,) = seen
    assert cmd[cmd.index("--track-id") + 1] == "rig-1"
    assert build_parser().parse_args(cmd[3:]).track_id == "rig-1"
    result = {
        "job_id": "j",
        "timings_s": {"total": 0.5},
        "instances": [
            {
                "name": "scalpel",
                "status": "ok",
                "score": 0.9,
                "path": "tracked",
                "T_world_from_obj": None,
                "views": [],
            }
        ],
        "answers": [
            {"name": "scalpel", "status": "ok", "instance_id": 0, "confidence": 0.9},
            {"name": "forceps", "status": "rejected", "instance_id": None, "confidence": 0.1},
        ],
        "tracking": {
            "track_id": "rig-1",
            "state": "continued",
            "paths": {"tracked": 1, "full": 0, "lost": 1},
            "lost": [{"name": "forceps", "message": "tracker: coverage 0.1 < 0.85"}],
        },
    }
    print_result(result, "sample 0")
    out = capsys.readouterr().out
    assert "tracked" in out and "continued" in out and "forceps (tracker: coverage" in out
    assert "not in view: 1 (rejected 1: forceps)" in out
