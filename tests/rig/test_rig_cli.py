"""`toolsight rig import|show` and `predict --rig` / the dataset's rig override."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from toolsight.cli import main
from toolsight.cli.rig import RIG_FORMATS
from toolsight.data.bop import BopMultiViewDataset, BopMultiViewWriter, DatasetError
from toolsight.geometry.camera import Camera
from toolsight.rig import FORMATS, Rig, read_rig, write_rig

CHAIN = {
    "cam0": {
        "camera_model": "pinhole",
        "intrinsics": [400.0, 401.0, 319.5, 239.5],
        "distortion_model": "none",
        "resolution": [640, 480],
    },
    "cam1": {
        "camera_model": "pinhole",
        "intrinsics": [410.0, 411.0, 320.5, 240.5],
        "distortion_model": "radtan",
        "distortion_coeffs": [0.01, 0.0, 0.0, 0.0],
        "resolution": [640, 480],
        "T_cn_cnm1": [[1, 0, 0, -0.2], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    },
}


def test_formats_listed_once() -> None:
    assert tuple(FORMATS) == RIG_FORMATS


def test_import_and_show(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    chain = tmp_path / "camchain.yaml"
    chain.write_text(yaml.safe_dump(CHAIN))
    out = tmp_path / "rig.json"
    rc = main(
        [
            "rig",
            "import",
            "--format",
            "kalibr",
            str(chain),
            "--cam-ids",
            "3,7",
            "--world-cam",
            "7",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    assert "wrote 2 cameras (3, 7)" in capsys.readouterr().out
    rig = read_rig(out)
    np.testing.assert_allclose(rig.cameras[7].T_cam_from_world, np.eye(4))
    np.testing.assert_allclose(rig.cameras[3].center_world, [-200.0, 0.0, 0.0])
    assert main(["rig", "show", str(out)]) == 0
    text = capsys.readouterr().out
    assert "baselines: 200.0 to 200.0 mm" in text and "cam1" in text
    assert main(["rig", "show", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [c["cam_id"] for c in doc["cameras"]] == [3, 7]
    assert set(doc["cameras"][0]) >= {"cam_id", "K", "dist", "width", "height", "T_cam_from_world"}


def test_import_errors_are_cli_messages(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(["rig", "import", "--format", "colmap", str(tmp_path), "--out", "r.json"])
    assert rc == 2
    assert "give --units" in capsys.readouterr().err
    rc = main(
        ["rig", "import", "--format", "colmap", str(tmp_path), "--units", "m", "--out", "r.json"]
    )
    assert rc == 2
    assert "cameras.txt: file not found" in capsys.readouterr().err
    bad = tmp_path / "c.yaml"
    bad.write_text("cam0: [1, 2\n")
    assert main(["rig", "import", "--format", "kalibr", str(bad), "--out", "r.json"]) == 2
    assert "not valid YAML" in capsys.readouterr().err
    assert main(["rig", "show", str(tmp_path / "none.json")]) == 2
    assert "rig file not found" in capsys.readouterr().err


def _dataset(root: Path) -> dict[int, Camera]:
    K = np.array([[50.0, 0, 7.5], [0, 50.0, 5.5], [0, 0, 1]])
    cams = {}
    w = BopMultiViewWriter(root, workers=0)
    for c in (0, 1):
        T = np.eye(4)
        T[0, 3] = 100.0 * c
        cams[c] = Camera(K, 16, 12, T)
        for im in (0, 1):
            w.add_image(c, im, cams[c], np.zeros((12, 16, 3), np.uint8), None, 1000 * im + c)
    w.finish()
    return cams


def test_dataset_rig_override(tmp_path: Path) -> None:
    written = _dataset(tmp_path / "ds")
    K2 = np.array([[60.0, 0, 8.0], [0, 61.0, 6.0], [0, 0, 1]])
    T2 = np.eye(4)
    T2[1, 3] = -30.0
    rig = {0: written[0], 1: Camera(K2, 16, 12, T2, np.array([0.01, 0, 0, 0]))}
    ds = BopMultiViewDataset(tmp_path / "ds", rig=rig)
    for im in (0, 1):
        cam = ds.camera(1, im)
        np.testing.assert_array_equal(cam.K, K2)
        np.testing.assert_array_equal(cam.T_cam_from_world, T2)
        np.testing.assert_array_equal(cam.dist, [0.01, 0, 0, 0])
    np.testing.assert_array_equal(BopMultiViewDataset(tmp_path / "ds").camera(1, 0).K, written[1].K)
    with pytest.raises(DatasetError, match=r"cameras \[1\] .* are not in the rig"):
        BopMultiViewDataset(tmp_path / "ds", rig={0: written[0]})
    small = {0: written[0], 1: Camera(K2, 8, 6, T2)}
    with pytest.raises(DatasetError, match="rig camera 1 is 8x6, but scene 1 image 0 is 16x12"):
        BopMultiViewDataset(tmp_path / "ds", rig=small).camera(1, 0)


@pytest.mark.parametrize("command", ["track", "predict"])
def test_cli_rig_option_reaches_the_dataset(command: str, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """`COMMAND --rig` fails with the reader's message before any work: with a rig that lacks
    a camera of the split and with a rig file that does not exist."""
    written = _dataset(tmp_path / "ds")
    rig = write_rig(tmp_path / "rig.json", Rig({0: written[0]}))
    ds, out = str(tmp_path / "ds"), str(tmp_path / "r.csv")
    for rig_file, message in ((rig, "cameras [1]"), (tmp_path / "x.json", "rig file not found")):
        assert main([command, "--dataset", ds, "--rig", str(rig_file), "--out", out]) == 2
        assert message in capsys.readouterr().err
