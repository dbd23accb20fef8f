from __future__ import annotations

import numpy as np
import pytest

from toolsight.geometry.conventions import (
    T_from_bop,
    T_gl_from_cv,
    T_to_bop,
    gl_projection_from_K,
    units_to_mm,
)
from toolsight.geometry.se3 import make_T, random_rotation


def test_bop_round_trip() -> None:
    T = make_T(random_rotation(np.random.default_rng(0)), [1.5, -2.0, 950.0])
    R, t = T_to_bop(T)
    assert len(R) == 9 and len(t) == 3
    np.testing.assert_allclose(T_from_bop(R, t), T)
    # row-major: R[1] is the (0, 1) element
    assert R[1] == T[0, 1]


def test_bop_errors_name_the_field() -> None:
    with pytest.raises(ValueError, match="9 values"):
        T_from_bop([1, 2, 3], [0, 0, 0])
    with pytest.raises(ValueError, match="translation"):
        T_from_bop(np.eye(3).ravel(), [0, 0])


def test_units() -> None:
    assert units_to_mm("m") == 1000.0 and units_to_mm("cm") == 10.0 and units_to_mm("mm") == 1.0
    with pytest.raises(ValueError, match="units"):
        units_to_mm("inch")


def test_gl_projection_maps_pixels_like_opencv() -> None:
    K = np.array([[500.0, 0.0, 300.5], [0.0, 520.0, 210.25], [0.0, 0.0, 1.0]])
    w, h = 640, 480
    P = gl_projection_from_K(K, w, h, 10.0, 5000.0)
    X_cv = np.array([[30.0, -40.0, 800.0], [-100.0, 75.0, 1200.0]])
    uv = (X_cv / X_cv[:, 2:]) @ K.T
    X_gl = np.c_[X_cv, np.ones(2)] @ T_gl_from_cv.T
    clip = X_gl @ P.T
    ndc = clip[:, :3] / clip[:, 3:]
    # NDC x = -1 is the left edge of pixel 0 (u = -0.5); NDC y = +1 the top edge of row 0
    u = (ndc[:, 0] + 1.0) / 2.0 * w - 0.5
    v = (1.0 - ndc[:, 1]) / 2.0 * h - 0.5
    np.testing.assert_allclose(np.c_[u, v], uv[:, :2], atol=1e-9)
    assert np.all(np.abs(ndc[:, 2]) < 1.0)
