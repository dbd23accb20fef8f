"""End-to-end CLI: synth -> predict (GT masks) -> eval, and user-facing errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from toolsight.cli import main


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "ds"
    rc = main(
        [
            "synth",
            "--out",
            str(out),
            "--recordings",
            "1",
            "--frames",
            "1",
            "--width",
            "320",
            "--height",
            "240",
            "--seed",
            "5",
            "--instruments",
            "scalpel,retractor",
        ]
    )
    assert rc == 0
    return out


def test_synth_writes_a_readable_dataset(dataset: Path) -> None:
    assert (dataset / "models" / "models_info.json").exists()
    assert len(list((dataset / "test").iterdir())) == 5


def test_predict_and_eval_with_gt_masks(dataset: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    csv = tmp_path / "res.csv"
    rc = main(
        [
            "predict",
            "--dataset",
            str(dataset),
            "--cams",
            "0,1,2,3,4",
            "--masks",
            "gt",
            "--out",
            str(csv),
        ]
    )
    assert rc == 0
    lines = csv.read_text().strip().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert len(lines) > 1
    report = tmp_path / "eval.json"
    rc = main(["eval", "--dataset", str(dataset), "--results", str(csv), "--json", str(report)])
    assert rc == 0
    data = json.loads(report.read_text())
    overall = data["poses"]["overall"]
    # GT masks, 5 views, RGB-D: every target within 0.1 d
    assert overall["recall_add"] >= 0.99
    assert "ADD(-S)" in capsys.readouterr().out


def test_missing_dataset_is_a_clear_error(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(["eval", "--dataset", str(tmp_path / "nope"), "--results", "x.csv"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "toolsight: error:" in err and "nope" in err


def test_predict_pipeline_writes_detections(dataset: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    dets = tmp_path / "dets.json"
    rc = main(
        [
            "predict",
            "--dataset",
            str(dataset),
            "--masks",
            "pipeline",
            "--out",
            str(tmp_path / "r.csv"),
            "--detections-out",
            str(dets),
            "--template-cache",
            str(tmp_path / "cache"),
        ]
    )
    assert rc == 0
    assert json.loads(dets.read_text()), "the pipeline found nothing on a clean scene"
    report = tmp_path / "eval.json"
    rc = main(["eval", "--dataset", str(dataset), "--detections", str(dets), "--json", str(report)])
    assert rc == 0
    ap = json.loads(report.read_text())["detections"]["mask"]["ap"]
    assert 0.0 < ap <= 1.0
    assert list((tmp_path / "cache").iterdir()), "templates were not cached"


def test_detections_out_needs_pipeline_masks(dataset: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(
        [
            "predict",
            "--dataset",
            str(dataset),
            "--masks",
            "gt",
            "--limit",
            "1",
            "--out",
            str(tmp_path / "r.csv"),
            "--detections-out",
            str(tmp_path / "d.json"),
        ]
    )
    assert rc == 2
    assert "--masks pipeline" in capsys.readouterr().err


def test_bad_synth_config_names_the_field(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(["synth", "--out", str(tmp_path / "d"), "--recordings", "0"])
    assert rc == 2
    assert "recordings" in capsys.readouterr().err
