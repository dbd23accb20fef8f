"""`sam2` proposal backend: SAM2 automatic mask generation through ONNX Runtime.

The registry (`toolsight.detection.proposals.create_proposer("sam2", **kwargs)`) imports this
module lazily and calls `Sam2Proposer(**kwargs)`. The model files come from a local models
directory (see `toolsight.models.sam2` for accepted names and formats).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from toolsight.data.frameset import View
from toolsight.detection.types import Masklet
from toolsight.models.sam2 import Sam2AutomaticMaskGenerator, Sam2Config, Sam2Model

if TYPE_CHECKING:
    from typing import Unpack  # annotations only (Python 3.11+)

    from toolsight.models.onnx_session import RuntimeOptions


class Sam2Proposer:
    """Class-agnostic masklets from SAM2 AMG (32x32 grid, IoU 0.8, stability 0.95, NMS 0.7 by
    default; see `Sam2Config`).

    Args:
        models_dir: directory with the encoder / decoder ONNX files (or a `sam2/` subfolder).
        config: AMG settings (default: SAM2's defaults, as in the paper).
        encoder_path, decoder_path: explicit files instead of the directory search.
        min_area_px: drop masks with fewer pixels (after AMG; 0 keeps all).
        **runtime: ONNX Runtime `providers` (None/"cpu", "cuda", "auto" or a list) and
            `threads` (intra-op), passed to `Sam2Model`.
    Raises:
        ModelFileError / ModelContractError (from `toolsight.models.onnx_session`) when the
        files are missing or have other tensors; OnnxRuntimeUnavailableError without
        onnxruntime.
    """

    name = "sam2"

    def __init__(
        self,
        models_dir: str | Path | None = None,
        config: Sam2Config | None = None,
        *,
        encoder_path: str | Path | None = None,
        decoder_path: str | Path | None = None,
        min_area_px: int = 0,
        **runtime: Unpack[RuntimeOptions],
    ) -> None:
        if config is not None and not isinstance(config, Sam2Config):
            raise ValueError(f"config must be a Sam2Config, got {type(config).__name__}")
        if int(min_area_px) < 0:
            raise ValueError(f"min_area_px must be >= 0, got {min_area_px}")
        self.config = config or Sam2Config()
        self.min_area_px = int(min_area_px)
        self.model = Sam2Model(
            models_dir, encoder_path=encoder_path, decoder_path=decoder_path, **runtime
        )
        self._amg = Sam2AutomaticMaskGenerator(self.model, self.config)

    def propose(self, view: View) -> list[Masklet]:
        """Masklets of one view, by descending score (= SAM2's predicted IoU, clipped to
        [0, 1]); masks are full-size (H, W) bool."""
        rgb = np.asarray(view.rgb)
        out: list[Masklet] = []
        for m in self._amg.generate(rgb):
            if m.area < max(self.min_area_px, 1):
                continue
            score = float(np.clip(m.predicted_iou, 0.0, 1.0))
            out.append(Masklet.from_mask(view.cam_id, m.mask, score))
        out.sort(key=lambda k: -k.score)
        return out


__all__ = ["Sam2Proposer"]
