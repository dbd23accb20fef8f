"""Contour samples of binary masks (toolsight.pose.contour_points)."""

from __future__ import annotations

import numpy as np
import pytest

from toolsight.pose.contour_points import (
    even_subsample,
    mask_contour_samples,
    projected_normal_direction,
)

H, W = 80, 100


def _half_plane(angle: float, point: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, float]:
    """Mask of pixel centres with n . x < c, its unit normal n and offset c."""
    yy, xx = np.mgrid[0:H, 0:W]
    n = np.array([np.cos(angle), np.sin(angle)])
    c = float(n @ np.asarray(point))
    return (xx * n[0] + yy * n[1]) < c, n, c


@pytest.mark.parametrize("angle", [0.3, 0.7, 1.1, 2.5])
def test_subpixel_points_lie_on_a_straight_edge_and_normals_point_out(angle: float) -> None:
    mask, n, c = _half_plane(angle, (50.3, 40.7))
    s = mask_contour_samples(mask, 1.0, exclude_border=(W, H))
    assert len(s) > 40
    inner = np.all((s.pix > 5) & (s.pix < np.array([W - 6, H - 6])), axis=1)
    err = s.uv[inner] @ n - c
    err_pix = s.pix[inner] @ n - c
    # boundary pixel centres sit ~0.5 px inside; the sub-pixel step moves them onto the edge
    assert np.mean(err_pix) < -0.3
    assert abs(np.mean(err)) < 0.2
    assert np.max(np.abs(err)) < 0.5
    assert np.min(s.normal[inner] @ n) > 0.97
    np.testing.assert_allclose(np.linalg.norm(s.normal, axis=1), 1.0, atol=1e-9)
    assert np.all(mask[s.pix[:, 1], s.pix[:, 0]])


def test_hole_boundaries_are_included_with_normals_into_the_hole() -> None:
    yy, xx = np.mgrid[0:H, 0:W]
    r = np.hypot(xx - 50.0, yy - 40.0)
    mask = (r < 30.0) & (r > 12.0)
    s = mask_contour_samples(mask, 1.0)
    d = np.hypot(s.uv[:, 0] - 50.0, s.uv[:, 1] - 40.0)
    radial = (s.uv - np.array([50.0, 40.0])) / d[:, None]
    outer, inner = d > 21.0, d < 21.0
    assert outer.sum() > 100 and inner.sum() > 40
    np.testing.assert_allclose(d[outer], 30.0, atol=0.6)
    np.testing.assert_allclose(d[inner], 12.0, atol=0.6)
    assert np.min(np.sum(s.normal[outer] * radial[outer], axis=1)) > 0.95
    assert np.max(np.sum(s.normal[inner] * radial[inner], axis=1)) < -0.95


def test_offset_and_image_border_exclusion() -> None:
    mask = np.zeros((H, W), bool)
    mask[10:40, 0:30] = True  # touches the left image border
    s = mask_contour_samples(mask, 1.0, exclude_border=(W, H))
    assert len(s) > 0 and np.all(s.pix[:, 0] > 0)
    full = mask_contour_samples(mask, 1.0)
    assert np.any(full.pix[:, 0] == 0)
    shifted = mask_contour_samples(mask, 1.0, offset=(7, -3))
    np.testing.assert_array_equal(shifted.pix, full.pix + np.array([7, -3]))
    np.testing.assert_allclose(shifted.uv, full.uv + np.array([7.0, -3.0]))


def test_empty_mask_and_bad_shape() -> None:
    assert len(mask_contour_samples(np.zeros((H, W), bool), 1.0)) == 0
    with pytest.raises(ValueError, match="mask"):
        mask_contour_samples(np.zeros((H, W, 3), bool), 1.0)


def test_even_subsample_keeps_order_and_spreads() -> None:
    np.testing.assert_array_equal(even_subsample(5, 10), np.arange(5))
    idx = even_subsample(1000, 100)
    assert idx.size == 100 and np.all(np.diff(idx) == 10) and idx[0] == 0


def test_projected_normal_direction_matches_finite_differences() -> None:
    rng = np.random.default_rng(0)
    K = np.array([[600.0, 0.5, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])
    X = rng.uniform([-100, -100, 800], [100, 100, 1200], (20, 3))
    N = rng.normal(size=(20, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)

    def proj(P: np.ndarray) -> np.ndarray:
        return (P[:, :2] / P[:, 2:3]) @ K[:2, :2].T + K[:2, 2]

    eps = 1e-4
    fd = (proj(X + eps * N) - proj(X - eps * N)) / (2 * eps)
    np.testing.assert_allclose(projected_normal_direction(X, N, K), fd, rtol=1e-5, atol=1e-7)
