"""Instrument-level answers (`evaluate_answers`) on a tiny hand-made multi-view dataset.

3 cameras x 3 instants; a box (no symmetry) and a cylinder (symmetric about z) in every
instant, the cylinder almost hidden (visib_fract < 0.1) in camera 2 at instant 1 and in every
camera at instant 2 (so not present there); a third registered object (a pin) is never in view.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh

from tests.eval._tiny import (
    BOX,
    CYL,
    TWO_BOXES,
    box_and_cylinder,
    keep_a_few,
    model_info,
    tiny_cameras,
    two_boxes,
    write_box_and_cylinder,
)
from toolsight.cli import main
from toolsight.data.bop import BopMultiViewDataset, scene_id_of
from toolsight.eval.answers import AnswerReport, evaluate_answers, format_answers_line
from toolsight.eval.bop_results import PoseEstimate, write_bop_csv
from toolsight.eval.evaluate import PoseEvalConfig, format_report, report_to_dict, report_to_json
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import make_T, rotation_exp

PIN = 3
REC = 4
CAMS = (0, 1, 2)
N_INSTANTS = 3
HIDDEN = {(2, 1), (0, 2), (1, 2), (2, 2)}  # (camera, instant): cylinder visib_fract ~0.05
N_PRESENT = N_INSTANTS + 2  # the box in every frame set, the cylinder in the first two


def _meshes() -> dict[int, trimesh.Trimesh]:
    return {**box_and_cylinder(), PIN: trimesh.creation.box((4.0, 4.0, 30.0))}


def _hide(t: int, c: int, visib: list[np.ndarray]) -> None:
    if (c, t) in HIDDEN:
        visib[1] = keep_a_few(visib[1])


DIAMETER = {o: model_info(m, o == CYL).diameter for o, m in _meshes().items()}


@dataclass
class Tiny:
    root: Path
    gt: dict[tuple[int, int], dict[int, np.ndarray]]  # (scene, im) -> obj -> T_cam_from_obj
    cams: dict[int, Camera]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Tiny:
    root = tmp_path_factory.mktemp("answers_bop")
    meshes = _meshes()
    cams = tiny_cameras()
    assert tuple(cams) == CAMS
    written = write_box_and_cylinder(root, REC, N_INSTANTS, meshes, _hide)
    return Tiny(root, {k: dict(poses) for k, (poses, _) in written.items()}, cams)


def _rows(
    tiny: Tiny,
    obj_id: int,
    t: int,
    score: float = 0.9,
    change: dict[int, np.ndarray] | None = None,
    T_cam: dict[int, np.ndarray] | None = None,
) -> list[PoseEstimate]:
    """One reported answer: a row per camera of instant t, at the GT pose (`T_cam` instead when
    given) left-multiplied by change[cam] when given."""
    out = []
    for c in CAMS:
        sid = scene_id_of(REC, c)
        T = T_cam[c] if T_cam is not None else tiny.gt[(sid, t)][obj_id]
        if change is not None and c in change:
            T = change[c] @ T
        out.append(PoseEstimate(sid, t, obj_id, score, T, 0.5))
    return out


def _exact(tiny: Tiny) -> list[PoseEstimate]:
    """Every present instrument of every frame set at its GT pose."""
    out = []
    for t in range(N_INSTANTS):
        out += _rows(tiny, BOX, t)
        if t < 2:
            out += _rows(tiny, CYL, t, score=0.8)
    return out


def _shift(mm: float) -> np.ndarray:
    return make_T(np.eye(3), np.array([mm, 0.0, 0.0]))


def test_exact_gt_answers_are_all_right(tiny: Tiny, tmp_path: Path) -> None:
    ds = BopMultiViewDataset(tiny.root)
    csv = tmp_path / "exact.csv"
    write_bop_csv(csv, _exact(tiny))
    r = evaluate_answers(ds, csv)
    assert isinstance(r, AnswerReport)
    o = r.overall
    assert (o.n_sets, o.n_present, o.n_reported, o.n_right, o.n_tp) == (3, N_PRESENT, 5, 5, 5)
    assert o.precision == o.recall == o.f1 == 1.0
    assert o.false_ok_per_set == 0.0
    assert sorted(r.per_object) == [BOX, CYL]
    assert r.per_object[CYL].n_present == 2 and r.per_object[BOX].n_present == 3
    assert r.missed == () and r.n_rows_outside == 0
    by = {(a.index, a.obj_id): a for a in r.answers}
    assert by[(0, BOX)].n_views == 3 and by[(0, BOX)].add_s_mm == pytest.approx(0.0, abs=1e-9)
    assert by[(1, CYL)].n_views == 2  # camera 2 barely sees it: not in the median
    assert all(a.present and a.right and a.counted and a.rank == 0 for a in r.answers)


def test_wrong_pose_is_a_false_answer(tiny: Tiny) -> None:
    ds = BopMultiViewDataset(tiny.root)
    ests = _exact(tiny)
    far = _shift(2 * DIAMETER[BOX])
    ests = [e for e in ests if not (e.obj_id == BOX and e.im_id == 1)]
    ests += _rows(tiny, BOX, 1, change={c: far for c in CAMS})
    r = evaluate_answers(ds, ests)
    o = r.overall
    assert (o.n_present, o.n_reported, o.n_right, o.n_tp) == (N_PRESENT, 5, 4, 4)
    assert o.precision == pytest.approx(4 / 5) and o.recall == pytest.approx(4 / N_PRESENT)
    assert o.f1 == pytest.approx(2 * 4 / (5 + N_PRESENT))
    assert o.false_ok_per_set == pytest.approx(1 / 3)
    bad = next(a for a in r.answers if (a.index, a.obj_id) == (1, BOX))
    assert bad.present and not bad.right and not bad.counted
    assert bad.add_s_mm == pytest.approx(2 * DIAMETER[BOX])
    assert r.missed == ((REC, 1, BOX),)
    assert r.per_object[BOX].precision == pytest.approx(2 / 3)
    assert r.per_object[CYL].precision == 1.0


def test_median_over_the_cameras_that_see_the_instrument(tiny: Tiny) -> None:
    ds = BopMultiViewDataset(tiny.root)
    far = _shift(2 * DIAMETER[CYL])
    # Wrong only in camera 2, which barely sees the cylinder at instant 1: still right.
    r = evaluate_answers(ds, _rows(tiny, CYL, 1, change={2: far}))
    assert r.answers[0].right and r.answers[0].n_views == 2
    # Wrong in one of three seeing cameras (instant 0): the median is right.
    r = evaluate_answers(ds, _rows(tiny, CYL, 0, change={0: far}))
    assert r.answers[0].right and r.answers[0].add_s_mm == pytest.approx(0.0, abs=1e-9)
    # Wrong in two of three: false.
    r = evaluate_answers(ds, _rows(tiny, CYL, 0, change={0: far, 1: far}))
    assert not r.answers[0].right
    assert r.answers[0].add_s_mm > DIAMETER[CYL]  # ADD-S: below the 2 d shift, far above 0.1 d


def test_symmetric_instrument_uses_adds(tiny: Tiny) -> None:
    ds = BopMultiViewDataset(tiny.root)
    flip = make_T(rotation_exp(np.array([0.0, 0.0, math.pi])), np.zeros(3))
    T_cam = {c: tiny.gt[(scene_id_of(REC, c), 0)][CYL] @ flip for c in CAMS}
    # Turned 180 deg about its axis: ADD would be ~10 mm > 0.1 d (~6 mm), ADD-S is ~0.
    r = evaluate_answers(ds, _rows(tiny, CYL, 0, T_cam=T_cam))
    assert r.answers[0].right and r.answers[0].add_s_mm < 0.1
    T_cam = {c: tiny.gt[(scene_id_of(REC, c), 0)][BOX] @ flip for c in CAMS}
    assert not evaluate_answers(ds, _rows(tiny, BOX, 0, T_cam=T_cam)).answers[0].right


def test_missing_instrument_lowers_recall_only(tiny: Tiny) -> None:
    ds = BopMultiViewDataset(tiny.root)
    ests = [e for e in _exact(tiny) if not (e.obj_id == CYL and e.im_id == 0)]
    r = evaluate_answers(ds, ests)
    o = r.overall
    assert (o.n_present, o.n_reported, o.n_tp) == (N_PRESENT, 4, 4)
    assert o.precision == 1.0 and o.recall == pytest.approx(4 / N_PRESENT)
    assert o.false_ok_per_set == 0.0
    assert r.missed == ((REC, 0, CYL),)
    assert r.per_object[CYL].recall == pytest.approx(0.5)


def test_instrument_not_present_is_a_false_ok(tiny: Tiny) -> None:
    ds = BopMultiViewDataset(tiny.root)
    base = evaluate_answers(ds, _exact(tiny)).overall
    # The pin is registered but never in view; the cylinder is hidden everywhere at instant 2
    # (reported at its GT pose, it is still not present).
    anywhere = {c: tiny.gt[(scene_id_of(REC, c), 1)][BOX] for c in CAMS}
    extra = _rows(tiny, PIN, 1, T_cam=anywhere) + _rows(tiny, CYL, 2)
    r = evaluate_answers(ds, _exact(tiny) + extra)
    o = r.overall
    assert (o.n_present, o.n_reported, o.n_tp) == (base.n_present, base.n_reported + 2, 5)
    assert o.recall == base.recall == 1.0
    assert o.precision == pytest.approx(5 / 7)
    assert o.false_ok_per_set == pytest.approx(base.false_ok_per_set + 2 / 3)
    pin = r.per_object[PIN]
    assert (pin.n_present, pin.n_reported, pin.n_tp) == (0, 1, 0)
    assert pin.precision == 0.0 and math.isnan(pin.recall)
    assert pin.false_ok_per_set == pytest.approx(1 / 3)
    hidden = next(a for a in r.answers if (a.index, a.obj_id) == (2, CYL))
    assert not hidden.present and not hidden.right and hidden.n_views == 0
    assert hidden.add_s_mm == math.inf


def test_cams_select_the_frame_sets_and_report_formats(tiny: Tiny) -> None:
    ds = BopMultiViewDataset(tiny.root)
    r = evaluate_answers(ds, _exact(tiny), cams=[0, 1], tol_us=5000)
    assert r.cams == (0, 1) and r.config.tol_us == 5000
    assert r.n_rows_outside == 5  # the camera-2 rows
    assert r.overall.n_present == N_PRESENT and r.overall.precision == 1.0
    d = json.loads(report_to_json(r, include_targets=True))
    assert d["kind"] == "answers" and d["cams"] == [0, 1] and d["n_rows_outside"] == 5
    assert d["overall"]["n_tp"] == 5 and d["per_object"][str(CYL)]["n_present"] == 2
    assert len(d["answers"]) == 5 and d["missed"] == []
    assert "answers" not in report_to_dict(r)
    text = format_report(r)
    assert text.splitlines()[0] == (
        "answers: precision 1.00 recall 1.00 F1 1.00, false ok per frame set 0.00 "
        f"({N_PRESENT} present in 3 frame sets, 5 reported)"
    )
    assert "note: 5 rows outside" in text
    empty = evaluate_answers(ds, [])
    assert format_answers_line(empty.overall) == (
        "answers: precision - recall 0.00 F1 0.00, false ok per frame set 0.00 "
        f"({N_PRESENT} present in 3 frame sets, 0 reported)"
    )
    de = report_to_dict(empty)
    assert de["overall"]["precision"] is None and de["overall"]["recall"] == 0.0
    with pytest.raises(ValueError, match="AnswerReport"):
        format_report("x")  # type: ignore[arg-type]


def test_several_answers_for_one_present_pair_count_one_tp() -> None:
    ds = two_boxes((1000, 1001))
    pts = {BOX: np.asarray(_meshes()[BOX].vertices)}
    far = make_T(np.eye(3), np.array([0.0, 0.0, 900.0]))
    ests = []
    for sid in (1000, 1001):  # pose rows of one answer share the score; file order interleaved
        ests += [
            PoseEstimate(sid, 0, BOX, 0.5, TWO_BOXES[0]),
            PoseEstimate(sid, 0, BOX, 0.9, TWO_BOXES[1]),
            PoseEstimate(sid, 0, BOX, 0.2, far),
        ]
    r = evaluate_answers(ds, ests, model_points=pts)
    o = r.overall
    assert (o.n_sets, o.n_present, o.n_reported, o.n_right, o.n_tp) == (1, 1, 3, 2, 1)
    assert o.precision == pytest.approx(1 / 3) and o.recall == 1.0
    assert o.false_ok_per_set == pytest.approx(2.0)
    assert [(a.rank, a.score, a.right, a.counted) for a in r.answers] == [
        (0, 0.9, True, True),
        (1, 0.5, True, False),
        (2, 0.2, False, False),
    ]
    assert all(a.n_views == 2 for a in r.answers)
    # Nothing reported: no model is needed.
    assert evaluate_answers(ds, []).overall.recall == 0.0


def test_config_threshold_is_used(tiny: Tiny) -> None:
    ds = BopMultiViewDataset(tiny.root)
    near = _shift(0.05 * DIAMETER[BOX])
    ests = _rows(tiny, BOX, 0, change={c: near for c in CAMS})
    assert evaluate_answers(ds, ests).answers[0].right
    strict = PoseEvalConfig(add_frac_diameter=0.02)
    assert not evaluate_answers(ds, ests, config=strict).answers[0].right


def test_cli_eval_prints_answers_and_writes_json(
    tiny: Tiny, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    exact, extra = tmp_path / "exact.csv", tmp_path / "extra.csv"
    write_bop_csv(exact, _exact(tiny))
    anywhere = {c: tiny.gt[(scene_id_of(REC, c), 1)][BOX] for c in CAMS}
    write_bop_csv(extra, _exact(tiny) + _rows(tiny, PIN, 1, T_cam=anywhere))
    common = ["eval", "--dataset", str(tiny.root), "--cams", "0,1,2", "--quiet"]
    one = tmp_path / "one.json"
    assert main([*common, "--results", str(exact), "--json", str(one)]) == 0
    out = capsys.readouterr().out
    assert (
        "answers: precision 1.00 recall 1.00 F1 1.00, false ok per frame set 0.00 "
        f"({N_PRESENT} present in 3 frame sets, 5 reported)"
    ) in out
    data = json.loads(one.read_text())
    assert set(data) == {"poses", "answers"}
    assert data["answers"]["overall"]["recall"] == 1.0 and data["answers"]["n_sets"] == 3

    many = tmp_path / "many.json"
    argv = [*common, "--results", str(exact), "--results", str(extra), "--labels", "a,b"]
    assert main([*argv, "--json", str(many)]) == 0
    out = capsys.readouterr().out
    assert out.count("answers: precision") == 2
    assert "false ok per frame set 0.33 (5 present in 3 frame sets, 6 reported)" in out
    conf = json.loads(many.read_text())["configurations"]
    assert set(conf) == {"a", "b"} and all(set(v) == {"poses", "answers"} for v in conf.values())
    assert conf["b"]["answers"]["overall"]["false_ok_per_set"] == pytest.approx(1 / 3)
    assert conf["b"]["answers"]["per_object"][str(PIN)]["n_reported"] == 1
    assert conf["a"]["answers"]["overall"]["false_ok_per_set"] == 0.0
