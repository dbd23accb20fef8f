"""`Detector`: `detect` is exactly `detect_view` per view followed by `associate_views` (the
service layer runs the two halves in different processes)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from toolsight.data.bop_reader import BopMultiViewDataset
from toolsight.data.frameset import FrameSet
from toolsight.data.synth import SynthConfig, generate_dataset
from toolsight.detection.pipeline import DetectionConfig, Detector
from toolsight.detection.templates import TemplateConfig
from toolsight.detection.types import Instance3D, Masklet
from toolsight.predict import load_dataset_instruments
from toolsight.render.base import Renderer


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[BopMultiViewDataset, FrameSet]:
    out = tmp_path_factory.mktemp("det") / "ds"
    generate_dataset(
        out,
        SynthConfig(
            recordings=1,
            frames=1,
            width=320,
            height=240,
            seed=11,
            instruments=["scalpel", "retractor", "forceps"],
        ),
    )
    ds = BopMultiViewDataset(out)
    (sample,) = ds.multiview_samples([0, 1, 2, 3, 4])
    return ds, ds.load_frameset(sample)


def _masklet_key(m: Masklet) -> tuple[object, ...]:
    return (
        m.cam_id,
        m.bbox_xywh,
        round(m.score, 9),
        tuple(sorted((k, round(v, 9)) for k, v in m.class_scores.items())),
        None
        if m.class_evidence is None
        else tuple(sorted((k, round(v, 9)) for k, v in m.class_evidence.items())),
        int(m.mask.sum()),
        hash(np.packbits(m.mask).tobytes()),
    )


def _instance_key(inst: Instance3D) -> tuple[object, ...]:
    return (
        inst.obj_id,
        tuple(np.round(inst.center_world, 6)),
        round(inst.score, 9),
        tuple((c, _masklet_key(m)) for c, m in sorted(inst.masklets.items())),
    )


def _config(n_views: int, **fields: Any) -> DetectionConfig:
    """The detection settings with `n_views` templates per instrument."""
    return DetectionConfig(templates=replace(TemplateConfig(), n_views=n_views), **fields)


def _detector(ds: BopMultiViewDataset, renderer: Renderer, cfg: DetectionConfig) -> Detector:
    """A detector of the dataset's instruments."""
    return Detector(load_dataset_instruments(ds), renderer, cfg)


@pytest.mark.parametrize("use_depth", [True, False])
def test_detect_equals_detect_view_then_associate_views(
    scene: tuple[BopMultiViewDataset, FrameSet], renderer, use_depth: bool
) -> None:
    ds, fs = scene
    assert all(v.depth is not None for v in fs.views)
    det = _detector(ds, renderer, _config(42, use_depth=use_depth))
    out = det.detect(fs)
    scored = {v.cam_id: det.detect_view(v) for v in fs.views}
    instances = det.associate_views(scored, fs)
    assert set(out.masklets) == set(scored) == set(fs.cam_ids)
    for cam in scored:
        assert [_masklet_key(m) for m in out.masklets[cam]] == [
            _masklet_key(m) for m in scored[cam]
        ]
    assert sum(len(v) for v in scored.values()) > 0
    assert len(instances) > 0
    assert [_instance_key(i) for i in out.instances] == [_instance_key(i) for i in instances]
    assert set(out.timings_s) == {"proposals", "scoring", "association", "total"}


def test_detect_view_without_depth_equals_an_rgb_only_view(
    scene: tuple[BopMultiViewDataset, FrameSet], renderer
) -> None:
    ds, fs = scene
    det = _detector(ds, renderer, _config(42, use_depth=False))
    view = fs.views[0]
    rgb_only = fs.without_depth().views[0]
    assert [_masklet_key(m) for m in det.detect_view(view)] == [
        _masklet_key(m) for m in det.detect_view(rgb_only)
    ]
    assert view.depth is not None  # the input view is not modified


def test_associate_views_rejects_unknown_cameras(
    scene: tuple[BopMultiViewDataset, FrameSet], renderer
) -> None:
    ds, fs = scene
    det = _detector(ds, renderer, _config(12))
    with pytest.raises(ValueError, match="cam_id 99"):
        det.associate_views({99: []}, fs)


def test_onnx_stand_ins_run_through_the_same_detector_code_path(
    scene: tuple[BopMultiViewDataset, FrameSet], renderer, tmp_path
) -> None:
    """SAM2 proposals + DINOv2 descriptors from stand-in ONNX files in a models directory go
    through `Detector` (templates, CNOS scoring, association) exactly like the classical
    backends; a missing file names the file and the tensors expected."""
    from toolsight.detection.descriptors.dinov2 import Dinov2Descriptor
    from toolsight.detection.proposals.sam2 import Sam2Proposer
    from toolsight.models.onnx_session import ModelFileError
    from toolsight.models.sam2 import Sam2Config
    from toolsight.models.standins import write_dinov2_standin, write_sam2_standins

    models = tmp_path / "models"
    write_sam2_standins(models / "sam2", "samexporter")
    write_dinov2_standin(models / "dinov2", "torchhub")
    ds, fs = scene
    cfg = DetectionConfig(
        proposer="sam2",
        descriptor="dinov2",
        backend_kwargs={
            "sam2": {"models_dir": models, "config": Sam2Config(points_per_side=8)},
            "dinov2": {"models_dir": models},
        },
        templates=replace(TemplateConfig(), n_views=12, crop_size=64),
    )
    instruments = load_dataset_instruments(ds)
    det = Detector(instruments, renderer, cfg, cache_dir=tmp_path / "cache")
    assert isinstance(det.proposer, Sam2Proposer)
    assert isinstance(det.descriptor, Dinov2Descriptor)
    assert det.bank.descriptor_name == "dinov2"
    out = det.detect(fs)
    n = sum(len(v) for v in out.masklets.values())
    assert n > 0
    for ms in out.masklets.values():
        for m in ms:
            assert set(m.class_scores) == {ins.obj_id for ins in instruments}
    scored = {v.cam_id: det.detect_view(v) for v in fs.views}
    assert [_instance_key(i) for i in det.associate_views(scored, fs)] == [
        _instance_key(i) for i in out.instances
    ]
    # ONNX Runtime sessions cannot go to worker processes: said at construction, by name
    with pytest.raises(ValueError, match="'sam2' backend cannot.*view_processes=1"):
        Detector(
            instruments, renderer, replace(cfg, view_processes=2), cache_dir=tmp_path / "cache"
        )
    for p in (models / "dinov2").glob("*.onnx"):
        p.unlink()
    with pytest.raises(ModelFileError) as e:
        Detector(instruments, renderer, cfg)
    msg = str(e.value)
    assert "dinov2*.onnx" in msg and "input: float32 [B, 3, 224, 224]" in msg


def test_detect_in_worker_processes_equals_sequential_detect(
    scene: tuple[BopMultiViewDataset, FrameSet], renderer
) -> None:
    ds, fs = scene
    cfg = _config(42)
    seq = _detector(ds, renderer, cfg)
    par = _detector(ds, renderer, replace(cfg, view_processes=2))
    try:
        a = seq.detect(fs)
        assert sum(len(v) for v in a.masklets.values()) > 0
        for _ in range(2):  # the pool is reused
            b = par.detect(fs)
            assert list(b.masklets) == list(a.masklets) == fs.cam_ids
            for cam in a.masklets:
                assert [_masklet_key(m) for m in b.masklets[cam]] == [
                    _masklet_key(m) for m in a.masklets[cam]
                ]
            assert [_instance_key(i) for i in b.instances] == [
                _instance_key(i) for i in a.instances
            ]
        assert par._pool is not None
        assert len(par.worker_pids()) == 1
    finally:
        par.close()
    assert par._pool is None
    with pytest.raises(ValueError, match="view_processes"):
        DetectionConfig(view_processes=0)
