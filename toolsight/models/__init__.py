"""ONNX Runtime adapters for user-provided foundation-model files (SAM2, DINOv2, FoundationPose).

Weights are never downloaded: users put the exported ONNX files in a local models directory
(see docs/models.md and the README). Importing this package does not import onnxruntime;
the adapters in `sam2`, `dinov2` and `foundationpose` do so lazily when a model is loaded.
`standins` writes tiny ONNX files with the same contracts for tests and demos.
"""

from toolsight.models.onnx_session import (
    ModelContractError,
    ModelError,
    ModelFileError,
    OnnxRuntimeUnavailableError,
)

__all__ = ["ModelContractError", "ModelError", "ModelFileError", "OnnxRuntimeUnavailableError"]
