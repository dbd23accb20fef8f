"""Tiny stand-in ONNX files with the exact tensor contracts of the real exports (tests, demos).

The real weights (SAM2, DINOv2, FoundationPose) cannot be shipped or downloaded here, so the
tests generate small graphs (pooling, 1x1 convolutions, distance maps, reductions) that have the
same file names, tensor names, dtypes, layouts and shapes as docs/models.md lists and whose
outputs depend on their inputs in a simple, predictable way:

- SAM2 encoder: average pools of the normalised image with fixed 1x1 convolutions; channel 0 of
  `high_res_feats_0` is the mean of the three normalised channels ("brightness").
- SAM2 decoder: for each prompt (its first point) three mask logits:
  0: a sharp disc of radius 10 low-res px, 1: a sharp disc of radius 40 low-res px, 2: a soft
  disc of radius 25 (unstable: its stability score is low), each clipped by
  `8 * brightness` (so masks stop at the edges of bright objects on a dark background).
  Predicted IoU = `(0.7, 0.95, 0.9) * sigmoid(5 * brightness around the point)`: prompts on
  dark background get ~0, prompts on a bright object 0.7 / 0.95 / 0.9.
- DINOv2: CLS = a fixed random linear map of the 16x16 grid of 14x14-pooled pixels (both
  routes); the HF route's patch tokens are ReLU patch embeddings. Inputs must be >= 224 px.
- FoundationPose refiner: Δt = gain * (centroid of observed XYZ - centroid of rendered XYZ)
  over valid pixels (so refinement moves the translation towards the observation),
  Δrot = a constant (default 0). Scorer: minus the mean |XYZ_rendered - XYZ_observed| and the
  silhouette disagreement, centred over the whole batch (so, like the real scorer, a score
  depends on the other hypotheses in the same pass).

No network access; the weights are drawn from a fixed seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

_OPSET = 17
_IR_VERSION = 8

#: File names written by the stand-in writers (and accepted by the adapters).
SAM2_SAMEXPORTER_FILES = ("sam2_hiera_tiny.encoder.onnx", "sam2_hiera_tiny.decoder.onnx")
SAM2_ONNXRUNTIME_FILES = (
    "sam2_hiera_tiny_image_encoder.onnx",
    "sam2_hiera_tiny_decoder_multi.onnx",
)
DINOV2_TORCHHUB_FILE = "dinov2_vits14.onnx"
DINOV2_HF_FILE = "dinov2-small.onnx"
FOUNDATIONPOSE_FILES = {
    "isaac": ("refine_model.onnx", "score_model.onnx"),
    "tao": ("refiner_net.onnx", "score_net.onnx"),
}

#: SAM2 image features (high-res 0, high-res 1, embedding) of each export format, and their
#: shapes (encoder outputs = decoder inputs)
_SAM2_FEATURES = {
    "samexporter": ("high_res_feats_0", "high_res_feats_1", "image_embed"),
    "onnxruntime": ("image_features_0", "image_features_1", "image_embeddings"),
}
_SAM2_FEATURE_SHAPES = ([1, 32, 256, 256], [1, 64, 128, 128], [1, 256, 64, 64])

# SAM2 decoder stand-in parameters (low-res 256x256 pixel units)
SAM2_STANDIN_RADII = (10.0, 40.0, 25.0)
SAM2_STANDIN_SLOPES = (8.0, 8.0, 0.05)
SAM2_STANDIN_IOU = (0.7, 0.95, 0.9)


def _onnx() -> Any:
    try:
        import onnx
    except ImportError as err:
        raise ImportError(
            "writing stand-in ONNX files needs the 'onnx' package: pip install 'toolsight[onnx]'"
        ) from err
    return onnx


class _Graph:
    """Minimal graph builder over `onnx.helper`."""

    def __init__(self) -> None:
        self.onnx = _onnx()
        self.nodes: list[Any] = []
        self.inits: list[Any] = []
        self._n = 0

    def name(self, base: str) -> str:
        self._n += 1
        return f"{base}_{self._n}"

    def const(self, value: np.ndarray | float | Sequence[float], dtype: Any = np.float32) -> str:
        arr = np.asarray(value, dtype=dtype)
        n = self.name("c")
        self.inits.append(self.onnx.numpy_helper.from_array(arr, n))
        return n

    def op(self, op_type: str, inputs: Sequence[str], out: str | None = None, **attrs: Any) -> str:
        o = out or self.name(op_type.lower())
        self.nodes.append(self.onnx.helper.make_node(op_type, list(inputs), [o], **attrs))
        return o

    def slice(self, x: str, start: int, end: int, axis: int) -> str:
        return self.op(
            "Slice",
            [
                x,
                self.const([start], np.int64),
                self.const([end], np.int64),
                self.const([axis], np.int64),
            ],
        )

    def reduce(self, op_type: str, x: str, axes: Sequence[int], keepdims: int = 1) -> str:
        # opset 17: ReduceSum takes axes as an input, the other reductions as an attribute
        if op_type == "ReduceSum":
            return self.op(op_type, [x, self.const(list(axes), np.int64)], keepdims=keepdims)
        return self.op(op_type, [x], axes=list(axes), keepdims=keepdims)

    def save(
        self,
        path: Path,
        inputs: Sequence[tuple[str, int, Sequence[int | str]]],
        outputs: Sequence[tuple[str, int, Sequence[int | str]]],
        name: str,
    ) -> Path:
        h = self.onnx.helper
        graph = h.make_graph(
            self.nodes,
            name,
            [h.make_tensor_value_info(n, t, list(s)) for n, t, s in inputs],
            [h.make_tensor_value_info(n, t, list(s)) for n, t, s in outputs],
            initializer=self.inits,
        )
        model = h.make_model(
            graph, opset_imports=[h.make_opsetid("", _OPSET)], producer_name="toolsight-standin"
        )
        model.ir_version = _IR_VERSION
        self.onnx.checker.check_model(model)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.onnx.save(model, str(path))
        return path


def _f32() -> int:
    return int(_onnx().TensorProto.FLOAT)


# -- SAM2 -----------------------------------------------------------------------------------


def _sam2_feature_specs(format: str) -> list[tuple[str, int, Sequence[int | str]]]:
    """(name, float32, shape) of the three image features of `format`, high-res 0 first."""
    names = _SAM2_FEATURES[format]
    return [(n, _f32(), s) for n, s in zip(names, _SAM2_FEATURE_SHAPES, strict=True)]


def _sam2_encoder(path: Path, format: str, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    g = _Graph()
    feats = _sam2_feature_specs(format)
    for (name, _, shape), k in zip(feats, (4, 8, 16), strict=True):
        pooled = g.op("AveragePool", ["image"], kernel_shape=[k, k], strides=[k, k])
        w = rng.normal(0.0, 0.3, size=(int(shape[1]), 3, 1, 1)).astype(np.float32)
        w[0, :, 0, 0] = 1.0 / 3.0  # channel 0 = brightness of the normalised image
        g.op("Conv", [pooled, g.const(w)], out=name)
    return g.save(path, [("image", _f32(), [1, 3, 1024, 1024])], feats, "sam2_encoder_standin")


def _sam2_blob_logits(g: _Graph, hr0: str, point_coords: str) -> tuple[str, str]:
    """(masks [L,3,256,256] logits, iou [L,3]) from the first prompt point of each label."""
    bright = g.slice(hr0, 0, 1, axis=1)  # [1,1,256,256]
    p0 = g.slice(point_coords, 0, 1, axis=1)  # [L,1,2] (x, y) in the 1024 frame
    # 1024-frame coordinate -> low-res pixel coordinate (pixel centres at integers)
    p_low = g.op(
        "Sub", [g.op("Div", [g.op("Add", [p0, g.const(0.5)]), g.const(4.0)]), g.const(0.5)]
    )
    px = g.op("Reshape", [g.slice(p_low, 0, 1, axis=2), g.const([-1, 1, 1, 1], np.int64)])
    py = g.op("Reshape", [g.slice(p_low, 1, 2, axis=2), g.const([-1, 1, 1, 1], np.int64)])
    grid = np.arange(256, dtype=np.float32)
    dx = g.op("Sub", [g.const(grid.reshape(1, 1, 1, 256)), px])
    dy = g.op("Sub", [g.const(grid.reshape(1, 1, 256, 1)), py])
    d2 = g.op("Add", [g.op("Mul", [dx, dx]), g.op("Mul", [dy, dy])])  # [L,1,256,256]
    d = g.op("Sqrt", [d2])
    gate = g.op("Mul", [bright, g.const(8.0)])
    masks = []
    for r, s in zip(SAM2_STANDIN_RADII, SAM2_STANDIN_SLOPES, strict=True):
        blob = g.op("Mul", [g.op("Sub", [g.const(r), d]), g.const(s)])
        masks.append(g.op("Min", [blob, gate]))
    mask = g.op("Concat", masks, axis=1)
    w = g.op("Exp", [g.op("Mul", [d2, g.const(-1.0 / (2.0 * 2.0**2))])])
    num = g.reduce("ReduceSum", g.op("Mul", [w, bright]), [2, 3], keepdims=0)  # [L,1]
    den = g.reduce("ReduceSum", w, [2, 3], keepdims=0)
    b_at = g.op("Div", [num, g.op("Add", [den, g.const(1e-6)])])
    q = g.op("Sigmoid", [g.op("Mul", [b_at, g.const(5.0)])])
    iou = g.op("Mul", [q, g.const(np.asarray(SAM2_STANDIN_IOU).reshape(1, 3))])
    return mask, iou


def _sam2_decoder_samexporter(path: Path) -> Path:
    g = _Graph()
    mask, iou = _sam2_blob_logits(g, "high_res_feats_0", "point_coords")
    g.op("Identity", [mask], out="masks")
    g.op("Identity", [iou], out="iou_predictions")
    f = _f32()
    hr0, hr1, embed = _sam2_feature_specs("samexporter")
    return g.save(
        path,
        [
            embed,
            hr0,
            hr1,
            ("point_coords", f, ["num_labels", "num_points", 2]),
            ("point_labels", f, ["num_labels", "num_points"]),
            ("mask_input", f, ["num_labels", 1, 256, 256]),
            ("has_mask_input", f, [1]),
        ],
        [("masks", f, ["num_labels", 3, 256, 256]), ("iou_predictions", f, ["num_labels", 3])],
        "sam2_decoder_standin",
    )


def _sam2_decoder_onnxruntime(path: Path) -> Path:
    onnx = _onnx()
    g = _Graph()
    mask, iou = _sam2_blob_logits(g, "image_features_0", "point_coords")
    low = g.op("Clip", [mask, g.const(-32.0), g.const(32.0)], out="low_res_masks")
    g.op("Identity", [iou], out="iou_predictions")
    lm = g.slice(g.op("Shape", [low]), 0, 2, axis=0)  # [L, M]
    sizes = g.op(
        "Concat", [lm, g.op("Cast", ["original_image_size"], to=onnx.TensorProto.INT64)], axis=0
    )
    full = g.op("Resize", [mask, "", "", sizes], mode="linear")
    g.op("Greater", [full, g.const(0.0)], out="masks")
    f = _f32()
    i32 = int(onnx.TensorProto.INT32)
    return g.save(
        path,
        [
            *_sam2_feature_specs("onnxruntime"),
            ("point_coords", f, ["num_labels", "num_points", 2]),
            ("point_labels", i32, ["num_labels", "num_points"]),
            ("input_masks", f, ["num_labels", 1, 256, 256]),
            ("has_input_masks", f, ["num_labels"]),
            ("original_image_size", i32, [2]),
        ],
        [
            (
                "masks",
                int(onnx.TensorProto.BOOL),
                ["num_labels", 3, "original_image_height", "original_image_width"],
            ),
            ("iou_predictions", f, ["num_labels", 3]),
            ("low_res_masks", f, ["num_labels", 3, 256, 256]),
        ],
        "sam2_ort_decoder_standin",
    )


def write_sam2_standins(
    directory: str | Path, format: str = "samexporter", seed: int = 0
) -> tuple[Path, Path]:
    """Write a SAM2 image encoder + mask decoder stand-in pair.

    Args:
        directory: output directory (created).
        format: "samexporter" (`sam2_hiera_tiny.encoder.onnx`, `sam2_hiera_tiny.decoder.onnx`)
            or "onnxruntime" (onnxruntime's export: `sam2_hiera_tiny_image_encoder.onnx`,
            `sam2_hiera_tiny_decoder_multi.onnx`).
        seed: seed of the fixed random convolution weights.
    Returns:
        (encoder path, decoder path).
    """
    writers = {
        "samexporter": (SAM2_SAMEXPORTER_FILES, _sam2_decoder_samexporter),
        "onnxruntime": (SAM2_ONNXRUNTIME_FILES, _sam2_decoder_onnxruntime),
    }
    if format not in writers:
        raise ValueError(f"format must be 'samexporter' or 'onnxruntime', got {format!r}")
    (enc_file, dec_file), write_decoder = writers[format]
    d = Path(directory)
    return _sam2_encoder(d / enc_file, format, seed), write_decoder(d / dec_file)


# -- DINOv2 ---------------------------------------------------------------------------------


def write_dinov2_standin(
    directory: str | Path,
    route: str = "torchhub",
    dim: int = 384,
    seed: int = 0,
    image_size: int = 224,
    filename: str | None = None,
) -> Path:
    """Write a DINOv2 ViT-S/14 stand-in.

    Args:
        directory: output directory (created).
        route: "torchhub" (`input` [B,3,224,224] -> `output` [B,dim]) or "hf"
            (`pixel_values` [B,3,H,W] -> `last_hidden_state` [B,1+(H/14)(W/14),dim]).
        dim: embedding size (384 for ViT-S/14).
        image_size: fixed input side of the torch.hub route (224 in the real export; other
            values make deliberately mismatching files for tests).
        filename: file name (default `dinov2_vits14.onnx` / `dinov2-small.onnx`).
    Returns:
        The written path.
    """
    rng = np.random.default_rng(seed)
    g = _Graph()
    f = _f32()
    d = Path(directory)
    if route == "torchhub":
        p = image_size // 14
        pooled = g.op("AveragePool", ["input"], kernel_shape=[14, 14], strides=[14, 14])
        flat = g.op("Flatten", [pooled], axis=1)  # [B, 3*p*p]
        w = rng.normal(0.0, 1.0 / np.sqrt(3 * p * p), size=(3 * p * p, dim)).astype(np.float32)
        g.op("MatMul", [flat, g.const(w)], out="output")
        return g.save(
            d / (filename or DINOV2_TORCHHUB_FILE),
            [("input", f, ["batch", 3, image_size, image_size])],
            [("output", f, ["batch", dim])],
            "dinov2_torchhub_standin",
        )
    if route == "hf":
        w = rng.normal(0.0, 0.05, size=(dim, 3, 14, 14)).astype(np.float32)
        emb = g.op("Relu", [g.op("Conv", ["pixel_values", g.const(w)], strides=[14, 14])])
        tokens = g.op(
            "Transpose", [g.op("Reshape", [emb, g.const([0, dim, -1], np.int64)])], perm=[0, 2, 1]
        )  # [B, N, dim]
        # CLS: a fixed linear map of the 16x16 grid of 14x14-pooled pixels (a 16x16 kernel,
        # averaged over positions for inputs larger than 224)
        p = 224 // 14
        pooled = g.op("AveragePool", ["pixel_values"], kernel_shape=[14, 14], strides=[14, 14])
        w2 = rng.normal(0.0, 1.0 / np.sqrt(3 * p * p), size=(dim, 3, p, p)).astype(np.float32)
        cls = g.reduce("ReduceMean", g.op("Conv", [pooled, g.const(w2)]), [2, 3])  # [B,dim,1,1]
        cls = g.op("Reshape", [cls, g.const([0, 1, dim], np.int64)])
        g.op("Concat", [cls, tokens], out="last_hidden_state", axis=1)
        return g.save(
            d / (filename or DINOV2_HF_FILE),
            [("pixel_values", f, ["batch_size", 3, "height", "width"])],
            [("last_hidden_state", f, ["batch_size", "sequence_length", dim])],
            "dinov2_hf_standin",
        )
    raise ValueError(f"route must be 'torchhub' or 'hf', got {route!r}")


# -- FoundationPose ---------------------------------------------------------------------------


def _fp_inputs_nchw(g: _Graph, names: tuple[str, str], layout: str) -> tuple[str, str]:
    if layout == "NHWC":
        return tuple(g.op("Transpose", [n], perm=[0, 3, 1, 2]) for n in names)  # type: ignore[return-value]
    return names


def _fp_xyz_valid(g: _Graph, x: str) -> tuple[str, str]:
    xyz = g.slice(x, 3, 6, axis=1)  # [N,3,H,W]
    mag = g.reduce("ReduceSum", g.op("Abs", [xyz]), [1])  # [N,1,H,W]
    valid = g.op("Cast", [g.op("Greater", [mag, g.const(0.0)])], to=_f32())
    return xyz, valid


def _fp_shape(layout: str) -> list[int | str]:
    return ["batch", 160, 160, 6] if layout == "NHWC" else ["batch", 6, 160, 160]


def _fp_refiner(
    path: Path, family: str, layout: str, trans_gain: float, rot_output: Sequence[float]
) -> Path:
    names = ("input1", "input2") if family == "isaac" else ("inputA", "inputB")
    outs = ("output1", "output2") if family == "isaac" else ("trans", "rot")
    g = _Graph()
    a, b = _fp_inputs_nchw(g, names, layout)
    cents = []
    for x in (a, b):
        xyz, valid = _fp_xyz_valid(g, x)
        s = g.reduce("ReduceSum", g.op("Mul", [xyz, valid]), [2, 3], keepdims=0)  # [N,3]
        n = g.reduce("ReduceSum", valid, [2, 3], keepdims=0)  # [N,1]
        cents.append(g.op("Div", [s, g.op("Add", [n, g.const(1e-6)])]))
    delta = g.op("Sub", [cents[1], cents[0]])  # observed - rendered
    g.op("Mul", [delta, g.const(trans_gain)], out=outs[0])
    rot = np.asarray(rot_output, dtype=np.float32).reshape(1, 3)
    g.op("Add", [g.op("Mul", [delta, g.const(0.0)]), g.const(rot)], out=outs[1])
    f = _f32()
    shp = _fp_shape(layout)
    return g.save(
        path,
        [(names[0], f, shp), (names[1], f, shp)],
        [(outs[0], f, ["batch", 3]), (outs[1], f, ["batch", 3])],
        f"foundationpose_{family}_refiner_standin",
    )


def _fp_scorer(path: Path, family: str, layout: str) -> Path:
    names = ("input1", "input2") if family == "isaac" else ("inputA", "inputB")
    out = "output1" if family == "isaac" else "score_logit"
    g = _Graph()
    a, b = _fp_inputs_nchw(g, names, layout)
    xa, va = _fp_xyz_valid(g, a)
    xb, vb = _fp_xyz_valid(g, b)
    err = g.reduce("ReduceMean", g.op("Abs", [g.op("Sub", [xa, xb])]), [1, 2, 3], keepdims=0)
    sil = g.reduce("ReduceMean", g.op("Abs", [g.op("Sub", [va, vb])]), [1, 2, 3], keepdims=0)
    s = g.op("Mul", [g.op("Add", [err, sil]), g.const(-10.0)])  # [N]
    centred = g.op("Sub", [s, g.reduce("ReduceMean", s, [0])])  # depends on the whole batch
    shape = [1, -1] if family == "isaac" else [-1, 1]
    g.op("Reshape", [centred, g.const(shape, np.int64)], out=out)
    f = _f32()
    shp = _fp_shape(layout)
    out_shape: list[int | str] = [1, "batch"] if family == "isaac" else ["batch", 1]
    return g.save(
        path,
        [(names[0], f, shp), (names[1], f, shp)],
        [(out, f, out_shape)],
        f"foundationpose_{family}_scorer_standin",
    )


def write_foundationpose_standins(
    directory: str | Path,
    family: str = "isaac",
    *,
    trans_gain: float = 1.0,
    rot_output: Sequence[float] = (0.0, 0.0, 0.0),
    layout: str | None = None,
) -> tuple[Path, Path]:
    """Write a FoundationPose refiner + scorer stand-in pair.

    Args:
        directory: output directory (created).
        family: "isaac" (Isaac ROS: `refine_model.onnx`, `score_model.onnx`, NHWC
            [N,160,160,6], inputs `input1`/`input2`, outputs `output1` Δt / `output2` Δrot,
            scorer `output1` [1,N]) or "tao" (TAO / HF `nvidia/foundationpose`:
            `refiner_net.onnx`, `score_net.onnx`, NCHW [N,6,160,160], `inputA`/`inputB`,
            outputs `trans`/`rot`, scorer `score_logit` [N,1]).
        trans_gain: refiner Δt = gain x (observed - rendered XYZ centroid), normalised units.
        rot_output: the refiner's constant Δrot output (before tanh), (3,).
        layout: override the family's layout ("NHWC"/"NCHW"), for tests of layout detection.
    Returns:
        (refiner path, scorer path).
    """
    if family not in FOUNDATIONPOSE_FILES:
        raise ValueError(f"family must be 'isaac' or 'tao', got {family!r}")
    lay = layout or ("NHWC" if family == "isaac" else "NCHW")
    if lay not in ("NHWC", "NCHW"):
        raise ValueError(f"layout must be 'NHWC' or 'NCHW', got {layout!r}")
    if len(tuple(rot_output)) != 3:
        raise ValueError(f"rot_output must have 3 values, got {rot_output}")
    d = Path(directory)
    ref_name, score_name = FOUNDATIONPOSE_FILES[family]
    return (
        _fp_refiner(d / ref_name, family, lay, float(trans_gain), rot_output),
        _fp_scorer(d / score_name, family, lay),
    )


__all__ = [
    "DINOV2_HF_FILE",
    "DINOV2_TORCHHUB_FILE",
    "FOUNDATIONPOSE_FILES",
    "SAM2_ONNXRUNTIME_FILES",
    "SAM2_SAMEXPORTER_FILES",
    "SAM2_STANDIN_IOU",
    "SAM2_STANDIN_RADII",
    "SAM2_STANDIN_SLOPES",
    "write_dinov2_standin",
    "write_foundationpose_standins",
    "write_sam2_standins",
]
