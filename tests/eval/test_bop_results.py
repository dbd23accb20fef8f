"""BOP19 results CSV: round trip, exact format, and errors with line numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from toolsight.eval.bop_results import (
    BOP19_HEADER,
    PoseEstimate,
    format_bop_csv,
    parse_bop_csv,
    read_bop_csv,
    write_bop_csv,
)
from toolsight.geometry.se3 import make_T, random_rotation


def _estimates() -> list[PoseEstimate]:
    rng = np.random.default_rng(0)
    return [
        PoseEstimate(1001, 3, 2, 0.75, make_T(random_rotation(rng), [1.5, -2.25, 310.0]), 0.42),
        PoseEstimate(1002, 0, 5, 1.0, make_T(random_rotation(rng), [0.0, 0.0, 1e3]), -1.0),
    ]


def test_round_trip(tmp_path: Path) -> None:
    ests = _estimates()
    path = tmp_path / "res_toolsight-test.csv"
    write_bop_csv(path, ests)
    back = read_bop_csv(path)
    assert len(back) == len(ests)
    for a, b in zip(ests, back, strict=True):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert a.score == b.score and a.time_s == b.time_s
        np.testing.assert_array_equal(a.T_cam_from_obj, b.T_cam_from_obj)  # repr is exact


def test_format_is_bop19() -> None:
    T = make_T(np.eye(3), [1.0, 2.0, 3.0])
    text = format_bop_csv([PoseEstimate(1, 2, 3, 0.5, T, 1.25)])
    lines = text.splitlines()
    assert lines[0] == BOP19_HEADER == "scene_id,im_id,obj_id,score,R,t,time"
    assert lines[1] == "1,2,3,0.5,1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0,1.0 2.0 3.0,1.25"


def test_row_major_rotation() -> None:
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    row = format_bop_csv([PoseEstimate(1, 1, 1, 1.0, make_T(R, [0, 0, 0]))]).splitlines()[1]
    assert row.split(",")[4] == "0.0 -1.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0"
    (back,) = parse_bop_csv(format_bop_csv([PoseEstimate(1, 1, 1, 1.0, make_T(R, [0, 0, 0]))]))
    np.testing.assert_array_equal(back.T_cam_from_obj[:3, :3], R)


def test_blank_lines_and_rounded_rotations_are_accepted() -> None:
    c, s = np.cos(0.3), np.sin(0.3)
    R = f"{c:.6f} {-s:.6f} 0 {s:.6f} {c:.6f} 0 0 0 1"
    text = f"{BOP19_HEADER}\n\n1,2,3,0.9,{R},1 2 3,-1\n\n"
    (e,) = parse_bop_csv(text)
    assert e.time_s == -1.0 and e.T_cam_from_obj[2, 3] == 3.0


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("1,2,3,0.9,1 0 0 0 1 0 0 0 1,1 2 3", "line 3: expected 7 comma-separated fields, got 6"),
        ("1,x,3,0.9,1 0 0 0 1 0 0 0 1,1 2 3,-1", "line 3: im_id must be an integer"),
        ("1,2,3,abc,1 0 0 0 1 0 0 0 1,1 2 3,-1", "line 3: score must be a number"),
        ("1,2,3,0.9,1 0 0 0 1 0 0 0,1 2 3,-1", "line 3: R needs 9 space-separated values, got 8"),
        ("1,2,3,0.9,1 0 0 0 1 0 0 0 1,1 2,-1", "line 3: t needs 3 space-separated values, got 2"),
        ("1,2,3,0.9,1 0 0 0 1 0 0 0 1,1 2 nan,-1", "line 3: t has a non-finite value"),
        ("1,2,3,0.9,2 0 0 0 1 0 0 0 1,1 2 3,-1", "line 3: R is not a rotation matrix"),
        ("1,2,3,0.9,-1 0 0 0 1 0 0 0 1,1 2 3,-1", "line 3: R is not a rotation matrix"),
        ("1,2,3,0.9,1 0 0 0 1 0 0 0 1,1 2 3,-2", "line 3: time must be >= 0 s or -1"),
    ],
)
def test_malformed_rows_name_the_line(row: str, message: str) -> None:
    good = "1,2,3,0.9,1 0 0 0 1 0 0 0 1,1 2 3,0.1"
    with pytest.raises(ValueError, match=f"^res.csv:{message.replace('line ', '')}"):
        parse_bop_csv(f"{BOP19_HEADER}\n{good}\n{row}\n", source="res.csv")


def test_missing_header(tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    path.write_text("1,2,3,0.9,1 0 0 0 1 0 0 0 1,1 2 3,0.1\n")
    with pytest.raises(ValueError, match=r"r\.csv:1: expected header"):
        read_bop_csv(path)
    with pytest.raises(ValueError, match="expected header"):
        parse_bop_csv("")


def test_pose_estimate_validation() -> None:
    with pytest.raises(ValueError, match=r"T_cam_from_obj must have shape \(4, 4\)"):
        PoseEstimate(1, 2, 3, 0.5, np.eye(3))
    with pytest.raises(ValueError, match="score must be finite"):
        PoseEstimate(1, 2, 3, float("nan"), np.eye(4))
