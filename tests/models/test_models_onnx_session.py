"""Strict ONNX loading: missing files, mismatching files, providers, lazy onnxruntime."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from toolsight.models.dinov2 import Dinov2Model
from toolsight.models.onnx_session import (
    CPU,
    ModelContractError,
    ModelError,
    ModelFileError,
    OnnxRuntimeUnavailableError,
    TensorSpec,
    find_model_file,
    import_onnxruntime,
    load_session,
    resolve_providers,
)
from toolsight.models.sam2 import Sam2Model
from toolsight.models.standins import (
    SAM2_SAMEXPORTER_FILES,
    write_dinov2_standin,
    write_sam2_standins,
)


def test_missing_sam2_files_name_the_file_the_directory_and_the_tensors(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError) as ei:
        Sam2Model(tmp_path)
    msg = str(ei.value)
    assert "SAM2 image encoder" in msg
    assert "*encoder*.onnx" in msg
    assert str(tmp_path) in msg
    assert "image: float32 [1, 3, 1024, 1024]" in msg
    assert "high_res_feats_0: float32 [1, 32, 256, 256]" in msg
    assert isinstance(ei.value, FileNotFoundError)


def test_missing_explicit_file_names_it(tmp_path: Path) -> None:
    missing = tmp_path / "nope.onnx"
    with pytest.raises(ModelFileError, match="nope.onnx") as ei:
        load_session(
            missing,
            {"input": ("float32", ("B", 3, 224, 224))},
            {"output": ("float32", ("B", 384))},
            models_dir=tmp_path,
            what="DINOv2",
        )
    assert "input: float32 [B, 3, 224, 224]" in str(ei.value)
    assert f"models directory {tmp_path}" in str(ei.value)


def test_dinov2_file_where_the_sam2_encoder_is_expected(tmp_path: Path) -> None:
    write_sam2_standins(tmp_path / "src")
    shutil.copy(tmp_path / "src" / SAM2_SAMEXPORTER_FILES[1], tmp_path / SAM2_SAMEXPORTER_FILES[1])
    dino = write_dinov2_standin(tmp_path / "src")
    bad = tmp_path / SAM2_SAMEXPORTER_FILES[0]
    shutil.copy(dino, bad)
    with pytest.raises(ModelContractError) as ei:
        Sam2Model(tmp_path)
    msg = str(ei.value)
    assert str(bad) in msg
    assert "found:" in msg and "input: float32 [batch, 3, 224, 224]" in msg
    assert "output: float32 [batch, 384]" in msg
    assert "expected:" in msg and "image: float32 [1, 3, 1024, 1024]" in msg
    assert "missing input 'image'" in msg
    assert isinstance(ei.value, ValueError)


def test_wrong_input_shape_is_reported_with_the_axis(tmp_path: Path) -> None:
    write_dinov2_standin(tmp_path, "torchhub", image_size=112)
    with pytest.raises(ModelContractError) as ei:
        Dinov2Model(tmp_path)
    msg = str(ei.value)
    assert "dinov2_vits14.onnx" in msg
    assert "input: float32 [batch, 3, 112, 112]" in msg
    assert "input 'input' axis 2 is 112, expected 224" in msg


def test_garbage_file_is_a_contract_error(tmp_path: Path) -> None:
    p = tmp_path / "dinov2_vits14.onnx"
    p.write_bytes(b"not an onnx file")
    with pytest.raises(ModelContractError, match="not a loadable ONNX model"):
        Dinov2Model(tmp_path)


def test_load_session_accepts_tuples_and_runs(tmp_path: Path) -> None:
    p = write_dinov2_standin(tmp_path)
    m = load_session(
        p, {"input": ("float32", ("B", 3, 224, 224))}, {"output": TensorSpec("float32", ("B", 384))}
    )
    assert m.providers[0] == CPU
    assert m.inputs["input"].shape == ("batch", 3, 224, 224)
    out = m.run({"input": np.zeros((2, 3, 224, 224), np.float32)})
    assert out["output"].shape == (2, 384)
    with pytest.raises(ModelContractError, match="dtype float32, expected int32"):
        load_session(p, {"input": ("int32", ("B", 3, 224, 224))}, {"output": ("float32", (1,))})


def test_ambiguous_directory_lists_the_candidates(tmp_path: Path) -> None:
    (tmp_path / "a.encoder.onnx").write_bytes(b"")
    (tmp_path / "b.encoder.onnx").write_bytes(b"")
    with pytest.raises(ModelFileError, match="a.encoder.onnx") as ei:
        find_model_file(tmp_path, ["*encoder*.onnx"], what="SAM2 image encoder", expected="x")
    assert "b.encoder.onnx" in str(ei.value) and "explicitly" in str(ei.value)


def test_files_in_a_component_subfolder_are_found(tmp_path: Path) -> None:
    write_sam2_standins(tmp_path / "sam2")
    m = Sam2Model(tmp_path)
    assert m.format == "samexporter"
    assert m.encoder.path.parent.name == "sam2"


def test_providers() -> None:
    ort = import_onnxruntime()
    assert resolve_providers(None) == [CPU]
    assert resolve_providers("cpu") == [CPU]
    has_cuda = "CUDAExecutionProvider" in ort.get_available_providers()
    assert resolve_providers("auto")[-1] == CPU
    assert (resolve_providers("auto")[0] == "CUDAExecutionProvider") == has_cuda
    if not has_cuda:
        with pytest.raises(ModelError, match="onnxruntime-gpu"):
            resolve_providers("cuda")
    with pytest.raises(ValueError, match="providers must be"):
        resolve_providers("gpu")
    with pytest.raises(ModelError, match="not available"):
        resolve_providers(["NoSuchExecutionProvider"])


def test_missing_onnxruntime_gives_the_install_command(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(OnnxRuntimeUnavailableError, match=r"pip install 'toolsight\[onnx\]'"):
        import_onnxruntime()
    assert issubclass(OnnxRuntimeUnavailableError, ImportError)
