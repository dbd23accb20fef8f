"""`toolsight synth --real-rig`, `toolsight calibrate` and `predict --self-calibrate` end to end
on a tiny real-rig dataset; bad options are clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from toolsight.cli import main


@pytest.fixture(scope="module")
def real_rig(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cal") / "rr"
    rc = main(
        [
            "synth", "--out", str(out), "--recordings", "1", "--frames", "3", "--width", "640",
            "--height", "480", "--seed", "41", "--instruments", "drill,forceps,retractor",
            "--real-rig", "--quiet",
        ]
    )  # fmt: skip
    assert rc == 0 and (out / "real_rig.json").is_file()
    return out


@pytest.mark.slow
def test_calibrate_prints_corrections_and_errors(real_rig: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    js = tmp_path / "cal.json"
    rc = main(["calibrate", "--dataset", str(real_rig), "--json", str(js), "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "recording 0:" in out and "cam 4:" in out and "vs injected" in out
    data = json.loads(js.read_text())
    cams = data["recordings"]["0"]["cameras"]
    assert [c["cam_id"] for c in cams] == [0, 1, 2, 3, 4]
    for c in cams:
        assert {"angle_deg", "translation_mm", "residual_px_before", "error_deg"} <= set(c)


@pytest.mark.slow
def test_predict_self_calibrate_writes_poses(real_rig: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    csv = tmp_path / "r.csv"
    poses = tmp_path / "poses.json"
    rc = main(
        [
            "predict", "--dataset", str(real_rig), "--out", str(csv), "--self-calibrate",
            "--poses-json", str(poses), "--quiet",
        ]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0 and "recording 0:" in out and csv.read_text().count("\n") > 1
    doc = json.loads(poses.read_text())
    checks = doc["samples"][0]["calibration_check"]
    assert [c["cam_id"] for c in checks] == [0, 1, 2, 3, 4]
    cal = doc["calibrations"]["0"]["cameras"]
    assert [c["cam_id"] for c in cal] == [0, 1, 2, 3, 4]


def test_bad_real_rig_option_is_a_clear_error(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(["synth", "--out", str(tmp_path / "d"), "--real-rig", "--sync-offset-us", "9000"])
    assert rc != 0
    assert "sync_offset_us" in capsys.readouterr().err
