"""DINOv2 adapter and `dinov2` descriptor backend on the stand-in exports."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.models.conftest import standin_dirs
from toolsight.detection.descriptors import MaskedCrop, create_descriptor
from toolsight.detection.descriptors.dinov2 import Dinov2Descriptor
from toolsight.models.dinov2 import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    Dinov2Model,
    Dinov2Preprocess,
    masked_square_crop,
    preprocess,
)
from toolsight.models.standins import write_dinov2_standin


def _crop(seed: int, size: int = 96, radius: int = 30) -> MaskedCrop:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8)
    yy, xx = np.mgrid[:size, :size]
    mask = (yy - size / 2) ** 2 + (xx - size / 2) ** 2 < radius**2
    return MaskedCrop(rgb, mask, None)


@pytest.fixture(scope="module")
def dino_dirs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return standin_dirs(tmp_path_factory.mktemp("dinov2"), write_dinov2_standin, ("torchhub", "hf"))


def test_preprocess_shape_and_normalisation() -> None:
    img = np.zeros((64, 64, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 255, 128, 0
    x = preprocess(img)
    assert x.shape == (3, 224, 224) and x.dtype == np.float32
    expected = (np.array([255, 128, 0]) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    np.testing.assert_allclose(x[:, 100, 100], expected, rtol=1e-4, atol=1e-4)


def test_preprocess_keeps_the_aspect_and_centre_crops() -> None:
    # 100 x 300 -> 256 x 768 -> centre 224 x 224 = original columns 106..194: a stripe in
    # columns 0..100 is cut away
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(100, 300, 3), dtype=np.uint8)
    striped = img.copy()
    striped[:, :100] = 255
    np.testing.assert_array_equal(preprocess(img), preprocess(striped))
    striped[:, 140:160] = 0  # the centre is kept
    assert not np.array_equal(preprocess(img), preprocess(striped))
    with pytest.raises(ValueError, match="multiple of 14"):
        Dinov2Preprocess(crop=100)


def test_masked_square_crop() -> None:
    rgb = np.full((40, 60, 3), 200, np.uint8)
    mask = np.zeros((40, 60), bool)
    mask[10:20, 5:35] = True
    crop, cmask = masked_square_crop(rgb, mask)
    assert crop.shape == (30, 30, 3) and cmask.shape == (30, 30)
    assert cmask.sum() == mask.sum()
    assert (crop[~cmask] == 0).all() and (crop[cmask] == 200).all()


@pytest.mark.parametrize("route", ["torchhub", "hf"])
def test_descriptor_through_the_registry(dino_dirs: dict[str, Path], route: str) -> None:
    desc = create_descriptor("dinov2", models_dir=dino_dirs[route])
    assert isinstance(desc, Dinov2Descriptor)
    assert desc.name == "dinov2" and desc.model.route == route and route in desc.version
    crops = [
        _crop(1),
        _crop(2),
        MaskedCrop(np.zeros((32, 32, 3), np.uint8), np.zeros((32, 32), bool)),
        _crop(1),
    ]
    d = desc.describe(crops)
    assert d.shape == (4, 384) and d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d[[0, 1, 3]], axis=1), 1.0, rtol=1e-5)
    assert not d[2].any()  # empty mask -> zero row
    np.testing.assert_allclose(d[0], d[3], atol=1e-6)
    assert float(d[0] @ d[1]) < 0.999  # different crops, different descriptors
    assert desc.describe([]).shape == (0, 384)


def test_background_is_zeroed_before_the_network(dino_dirs: dict[str, Path]) -> None:
    desc = Dinov2Descriptor(dino_dirs["torchhub"])
    a = _crop(3)
    rgb = a.rgb.copy()
    rgb[~a.mask] = 255 - rgb[~a.mask]
    b = MaskedCrop(rgb, a.mask)
    d = desc.describe([a, b])
    np.testing.assert_allclose(d[0], d[1], atol=1e-6)
    raw = Dinov2Descriptor(dino_dirs["torchhub"], settings=Dinov2Preprocess(mask_background=False))
    d2 = raw.describe([a, b])
    assert float(d2[0] @ d2[1]) < 0.999
    assert raw.version != desc.version


def test_batching_does_not_change_descriptors(dino_dirs: dict[str, Path]) -> None:
    crops = [_crop(s) for s in range(5)]
    one = Dinov2Descriptor(dino_dirs["hf"], batch_size=2).describe(crops)
    many = Dinov2Descriptor(dino_dirs["hf"], batch_size=16).describe(crops)
    np.testing.assert_allclose(one, many, atol=1e-5)


def test_cls_token_is_index_0_of_last_hidden_state(dino_dirs: dict[str, Path]) -> None:
    m = Dinov2Model(dino_dirs["hf"])
    x = np.stack([preprocess(_crop(4).rgb)])
    full = m.onnx.run({"pixel_values": x})["last_hidden_state"]
    assert full.shape == (1, 1 + 16 * 16, 384)
    np.testing.assert_allclose(m.embed(x), full[:, 0], atol=1e-6)


def test_version_follows_the_weights(tmp_path: Path) -> None:
    write_dinov2_standin(tmp_path / "a", seed=0)
    write_dinov2_standin(tmp_path / "b", seed=1)
    va = Dinov2Descriptor(tmp_path / "a").version
    assert va == Dinov2Descriptor(tmp_path / "a").version
    assert va != Dinov2Descriptor(tmp_path / "b").version
