from __future__ import annotations

import numpy as np

from toolsight.windows import cut_window


def test_a_window_inside_the_image_is_the_plain_slice() -> None:
    img = np.arange(5 * 6 * 3, dtype=np.uint8).reshape(5, 6, 3)
    np.testing.assert_array_equal(cut_window(img, 1, 2, 4, 3), img[2:5, 1:5])


def test_a_window_leaving_the_image_is_zero_there_and_keeps_the_dtype() -> None:
    img = np.ones((4, 4), dtype=np.float32)
    out = cut_window(img, -1, 2, 3, 4)
    assert out.shape == (4, 3) and out.dtype == np.float32
    expected = np.zeros((4, 3), np.float32)
    expected[:2, 1:] = 1.0  # rows 2-3 and columns 0-1 of the image
    np.testing.assert_array_equal(out, expected)
    assert not cut_window(img, 10, 10, 2, 2).any()
