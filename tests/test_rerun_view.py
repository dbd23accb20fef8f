"""The 3D view (toolsight.rerun_view): what a recording holds, read back from the .rrd file with
rerun's own reader; `toolsight predict --rerun` end to end on a tiny synthetic dataset."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rr = pytest.importorskip("rerun")

from toolsight.rerun_view import (  # noqa: E402
    CameraFrame,
    PosedInstrument,
    RerunRecording,
    instance_labels,
)

ROOT = Path(__file__).resolve().parents[1]


def _read(path: Path) -> dict[str, dict[str, list[Any]]]:
    """entity path -> component column -> its values (rows of every chunk, in order)."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list[Any]]] = {}
    for chunk in RrdReader(path).stream():
        cols = out.setdefault(str(chunk.entity_path), {})
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name in ("log_time", "rerun.controls.RowId"):
                continue
            cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


def test_a_frame_set_holds_cameras_images_masks_poses_and_residuals(tmp_path: Path) -> None:
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    f = np.array([[0, 1, 2]])
    T_cam_from_world = np.eye(4)
    T_cam_from_world[:3, 3] = [5.0, -7.0, 500.0]
    K = np.array([[100, 0, 16], [0, 100, 12], [0, 0, 1.0]])
    mask = np.zeros((24, 32), bool)
    mask[5:10, 5:12] = True
    T_final = np.eye(4)
    T_final[:3, 3] = [1.0, 2.0, 3.0]
    path = tmp_path / "view.rrd"
    rec = RerunRecording(path, {7: (v, f)})
    rec.log_frame_set(
        0,
        [CameraFrame(3, K, T_cam_from_world, np.full((24, 32, 3), 9, np.uint8), {"awl": mask})],
        [PosedInstrument("awl", 7, "ok", T_final, np.eye(4), {3: 1.25}, 0.9)],
    )
    rec.close()
    got = _read(path)

    def first(entity: str, column: str) -> Any:
        return got[entity][column][0][0]  # row 0 of the entity, its first instance

    np.testing.assert_allclose(first("/world/cam3", "Transform3D:translation"), [-5, 7, -500])
    K_logged = np.reshape(first("/world/cam3/image", "Pinhole:image_from_camera"), (3, 3)).T
    np.testing.assert_allclose(K_logged, K)  # rerun stores the matrix column-major
    assert first("/world/cam3/image", "Pinhole:resolution") == [32, 24]
    seg = np.asarray(first("/world/cam3/image/masks", "SegmentationImage:buffer"), np.uint8)
    labels = seg.view(np.uint16).reshape(24, 32)
    assert set(np.unique(labels)) == {0, 1} and np.array_equal(labels == 1, mask)
    final = "/world/instruments/awl/final"
    np.testing.assert_allclose(first(final, "Transform3D:translation"), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(first(final + "/mesh", "Mesh3D:vertex_positions"), v[0])
    assert "/world/instruments/awl/coarse/mesh" in got
    assert first("/residuals/cam3/awl", "Scalars:scalars") == 1.25
    assert got["/world/cam3"]["frame_set"] == [0]
    assert first("/log", "TextLog:text") == "frame set 0: awl ok confidence 0.90"


def test_instance_labels_are_unique() -> None:
    assert instance_labels(["awl", "scalpel", "awl", "awl"]) == ["awl", "scalpel", "awl#2", "awl#3"]


def test_predict_writes_a_recording_of_every_sample(tmp_path: Path) -> None:
    from toolsight.data.synth import SynthConfig, generate_dataset

    root = tmp_path / "ds"
    cfg = SynthConfig(recordings=1, frames=2, width=160, height=120, seed=5, instruments=("awl",))
    generate_dataset(root, cfg)
    out = tmp_path / "run.rrd"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "toolsight.cli",
            "predict",
            "--dataset",
            str(root),
            "--out",
            str(tmp_path / "r.csv"),
        ]
        + ["--rerun", str(out), "--no-refine", "--quiet"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f"wrote the 3D view of 2 frame sets to {out}" in proc.stdout
    got = _read(out)
    cams = sorted(p for p in got if p.startswith("/world/cam") and p.count("/") == 2)
    assert cams == [f"/world/cam{c}" for c in range(len(cfg.cameras))]
    assert sorted(set(got["/world/cam0"]["frame_set"])) == [0, 1]
    assert any(p.endswith("/final/mesh") for p in got), sorted(got)
    assert any(p.endswith("/coarse/mesh") for p in got), sorted(got)
