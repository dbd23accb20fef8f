"""End-to-end CLI: synth -> predict (GT masks) -> eval, and user-facing errors."""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from toolsight.cli import main


def predict(dataset: Path, out: Path, *options: str) -> int:
    """The exit status of `toolsight predict --dataset DATASET --out OUT OPTIONS...`."""
    return main(["predict", "--dataset", str(dataset), "--out", str(out), *options])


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


@pytest.mark.slow
def test_predict_and_eval_with_gt_masks(dataset: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    csv = tmp_path / "res.csv"
    rc = predict(dataset, csv, "--cams", "0,1,2,3,4", "--masks", "gt")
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


@pytest.mark.slow
def test_predict_pipeline_writes_detections(dataset: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    dets = tmp_path / "dets.json"
    cache = str(tmp_path / "cache")
    options = ("--masks", "pipeline", "--detections-out", str(dets), "--template-cache", cache)
    rc = predict(dataset, tmp_path / "r.csv", *options)
    assert rc == 0
    assert json.loads(dets.read_text()), "the pipeline found nothing on a clean scene"
    report = tmp_path / "eval.json"
    rc = main(["eval", "--dataset", str(dataset), "--detections", str(dets), "--json", str(report)])
    assert rc == 0
    ap = json.loads(report.read_text())["detections"]["mask"]["ap"]
    assert 0.0 < ap <= 1.0
    assert list((tmp_path / "cache").iterdir()), "templates were not cached"


def test_detections_out_needs_pipeline_masks(dataset: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    options = ("--masks", "gt", "--limit", "1", "--detections-out", str(tmp_path / "d.json"))
    rc = predict(dataset, tmp_path / "r.csv", *options)
    assert rc == 2
    assert "--masks pipeline" in capsys.readouterr().err


def test_bad_synth_config_names_the_field(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(["synth", "--out", str(tmp_path / "d"), "--recordings", "0"])
    assert rc == 2
    assert "recordings" in capsys.readouterr().err


# --- overlays, poses JSON, plots, progress (issue 8) -----------------------------------------


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def _png_ok(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    img = cv2.imread(str(path))
    assert img is not None and img.std() > 5, path
    return img


@pytest.fixture(scope="module")
def predicted(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`predict --viz --viz-coarse --poses-json --quiet` once: out dir with r.csv, poses.json,
    viz/."""
    import sys

    out = tmp_path_factory.mktemp("predicted")
    tty, saved = _Tty(), sys.stderr
    sys.stderr = tty  # a terminal: only --quiet keeps the progress bars away
    try:
        viz, poses = str(out / "viz"), str(out / "poses.json")
        options = ("--viz", viz, "--viz-coarse", "--poses-json", poses, "--quiet")
        rc = predict(dataset, out / "r.csv", *options)
    finally:
        sys.stderr = saved
    assert rc == 0
    assert tty.getvalue() == ""
    return out


def test_predict_viz_and_poses_json(predicted: Path) -> None:
    csv, poses, viz = predicted / "r.csv", predicted / "poses.json", predicted / "viz"
    names = sorted(p.name for p in viz.iterdir())
    assert names == ["sample_000_000.png"] + [f"sample_000_000_cam{c}.png" for c in range(5)]
    mosaic = _png_ok(viz / "sample_000_000.png")
    assert mosaic.shape == (2 * 240, 3 * 320, 3)
    for c in range(5):
        assert _png_ok(viz / f"sample_000_000_cam{c}.png").shape == (240, 320, 3)
    doc = json.loads(poses.read_text())
    from toolsight.eval.bop_results import read_bop_csv
    from toolsight.export import T_from_quaternion_xyzw_m

    rows = {(e.scene_id, e.obj_id): e.T_cam_from_obj for e in read_bop_csv(csv)}
    (sample,) = doc["samples"]
    n = 0
    for inst in sample["instances"]:
        for cam, rec in inst["T_cam_from_obj"].items():
            scene_id = sample["images"][cam][0]
            T = T_from_quaternion_xyzw_m(rec["quaternion_xyzw"], rec["t_m"])
            assert np.allclose(T, rows[(scene_id, inst["obj_id"])], atol=1e-6)
            n += 1
    assert n == len(rows) > 0


def test_eval_several_results_with_labels_and_plots(
    dataset: Path, predicted: Path, tmp_path: Path
) -> None:
    a, b = predicted / "r.csv", tmp_path / "b.csv"
    lines = a.read_text().splitlines()
    b.write_text("\n".join(lines[:-3]) + "\n")  # the same poses, 3 rows fewer
    report, plots = tmp_path / "e.json", tmp_path / "plots"
    rc = main(
        [
            "eval",
            "--dataset",
            str(dataset),
            "--results",
            str(a),
            "--results",
            str(b),
            "--labels",
            "full,partial",
            "--json",
            str(report),
            "--plots",
            str(plots),
        ]
    )
    assert rc == 0
    conf = json.loads(report.read_text())["configurations"]
    assert set(conf) == {"full", "partial"}
    missing = {k: v["poses"]["overall"]["n_missing"] for k, v in conf.items()}
    assert missing == {"full": 0, "partial": 3}  # the labels follow the files
    assert sorted(p.name for p in plots.iterdir()) == ["add_cdf.png", "per_instrument.png"]
    for p in plots.iterdir():
        _png_ok(p)


def test_eval_label_count_must_match(dataset: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(["eval", "--dataset", str(dataset), "--results", "x.csv", "--labels", "a,b"])
    assert rc == 2
    assert "--labels" in capsys.readouterr().err


def test_progress_bars_only_on_a_terminal(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    from toolsight.cli.common import progress_bar

    tty = _Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    rc = predict(dataset, tmp_path / "r.csv")
    assert rc == 0
    assert "predict samples" in tty.getvalue()
    rc = main(["eval", "--dataset", str(dataset), "--results", str(tmp_path / "r.csv")])
    assert rc == 0 and "eval poses" in tty.getvalue()
    assert progress_bar("x", 3, quiet=True).disable  # --quiet, even on a terminal
    assert not progress_bar("x", 3).disable
    pipe = io.StringIO()  # not a terminal
    monkeypatch.setattr(sys, "stderr", pipe)
    assert progress_bar("x", 3).disable and not pipe.getvalue()


def test_demo_writes_overlays_poses_and_plots(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--frames", "1", "--width", "320", "--height", "240"])
    assert rc == 0
    overlays = sorted(p.name for p in (out / "overlays").iterdir())
    assert overlays[0] == "sample_000_000.png" and len(overlays) == 6
    for name in ("add_cdf.png", "per_instrument.png"):
        _png_ok(out / "plots" / name)
    assert json.loads((out / "poses.json").read_text())["samples"]
    assert "plots:" in capsys.readouterr().out


@pytest.fixture
def spawned(monkeypatch: pytest.MonkeyPatch) -> list[list[str]]:
    """The child processes the CLI would start (none is started), with `services` not
    importable (as in a console script's own path)."""
    import importlib.util

    from toolsight.cli import child

    find_spec = importlib.util.find_spec

    def no_services(name: str, package: str | None = None) -> object:
        return None if name == "services" else find_spec(name, package)

    commands: list[list[str]] = []
    monkeypatch.setattr(importlib.util, "find_spec", no_services)
    monkeypatch.setattr(child, "run_child", lambda cmd: commands.append(cmd) or 0)
    return commands


@pytest.mark.parametrize(
    "argv",
    [["serve", "--port-base", "auto"], ["demo", "--via-services"]],
    ids=["serve", "demo-via-services"],
)
def test_services_absent_is_a_clear_error(
    argv: list[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    spawned: list[list[str]],
) -> None:
    """A wheel install has no `services` package (neither importable nor in the current
    directory): nothing is spawned, exit code 2 and where the services do run from."""
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert spawned == []
    err = capsys.readouterr().err
    assert err.startswith(f"toolsight: error: toolsight {argv[0]}")
    assert "wheel does not ship" in err
    assert "scripts/setup.sh" in err and "docker-compose.yml" in err


def test_services_in_the_checkout_spawn_the_launcher(
    monkeypatch: pytest.MonkeyPatch, spawned: list[list[str]]
) -> None:
    """`.venv/bin/toolsight serve` in a source checkout: `services` is not importable in the
    console script (its first path entry is bin/), but `python -m services.launch` finds it
    in the current directory."""
    import sys

    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    assert main(["serve", "--port-base", "auto"]) == 0
    assert spawned == [[sys.executable, "-m", "services.launch", "--port-base", "auto"]]
