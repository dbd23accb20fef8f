"""DINOv2 CLS-token embeddings on ONNX Runtime (CNOS descriptors, docs/architecture.md step 3).

Two export routes are accepted, told apart by tensor names at load time:

- torch.hub (`torch.onnx.export` of `dinov2_vits14`): `input` [B,3,224,224] -> `output` [B,D]
  (the normed CLS token; D = 384 for ViT-S/14, 768 / 1024 / 1536 for B / L / g).
- HF optimum (`facebook/dinov2-small`): `pixel_values` [B,3,H,W] -> `last_hidden_state`
  [B,1+(H/14)(W/14),D]; the CLS token is index 0 (after the final layer norm, as torch.hub's).

File discovery in a models directory (or its `dinov2/` subfolder): the one file matching
`dinov2*.onnx`, else `dinov2/model.onnx` (optimum's default name); or pass `model_path=`.

Preprocessing (DINOv2's evaluation transform): RGB, short edge resized to 256 (bicubic),
centre crop 224, /255, ImageNet mean/std, CHW. CNOS describes a masked square crop of the
proposal: pixels outside the mask are zeroed before preprocessing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from toolsight.models.onnx_session import (
    Contract,
    OnnxModel,
    TensorSpec,
    describe_contracts,
    find_model_file,
    load_session_any,
)

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
PATCH = 14


def contracts(image_size: int = 224) -> dict[str, Contract]:
    """Accepted exports for `image_size` x `image_size` inputs (the torch.hub export fixes
    the size; the HF export accepts any multiple of 14)."""
    return {
        "torchhub": (
            {"input": TensorSpec("float32", ("B", 3, image_size, image_size))},
            {"output": TensorSpec("float32", ("B", "D"))},
        ),
        "hf": (
            {"pixel_values": TensorSpec("float32", ("B", 3, "H", "W"))},
            {"last_hidden_state": TensorSpec("float32", ("B", "1+N", "D"))},
        ),
    }


PATTERNS = ("dinov2*.onnx", "model.onnx")


@dataclass(frozen=True)
class Dinov2Preprocess:
    """Preprocessing settings.

    Attributes:
        resize_short: short edge after resizing (bicubic), pixels.
        crop: side of the centre crop, pixels (a multiple of 14).
        mask_background: zero the pixels outside the mask (CNOS).
    """

    resize_short: int = 256
    crop: int = 224
    mask_background: bool = True

    def __post_init__(self) -> None:
        if self.crop < PATCH or self.crop % PATCH:
            raise ValueError(f"crop must be a positive multiple of {PATCH}, got {self.crop}")
        if self.resize_short < self.crop:
            raise ValueError(f"resize_short ({self.resize_short}) must be >= crop ({self.crop})")


def preprocess(rgb: np.ndarray, settings: Dinov2Preprocess | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, crop, crop) float32 normalised (see the module docstring)."""
    s = settings or Dinov2Preprocess()
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    short, long_ = (h, w) if h <= w else (w, h)
    new_long = int(s.resize_short * long_ / short)  # torchvision Resize(int) rounding
    size = (new_long, s.resize_short) if h <= w else (s.resize_short, new_long)  # (W, H)
    r = np.asarray(Image.fromarray(img).resize(size, Image.Resampling.BICUBIC))
    rh, rw = r.shape[:2]
    top = int(round((rh - s.crop) / 2.0))
    left = int(round((rw - s.crop) / 2.0))
    c = r[top : top + s.crop, left : left + s.crop].astype(np.float32)
    x = (c / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def masked_square_crop(
    rgb: np.ndarray, mask: np.ndarray, margin: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Square window around a mask's bbox (side = longer bbox side x (1 + 2 margin)), zero
    padded outside the image, background zeroed. rgb (H, W, 3) uint8, mask (H, W) bool ->
    (crop rgb (S, S, 3) uint8, crop mask (S, S) bool)."""
    m = np.asarray(mask, dtype=bool)
    img = np.asarray(rgb)
    if m.shape != img.shape[:2]:
        raise ValueError(f"mask must have shape {img.shape[:2]}, got {m.shape}")
    ys, xs = np.nonzero(m)
    if xs.size == 0:
        raise ValueError("mask is empty")
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(int(np.ceil(max(x1 - x0, y1 - y0) * (1.0 + 2.0 * margin))), 1)
    left = int(np.floor((x0 + x1) / 2.0 - side / 2.0))
    top = int(np.floor((y0 + y1) / 2.0 - side / 2.0))
    out = np.zeros((side, side, 3), np.uint8)
    out_m = np.zeros((side, side), bool)
    h, w = m.shape
    sx0, sy0 = max(left, 0), max(top, 0)
    sx1, sy1 = min(left + side, w), min(top + side, h)
    out[sy0 - top : sy1 - top, sx0 - left : sx1 - left] = img[sy0:sy1, sx0:sx1]
    out_m[sy0 - top : sy1 - top, sx0 - left : sx1 - left] = m[sy0:sy1, sx0:sx1]
    out[~out_m] = 0
    return out, out_m


class Dinov2Model:
    """A DINOv2 ONNX export (either route).

    Args:
        models_dir: directory holding the file (see the module docstring for names).
        model_path: explicit file (overrides the directory search).
        image_size: side of the preprocessed images (224; the torch.hub export must have
            exactly this input size).
        providers: ONNX Runtime providers (None/"cpu", "cuda", "auto" or a list).
        threads: ONNX Runtime intra-op threads.
        batch_size: images per forward pass (a fixed batch axis in the file wins).
    Raises:
        ModelFileError / ModelContractError when the file is missing or has other tensors.
    """

    def __init__(
        self,
        models_dir: str | Path | None = None,
        *,
        model_path: str | Path | None = None,
        providers: str | Sequence[str] | None = None,
        threads: int | None = None,
        batch_size: int = 16,
        image_size: int = 224,
    ) -> None:
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        cons = contracts(int(image_size))
        path = find_model_file(
            models_dir,
            PATTERNS,
            what="DINOv2",
            expected=describe_contracts(cons),
            subdir="dinov2",
            explicit=model_path,
        )
        self.onnx: OnnxModel = load_session_any(
            path,
            cons,
            what="DINOv2",
            models_dir=models_dir,
            providers=providers,
            threads=threads,
        )
        self.route: str = self.onnx.contract
        self.input_name = "input" if self.route == "torchhub" else "pixel_values"
        self.output_name = "output" if self.route == "torchhub" else "last_hidden_state"
        inp = self.onnx.inputs[self.input_name]
        out = self.onnx.outputs[self.output_name]
        self.dim: int | None = out.fixed(len(out.shape) - 1)
        self._fixed_batch = inp.fixed(0)
        self.batch_size = self._fixed_batch or int(batch_size)
        #: input side fed to the file
        self.input_size = int(image_size)

    def embed(self, images: np.ndarray) -> np.ndarray:
        """(B, 3, S, S) float32 preprocessed images -> (B, D) float32 CLS tokens."""
        x = np.asarray(images, dtype=np.float32)
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, S, S), got {x.shape}")
        if x.shape[2:] != (self.input_size, self.input_size):
            raise ValueError(
                f"{self.onnx.path} takes {self.input_size}x{self.input_size} images, got "
                f"{x.shape[2]}x{x.shape[3]}"
            )
        outs = []
        bs = self.batch_size
        for start in range(0, len(x), bs):
            chunk = x[start : start + bs]
            n = len(chunk)
            if self._fixed_batch is not None and n < bs:
                chunk = np.concatenate([chunk, np.zeros((bs - n,) + chunk.shape[1:], np.float32)])
            y = self.onnx.run({self.input_name: chunk}, [self.output_name])[self.output_name]
            cls = y if self.route == "torchhub" else y[:, 0]
            outs.append(cls[:n])
        if not outs:
            return np.zeros((0, self.dim or 0), np.float32)
        return np.concatenate(outs).astype(np.float32, copy=False)


__all__ = [
    "PATTERNS",
    "Dinov2Model",
    "Dinov2Preprocess",
    "contracts",
    "masked_square_crop",
    "preprocess",
]
