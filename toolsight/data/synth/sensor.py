"""Sensor models for the synthetic benchmark: RGB noise / exposure / blur and RGB-D depth noise
with missing pixels (random, depth edges, metal), plus the hard-mode effects (dark and
over-exposed frames, motion blur, clustered dropouts and multipath bias on metal).

Every function takes the `np.random.Generator` that decides its draws; no global state.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class RgbNoise:
    """Colour sensor model.

    Attributes:
        sigma: Gaussian read noise, uint8 grey levels.
        shot: signal-dependent noise, sigma = shot * sqrt(value) grey levels.
        blur_sigma: optical blur, pixels (Gaussian, 0 = none).
        jpeg_quality: JPEG round trip quality 1..100 (0 = no JPEG artefacts).
        vignetting: brightness loss at the image corner (0 = none).
        white_balance: per-channel gain jitter (uniform +-value).
        gain_jitter: global exposure jitter (uniform +-value).
    """

    sigma: float = 2.0
    shot: float = 0.25
    blur_sigma: float = 0.5
    jpeg_quality: int = 92
    vignetting: float = 0.15
    white_balance: float = 0.04
    gain_jitter: float = 0.08


@dataclass(frozen=True)
class DepthNoise:
    """Depth sensor model (time-of-flight-like).

    Attributes:
        sigma_at_1m_mm: depth noise sigma at z = 1 m; it grows with z**2, mm.
        dropout: fraction of pixels missing at random.
        edge_threshold_mm: a pixel is on a depth edge when its 3x3 neighbourhood spans more
            than this depth range at z <= 1 m (mm; scaled by z / 1 m beyond).
        edge_dropout: probability that a depth-edge pixel is missing.
        metal_dropout: probability that a pixel on a metal (specular) surface is missing.
        min_mm, max_mm: measurable range; depths outside are missing (0).
    """

    sigma_at_1m_mm: float = 1.0
    dropout: float = 0.005
    edge_threshold_mm: float = 15.0
    edge_dropout: float = 0.6
    metal_dropout: float = 0.08
    min_mm: float = 250.0
    max_mm: float = 4000.0


@dataclass(frozen=True)
class HardEffects:
    """Hard-mode degradations.

    Attributes:
        dark_prob, dark_gain: probability of an under-exposed image and its gain range.
        bright_prob, bright_gain: probability of an over-exposed (clipped) image and its gain.
        motion_blur_prob, motion_blur_px: probability of a directional motion blur and its
            kernel length range, pixels.
        metal_blob_fraction: fraction of metal pixels lost in spatially clustered blobs.
        metal_blob_scale_px: typical blob size, pixels (at 640 px image width).
        multipath_bias_mm: range of the smooth positive depth bias on metal, mm.
    """

    dark_prob: float = 0.2
    dark_gain: tuple[float, float] = (0.3, 0.5)
    bright_prob: float = 0.2
    bright_gain: tuple[float, float] = (1.5, 2.2)
    motion_blur_prob: float = 0.3
    motion_blur_px: tuple[float, float] = (5.0, 15.0)
    metal_blob_fraction: float = 0.35
    metal_blob_scale_px: float = 8.0
    multipath_bias_mm: tuple[float, float] = (3.0, 10.0)


def smooth_field(rng: np.random.Generator, height: int, width: int, scale_px: float) -> np.ndarray:
    """Spatially smooth noise of roughly unit variance, (H, W) float32; `scale_px` sets the
    correlation length in pixels."""
    scale = max(float(scale_px), 1.0)
    gh, gw = max(int(np.ceil(height / scale)) + 2, 2), max(int(np.ceil(width / scale)) + 2, 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(g, (int(gw * scale), int(gh * scale)), interpolation=cv2.INTER_CUBIC)
    off = int(scale)
    out = big[off : off + height, off : off + width]
    if out.shape != (height, width):  # tiny images: pad by edge replication
        out = cv2.copyMakeBorder(
            out, 0, height - out.shape[0], 0, width - out.shape[1], cv2.BORDER_REPLICATE
        )
    s = float(out.std())
    return np.ascontiguousarray(out / (s if s > 1e-6 else 1.0))


def motion_blur_kernel(length_px: float, angle_rad: float) -> np.ndarray:
    """Normalised line kernel of `length_px` at `angle_rad`, (k, k) float32."""
    k = int(np.ceil(length_px)) | 1
    ker = np.zeros((k, k), np.float32)
    c = k // 2
    dx, dy = np.cos(angle_rad) * (length_px - 1) / 2.0, np.sin(angle_rad) * (length_px - 1) / 2.0
    p0 = (int(round(c - dx)), int(round(c - dy)))
    p1 = (int(round(c + dx)), int(round(c + dy)))
    cv2.line(ker, p0, p1, 1.0, 1, lineType=cv2.LINE_AA)
    return ker / max(float(ker.sum()), 1e-6)


def _vignette(height: int, width: int, strength: float) -> np.ndarray:
    """(H, W) float32 radial brightness factor, 1 at the centre, 1 - strength at the corners."""
    y = (np.arange(height, dtype=np.float32) - height / 2) ** 2
    x = (np.arange(width, dtype=np.float32) - width / 2) ** 2
    r2 = (y[:, None] + x[None, :]) / np.float32((width / 2) ** 2 + (height / 2) ** 2)
    return np.float32(1.0) - np.float32(strength) * r2


def apply_rgb_sensor(
    rgb: np.ndarray,
    rng: np.random.Generator,
    noise: RgbNoise,
    hard: HardEffects | None = None,
) -> np.ndarray:
    """Rendered image -> sensor image.

    Args:
        rgb: (H, W, 3) uint8 rendered colour.
        rng: draws this image's exposure, blur and noise.
        noise: the colour sensor model.
        hard: hard-mode effects (exposure extremes, motion blur) or None.

    Returns:
        (H, W, 3) uint8.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    h, w = rgb.shape[:2]
    img: np.ndarray = rgb.astype(np.float32)
    if hard is not None and rng.random() < hard.motion_blur_prob:
        length = rng.uniform(*hard.motion_blur_px) * w / 640.0
        if length >= 2.0:
            img = cv2.filter2D(img, -1, motion_blur_kernel(length, rng.uniform(0.0, np.pi)))
    gain = 1.0 + rng.uniform(-noise.gain_jitter, noise.gain_jitter)
    if hard is not None:
        u = rng.random()
        if u < hard.dark_prob:
            gain = rng.uniform(*hard.dark_gain)
        elif u < hard.dark_prob + hard.bright_prob:
            gain = rng.uniform(*hard.bright_gain)
    wb = (gain * (1.0 + rng.uniform(-noise.white_balance, noise.white_balance, size=3))).astype(
        np.float32
    )
    img *= _vignette(h, w, noise.vignetting)[..., None]
    img *= wb
    np.clip(img, 0.0, 255.0, out=img)
    if noise.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), noise.blur_sigma * max(w / 640.0, 0.5))
    # read noise + shot noise: sigma^2 = sigma_read^2 + shot^2 * value
    sig = np.sqrt(np.float32(noise.sigma**2) + np.float32(noise.shot**2) * img)
    img += sig * rng.standard_normal(img.shape, dtype=np.float32)
    np.clip(img, 0, 255, out=img)
    out: np.ndarray = np.rint(img, out=img).astype(np.uint8)
    if 0 < noise.jpeg_quality <= 100:
        params = [cv2.IMWRITE_JPEG_QUALITY, int(noise.jpeg_quality)]
        ok, buf = cv2.imencode(".jpg", out, params)  # channel order is irrelevant here
        decoded = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if ok else None
        if decoded is not None:
            out = decoded
    return np.ascontiguousarray(out)


def apply_depth_sensor(
    depth: np.ndarray,
    metal: np.ndarray,
    rng: np.random.Generator,
    noise: DepthNoise,
    hard: HardEffects | None = None,
) -> np.ndarray:
    """Rendered depth -> sensor depth with noise and missing pixels.

    Args:
        depth: (H, W) float32 rendered camera z, mm, 0 = nothing.
        metal: (H, W) bool pixels on metal surfaces (see `metal_pixels`).
        rng: draws this image's noise.
        noise: the depth sensor model.
        hard: hard-mode effects (clustered dropouts, multipath bias on metal) or None.

    Returns:
        (H, W) float32 mm, 0 = missing.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    if metal.shape != depth.shape:
        raise ValueError(f"metal must have the depth's shape {depth.shape}, got {metal.shape}")
    h, w = depth.shape
    z = depth.astype(np.float32, copy=True)
    valid = z > 0
    far = np.where(valid, z, np.float32(noise.max_mm * 4.0))
    k = np.ones((3, 3), np.uint8)
    span = cv2.dilate(far, k) - cv2.erode(far, k)
    edge = span > np.float32(noise.edge_threshold_mm) * np.maximum(z * np.float32(1e-3), 1.0)
    # one uniform per pixel: a pixel is lost when it falls below the largest loss probability
    # that applies to it (random / depth edge / metal)
    p = np.full((h, w), np.float32(noise.dropout))
    p[edge] = max(noise.edge_dropout, noise.dropout)
    if metal.any():
        p[metal] = np.maximum(p[metal], np.float32(noise.metal_dropout))
    drop = rng.random((h, w), dtype=np.float32) < p
    if hard is not None and metal.any():
        scale = hard.metal_blob_scale_px * w / 640.0
        field = smooth_field(rng, h, w, scale)
        vals = field[metal]
        thr = np.quantile(vals, 1.0 - hard.metal_blob_fraction) if vals.size else np.inf
        drop |= metal & (field >= thr)
        lo, hi = hard.multipath_bias_mm
        bias = smooth_field(rng, h, w, 4.0 * scale)
        bias = lo + (hi - lo) * (0.5 + 0.5 * np.tanh(0.8 * bias))
        z[metal] += bias[metal].astype(np.float32)
    # sigma grows with z^2: sigma_at_1m at 1 m
    sigma = np.float32(noise.sigma_at_1m_mm * 1e-6) * z * z
    z += sigma * rng.standard_normal((h, w), dtype=np.float32)
    keep = valid & ~drop & (z >= noise.min_mm) & (z <= noise.max_mm)
    z[~keep] = 0.0
    return z
