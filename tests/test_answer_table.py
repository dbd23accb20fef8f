"""The printed answers table shared by the in-process and the services demo."""

from __future__ import annotations

import numpy as np

from toolsight.answer_table import AnswerRow, answer_table_lines, rotation_angle_deg
from toolsight.geometry.se3 import make_T, rotation_exp


def test_rows_then_the_instruments_not_in_view() -> None:
    T = make_T(rotation_exp(np.array([0.0, 0.0, np.pi / 2])), np.array([1.0, -2.5, 300.0]))
    lines = answer_table_lines(
        [AnswerRow("scalpel", T, 5, 0.934, 0.8), AnswerRow("awl", T, 2, 0.5, None, "tracked")],
        {"rejected": ["forceps"], "absent": ["drill", "curette"], "other": []},
    )
    assert "confidence" in lines[0] and "residual px" in lines[0]
    first = lines[1].split()
    assert first == ["scalpel", "ok", "1.0", "-2.5", "300.0", "90.0", "5", "0.80", "0.93"]
    assert lines[2].split()[-3:] == ["n/a", "0.50", "tracked"]
    assert lines[3].strip() == "not in view: 3 (absent 2: drill, curette; rejected 1: forceps)"
    assert answer_table_lines([], {}) == lines[:1]


def test_rotation_angle_of_a_nan_pose_is_nan() -> None:
    assert np.isnan(rotation_angle_deg(np.full((4, 4), np.nan)))
    assert rotation_angle_deg(np.eye(4)) == 0.0
