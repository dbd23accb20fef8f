"""`dinov2` descriptor backend: the DINOv2 CLS token of a masked crop (CNOS).

The registry (`create_descriptor("dinov2", **kwargs)`) imports this module lazily and calls
`DinoV2Descriptor(**kwargs)` (an alias of `Dinov2Descriptor`). Model files come from a local
models directory or an explicit `model_path` (see `toolsight.models.dinov2`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from toolsight.detection.descriptors.base import MaskedCrop
from toolsight.models.dinov2 import Dinov2Model, Dinov2Preprocess, preprocess

if TYPE_CHECKING:
    from typing import Unpack  # annotations only (Python 3.11+)

    from toolsight.models.onnx_session import RuntimeOptions

#: Bump when the preprocessing changes for the same settings and weights.
_ALGORITHM_VERSION = "1"


class Dinov2Descriptor:
    """DINOv2 CLS tokens of `MaskedCrop`s, L2-normalised (cosine similarity = dot product).

    Each crop's pixels outside its mask are zeroed (CNOS), then the crop goes through DINOv2's
    evaluation transform (short edge 256 bicubic, centre crop 224, ImageNet mean/std; see
    `Dinov2Preprocess`). `MaskedCrop.mm_per_px` is not used (DINOv2 has no metric cue).

    Args:
        models_dir: directory with the DINOv2 ONNX file (`dinov2*.onnx` or `dinov2/model.onnx`).
        model_path: explicit file instead of the directory search.
        batch_size: crops per forward pass.
        settings: preprocessing settings.
        **runtime: ONNX Runtime `providers` (None/"cpu", "cuda", "auto" or a list) and
            `threads` (intra-op), passed to `Dinov2Model`.
    Attributes:
        name: "dinov2".
        version: changes with the model file's content and the preprocessing settings (part of
            the template cache key).
        dim: descriptor length D (None until known for files with a symbolic output size).
    """

    name = "dinov2"

    def __init__(
        self,
        models_dir: str | Path | None = None,
        *,
        model_path: str | Path | None = None,
        batch_size: int = 16,
        settings: Dinov2Preprocess | None = None,
        **runtime: Unpack[RuntimeOptions],
    ) -> None:
        self.settings = settings or Dinov2Preprocess()
        self.model = Dinov2Model(
            models_dir,
            model_path=model_path,
            batch_size=batch_size,
            image_size=self.settings.crop,
            **runtime,
        )
        s = self.settings
        self.version = (
            f"dinov2-{_ALGORITHM_VERSION}-{self.model.route}-{self.model.onnx.fingerprint()[:16]}"
            f"-r{s.resize_short}-c{s.crop}-m{int(s.mask_background)}"
        )
        self.dim: int | None = self.model.dim

    def describe(self, crops: Sequence[MaskedCrop]) -> np.ndarray:
        """(N, D) float32, rows L2-normalised; an all-zero row for a crop with an empty mask."""
        items = list(crops)
        for i, c in enumerate(items):
            if not isinstance(c, MaskedCrop):
                raise ValueError(f"crops[{i}] must be a MaskedCrop, got {type(c).__name__}")
        todo = [i for i, c in enumerate(items) if c.mask.any()]
        batch = []
        for i in todo:
            c = items[i]
            rgb = (
                np.where(c.mask[..., None], c.rgb, 0).astype(np.uint8)
                if (self.settings.mask_background)
                else c.rgb
            )
            batch.append(preprocess(rgb, self.settings))
        if batch:
            emb = self.model.embed(np.stack(batch))
            dim = emb.shape[1]
        else:
            emb = np.zeros((0, self.dim or 0), np.float32)
            dim = self.dim or 0
        self.dim = dim
        out = np.zeros((len(items), dim), np.float32)
        if todo:
            norms = np.linalg.norm(emb, axis=1, keepdims=True)
            out[todo] = emb / np.maximum(norms, 1e-12)
        return out


#: The name the descriptor registry imports.
DinoV2Descriptor = Dinov2Descriptor

__all__ = ["DinoV2Descriptor", "Dinov2Descriptor"]
