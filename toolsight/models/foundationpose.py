"""FoundationPose refiner and scorer on ONNX Runtime (docs/architecture.md step 5, FoundationPose
backend), for both public ONNX families:

- Isaac ROS (NGC `isaac/foundationpose`): `refine_model.onnx`, `score_model.onnx`; NHWC
  [N,160,160,6]; inputs `input1` (rendered), `input2` (observed); refiner outputs `output1` Δt
  and `output2` Δrot [N,3]; scorer output `output1` [1,N].
- TAO deployable (NGC `tao/foundationpose`, HF `nvidia/foundationpose`): `refiner_net.onnx`,
  `score_net.onnx`; NCHW [N,6,160,160]; inputs `inputA`, `inputB`; refiner outputs `trans`,
  `rot` [N,3]; scorer output `score_logit` ([N,1] or [1,N], read flattened).

The family is read from the tensor names and the layout from the input shape at load time (a 6
in the last axis = NHWC, in axis 1 = NCHW). Files are looked up in a models directory (or its
`foundationpose/` subfolder) by those names, or given explicitly.

Network input per (hypothesis, view), channels [R, G, B, X, Y, Z], 160 x 160:
- crop window (FoundationPose `compute_crop_window_tf_batch`, method `box_3d`): r = diameter *
  crop_ratio / 2 (refine 1.2, score 1.1); project t and t +- [r,0,0], t +- [0,r,0]; radius_px =
  the largest absolute coordinate difference of those projections from the projected centre c;
  box [c - radius_px, c + radius_px] with each side rounded; `tf = diag(160/w, 160/h, 1) @
  translate(-left, -top)`. The rendered crop is drawn directly with intrinsics `tf @ K`; the
  observed crop is warped with `tf` (RGB bilinear, XYZ nearest, border 0).
- RGB / 255. XYZ: camera-frame points minus the hypothesis translation, divided by the mesh
  radius (diameter / 2); all three zeroed where camera z < 0.001 m (refine) / 0.1 m (score), and
  each component zeroed where its magnitude is >= 2 (as FoundationPose's
  `transform_depth_to_xyzmap`). Observed depth is pre-filtered (FoundationPose's `erode_depth`
  and `bilateral_filter_depth`, radius 2).

Units: toolsight works in mm. The normalised XYZ is a ratio, so it is the same in mm or m; only
the z thresholds are converted (0.001 m = 1 mm, 0.1 m = 100 mm) and the refiner's Δt is scaled
by the radius in mm, giving mm.

Refiner update (hypothesis i, camera frame, mesh centred on its bbox centre):
`t <- t + trans_i * diameter / 2`, `R <- Rodrigues(tanh(rot_i) * 0.349066)^T @ R`.
Scorer: one forward pass over all hypotheses (for several views, all N*V pairs in one
sequence: the network attends across the batch); higher logit is better.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import cv2
import numpy as np

from toolsight.config_checks import check_at_least, check_fraction, check_positive
from toolsight.geometry.camera import Camera
from toolsight.models.onnx_session import (
    Contract,
    ModelFileError,
    OnnxModel,
    TensorSpec,
    describe_contracts,
    find_model_file,
    load_session_any,
)
from toolsight.render.base import Renderer, RenderItem, RenderOutput

if TYPE_CHECKING:
    from typing import Unpack  # annotations only (Python 3.11+)

    from toolsight.models.onnx_session import RuntimeOptions

CROP_SIZE = 160
ROT_NORMALIZER = 0.349066  # rad, 20 degrees: FoundationPose's `rot_normalizer`

_FILES = {
    "refiner": {"isaac": "refine_model.onnx", "tao": "refiner_net.onnx"},
    "scorer": {"isaac": "score_model.onnx", "tao": "score_net.onnx"},
}
_INPUT_NAMES = {"isaac": ("input1", "input2"), "tao": ("inputA", "inputB")}
_REFINER_OUTPUTS = {"isaac": ("output1", "output2"), "tao": ("trans", "rot")}
_SCORER_OUTPUT = {"isaac": "output1", "tao": "score_logit"}
_SHAPES = {"NHWC": ("N", CROP_SIZE, CROP_SIZE, 6), "NCHW": ("N", 6, CROP_SIZE, CROP_SIZE)}
#: contract order: each family's own layout first, so a file with fully symbolic shapes gets it
_ORDER = (("isaac", "NHWC"), ("isaac", "NCHW"), ("tao", "NCHW"), ("tao", "NHWC"))


def contracts(kind: str) -> dict[str, Contract]:
    """Accepted (family/layout) contracts of the "refiner" or "scorer" file."""
    if kind not in _FILES:
        raise ValueError(f"kind must be 'refiner' or 'scorer', got {kind!r}")
    out: dict[str, Contract] = {}
    for family, layout in _ORDER:
        a, b = _INPUT_NAMES[family]
        inputs = {
            a: TensorSpec("float32", _SHAPES[layout]),
            b: TensorSpec("float32", _SHAPES[layout]),
        }
        if kind == "refiner":
            t, r = _REFINER_OUTPUTS[family]
            outputs = {t: TensorSpec("float32", ("N", 3)), r: TensorSpec("float32", ("N", 3))}
        else:
            outputs = {_SCORER_OUTPUT[family]: TensorSpec("float32", ("A", "B"))}
        out[f"{family}/{layout}"] = (inputs, outputs)
    return out


@dataclass(frozen=True)
class FoundationPoseConfig:
    """FoundationPose pre/post-processing constants (defaults = the reference implementation).

    Attributes:
        refine_crop_ratio, score_crop_ratio: crop radius = diameter * ratio / 2.
        refine_min_z_mm, score_min_z_mm: XYZ pixels with camera z below this are zeroed
            (0.001 m and 0.1 m in FoundationPose).
        xyz_bound: normalised XYZ components with magnitude >= this are zeroed.
        rot_normalizer: largest rotation step, rad (tanh(rot) * this).
        refine_batch: hypotheses per refiner forward pass (refinement is per-sample, so
            chunking does not change results; the scorer always runs one pass).
        erode_radius, erode_diff_mm, erode_ratio: depth erosion (a pixel is dropped when more
            than `erode_ratio` of its window is missing or differs by > `erode_diff_mm`).
        bilateral_radius, bilateral_sigma_px, bilateral_band_mm: depth smoothing (spatial
            Gaussian over window pixels within `bilateral_band_mm` of the window mean; the
            reference's range sigma of 100 km makes the range term vanish).
        min_depth_mm, max_depth_mm: depth outside [min, max) counts as missing in the filters.
    """

    refine_crop_ratio: float = 1.2
    score_crop_ratio: float = 1.1
    refine_min_z_mm: float = 1.0
    score_min_z_mm: float = 100.0
    xyz_bound: float = 2.0
    rot_normalizer: float = ROT_NORMALIZER
    refine_batch: int = 64
    erode_radius: int = 2
    erode_diff_mm: float = 1.0
    erode_ratio: float = 0.8
    bilateral_radius: int = 2
    bilateral_sigma_px: float = 2.0
    bilateral_band_mm: float = 10.0
    min_depth_mm: float = 100.0
    max_depth_mm: float = 100_000.0

    def __post_init__(self) -> None:
        positive = (
            "refine_crop_ratio",
            "score_crop_ratio",
            "xyz_bound",
            "rot_normalizer",
            "bilateral_sigma_px",
            "bilateral_band_mm",
            "erode_diff_mm",
        )
        check_positive(self, *positive)
        check_at_least(self, 1, "refine_batch")
        check_at_least(self, 0, "erode_radius", "bilateral_radius")
        check_fraction(self, "erode_ratio")
        if not 0 <= self.min_depth_mm < self.max_depth_mm:
            raise ValueError("need 0 <= min_depth_mm < max_depth_mm")


# -- geometry of the crops --------------------------------------------------------------------


def crop_window_tf(
    K: np.ndarray,
    t_cam: np.ndarray,
    diameter: float,
    crop_ratio: float,
    out_size: int = CROP_SIZE,
) -> np.ndarray:
    """FoundationPose's `box_3d` crop window of each hypothesis.

    Args:
        K: (3, 3) intrinsics of the (undistorted) image.
        t_cam: (N, 3) hypothesis translations (object = mesh bbox centre), camera frame, mm.
        diameter: mesh diameter, mm.
        crop_ratio: 1.2 (refiner) or 1.1 (scorer).
        out_size: crop side, pixels.
    Returns:
        (N, 3, 3) float64 image -> crop transforms `diag(S/w, S/h, 1) @ translate(-left, -top)`.
    """
    t = np.asarray(t_cam, dtype=np.float64).reshape(-1, 3)
    Km = np.asarray(K, dtype=np.float64)
    r = float(diameter) * float(crop_ratio) / 2.0
    offsets = np.array([[0, 0, 0], [r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0]], np.float64)
    pts = t[:, None, :] + offsets[None]  # (N, 5, 3)
    proj = pts @ Km.T
    z = proj[..., 2:3]
    z = np.where(z == 0, 1.0, z)
    uv = proj[..., :2] / z
    c = uv[:, 0]
    rad = np.abs(uv - c[:, None, :]).reshape(len(t), -1).max(axis=1)
    rad = np.where(rad == 0, 1.0, rad)
    left, right = np.round(c[:, 0] - rad), np.round(c[:, 0] + rad)
    top, bottom = np.round(c[:, 1] - rad), np.round(c[:, 1] + rad)
    sx = out_size / (right - left)
    sy = out_size / (bottom - top)
    tf = np.zeros((len(t), 3, 3))
    tf[:, 0, 0] = sx
    tf[:, 0, 2] = -left * sx
    tf[:, 1, 1] = sy
    tf[:, 1, 2] = -top * sy
    tf[:, 2, 2] = 1.0
    return tf


def crop_camera(camera: Camera, tf: np.ndarray, out_size: int = CROP_SIZE) -> Camera:
    """The camera of a crop: intrinsics `tf @ K`, out_size x out_size, same extrinsics."""
    return Camera(np.asarray(tf) @ camera.K, out_size, out_size, camera.T_cam_from_world)


def rodrigues(rotvec: np.ndarray) -> np.ndarray:
    """(N, 3) axis-angle, rad -> (N, 3, 3) rotation matrices (Rodrigues' formula)."""
    v = np.asarray(rotvec, dtype=np.float64).reshape(-1, 3)
    theta = np.linalg.norm(v, axis=1)
    k = v / np.maximum(theta, 1e-12)[:, None]
    Kx = np.zeros((len(v), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2] = -k[:, 2], k[:, 1]
    Kx[:, 1, 0], Kx[:, 1, 2] = k[:, 2], -k[:, 0]
    Kx[:, 2, 0], Kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s = np.sin(theta)[:, None, None]
    c = (1.0 - np.cos(theta))[:, None, None]
    return np.eye(3)[None] + s * Kx + c * (Kx @ Kx)


def apply_refiner_update(
    T_cam_from_obj: np.ndarray,
    trans: np.ndarray,
    rot: np.ndarray,
    diameter: float,
    rot_normalizer: float = ROT_NORMALIZER,
) -> np.ndarray:
    """FoundationPose's egocentric update of (N, 4, 4) poses (mm; object origin at the mesh
    bbox centre): `t + trans * diameter / 2` (mm) and `Rodrigues(tanh(rot) * rot_normalizer)^T
    @ R`. trans, rot: (N, 3) raw network outputs."""
    T = np.array(T_cam_from_obj, dtype=np.float64).reshape(-1, 4, 4)
    tr = np.asarray(trans, dtype=np.float64).reshape(-1, 3)
    rv = np.asarray(rot, dtype=np.float64).reshape(-1, 3)
    if len(tr) != len(T) or len(rv) != len(T):
        raise ValueError(f"trans and rot must be ({len(T)}, 3), got {tr.shape}, {rv.shape}")
    dR = rodrigues(np.tanh(rv) * rot_normalizer).transpose(0, 2, 1)
    out = T.copy()
    out[:, :3, 3] = T[:, :3, 3] + tr * (float(diameter) / 2.0)
    out[:, :3, :3] = dR @ T[:, :3, :3]
    return out


def _shift(T: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """T @ translate(offset) for (N, 4, 4) T."""
    out = np.array(T, dtype=np.float64)
    out[:, :3, 3] = out[:, :3, 3] + np.einsum("nij,j->ni", out[:, :3, :3], offset)
    return out


# -- depth -----------------------------------------------------------------------------------


def _windows(img: np.ndarray, radius: int) -> list[tuple[int, int, np.ndarray]]:
    """(dy, dx, shifted view) of every window offset; outside the image is NaN."""
    h, w = img.shape
    pad = np.pad(img.astype(np.float32), radius, mode="constant", constant_values=np.nan)
    return [
        (dy, dx, pad[radius + dy : radius + dy + h, radius + dx : radius + dx + w])
        for dy in range(-radius, radius + 1)
        for dx in range(-radius, radius + 1)
    ]


def erode_depth(
    depth: np.ndarray,
    radius: int = 2,
    diff_mm: float = 1.0,
    ratio: float = 0.8,
    min_mm: float = 100.0,
    max_mm: float = 100_000.0,
) -> np.ndarray:
    """FoundationPose's `erode_depth` in mm: (H, W) depth -> (H, W) float32, a pixel set to 0
    when it is missing (outside [min_mm, max_mm)) or when more than `ratio` of its in-image
    window pixels are missing or differ from it by more than `diff_mm`."""
    d = np.asarray(depth, dtype=np.float32)
    valid = (d >= min_mm) & (d < max_mm)
    bad = np.zeros(d.shape, np.float32)
    total = np.zeros(d.shape, np.float32)
    with np.errstate(invalid="ignore"):
        for _, _, nb in _windows(d, radius):
            inside = ~np.isnan(nb)
            total += inside
            bad += inside & ((nb < min_mm) | (nb >= max_mm) | (np.abs(nb - d) > diff_mm))
    keep = valid & (bad / np.maximum(total, 1) <= ratio)
    return np.where(keep, d, 0.0).astype(np.float32)


def bilateral_filter_depth(
    depth: np.ndarray,
    radius: int = 2,
    sigma_px: float = 2.0,
    band_mm: float = 10.0,
    min_mm: float = 100.0,
    max_mm: float = 100_000.0,
) -> np.ndarray:
    """FoundationPose's `bilateral_filter_depth` in mm: each pixel becomes the spatially
    Gaussian-weighted mean of the valid window pixels within `band_mm` of the window's mean
    valid depth (0 when there are none; small holes get filled)."""
    d = np.asarray(depth, dtype=np.float32)
    wins = _windows(d, radius)
    num = np.zeros(d.shape, np.float32)
    tot = np.zeros(d.shape, np.float32)
    with np.errstate(invalid="ignore"):
        for _, _, nb in wins:
            ok = (nb >= min_mm) & (nb < max_mm)
            num += ok
            tot += np.where(ok, nb, 0.0)
        mean = tot / np.maximum(num, 1)
        sw = np.zeros(d.shape, np.float32)
        swd = np.zeros(d.shape, np.float32)
        for dy, dx, nb in wins:
            ok = (nb >= min_mm) & (nb < max_mm) & (np.abs(nb - mean) < band_mm)
            wgt = np.float32(np.exp(-(dx * dx + dy * dy) / (2.0 * sigma_px**2)))
            sw += np.where(ok, wgt, 0.0)
            swd += np.where(ok, wgt * nb, 0.0)
    out = np.where((sw > 0) & (num > 0), swd / np.maximum(sw, 1e-12), 0.0)
    return out.astype(np.float32)


def depth_to_xyz(depth: np.ndarray, K: np.ndarray, min_z_mm: float = 1.0) -> np.ndarray:
    """(H, W) depth mm -> (H, W, 3) float32 camera-frame points, mm; 0 where depth < min_z_mm."""
    d = np.asarray(depth, dtype=np.float32)
    h, w = d.shape
    Km = np.asarray(K, dtype=np.float64)
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    x = (u - np.float32(Km[0, 2])) * d / np.float32(Km[0, 0])
    y = (v - np.float32(Km[1, 2])) * d / np.float32(Km[1, 1])
    xyz = np.stack([x, y, d], axis=-1)
    xyz[d < min_z_mm] = 0.0
    return xyz


def normalise_xyz(
    xyz: np.ndarray,
    t: np.ndarray,
    radius: float,
    min_z_mm: float,
    bound: float = 2.0,
    channels_first: bool = False,
) -> np.ndarray:
    """Camera-frame points mm -> normalised (xyz - t_i) / radius, float32, in place when `xyz`
    is a float32 array (a view is fine); all three components zeroed where z < min_z_mm, single
    components where |value| >= bound.

    xyz: (N, S, S, 3), or (N, 3, S, S) with `channels_first`; t: (N, 3) mm.
    """
    p = np.asarray(xyz, dtype=np.float32)
    tt = np.asarray(t, dtype=np.float32).reshape(-1, 3)
    if channels_first:
        tt4 = tt[:, :, None, None]
        valid = (p[:, 2] >= min_z_mm)[:, None]
    else:
        tt4 = tt[:, None, None, :]
        valid = (p[..., 2] >= min_z_mm)[..., None]
    p -= tt4
    p *= np.float32(1.0 / radius)
    p *= np.abs(p) < bound
    p *= valid
    return p


@dataclass
class FPObservation:
    """One view prepared for FoundationPose.

    Attributes:
        camera: the undistorted camera (extrinsics kept).
        rgb: (H, W, 3) uint8, undistorted.
        xyz: (H, W, 3) float32 camera-frame points (mm) of the filtered depth, 0 = invalid.
    """

    camera: Camera
    rgb: np.ndarray
    xyz: np.ndarray


def prepare_observation(
    camera: Camera,
    rgb: np.ndarray,
    depth: np.ndarray,
    config: FoundationPoseConfig | None = None,
) -> FPObservation:
    """Undistort, filter the depth (erode, bilateral) and back-project it.

    Args:
        camera: the view's camera (distortion allowed).
        rgb: (H, W, 3) uint8 RGB.
        depth: (H, W) float mm, 0 = missing.
    """
    cfg = config or FoundationPoseConfig()
    img = np.asarray(rgb)
    if img.shape != (camera.height, camera.width, 3) or img.dtype != np.uint8:
        raise ValueError(
            f"rgb must be uint8 of shape {(camera.height, camera.width, 3)}, got "
            f"{img.dtype} {img.shape}"
        )
    if depth is None:
        raise ValueError("FoundationPose needs depth (its networks compare XYZ maps)")
    d = np.asarray(depth, dtype=np.float32)
    if d.shape != (camera.height, camera.width):
        raise ValueError(f"depth must have shape {(camera.height, camera.width)}, got {d.shape}")
    d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
    cam = camera
    if cam.has_distortion:
        img = cam.undistort_image(img, cv2.INTER_LINEAR)
        d = cam.undistort_image(d, cv2.INTER_NEAREST)
        cam = cam.undistorted()
    d = erode_depth(
        d, cfg.erode_radius, cfg.erode_diff_mm, cfg.erode_ratio, cfg.min_depth_mm, cfg.max_depth_mm
    )
    d = bilateral_filter_depth(
        d,
        cfg.bilateral_radius,
        cfg.bilateral_sigma_px,
        cfg.bilateral_band_mm,
        cfg.min_depth_mm,
        cfg.max_depth_mm,
    )
    return FPObservation(cam, np.ascontiguousarray(img), depth_to_xyz(d, cam.K))


def _render(
    renderer: Renderer, items: list[list[RenderItem]], cams: list[Camera]
) -> list[RenderOutput]:
    return renderer.render_many(items, cams, rgb=True, normals=False)


def make_pair_batch(
    renderer: Renderer,
    mesh_key: str,
    diameter: float,
    obs: FPObservation,
    T_cam_from_obj: np.ndarray,
    crop_ratio: float,
    min_z_mm: float,
    *,
    model_center: np.ndarray | None = None,
    bound: float = 2.0,
    out_size: int = CROP_SIZE,
) -> tuple[np.ndarray, np.ndarray]:
    """Rendered and observed network inputs of N hypotheses in one view.

    Args:
        renderer: has `mesh_key` uploaded (mm, object frame).
        mesh_key: renderer key of the mesh.
        diameter: mesh diameter, mm.
        obs: the prepared view.
        T_cam_from_obj: (N, 4, 4) hypotheses, mm, object frame of the mesh.
        crop_ratio: 1.2 (refiner) or 1.1 (scorer).
        min_z_mm: XYZ z threshold (1 mm refiner, 100 mm scorer).
        model_center: (3,) mesh bbox centre in the object frame, mm (FoundationPose centres the
            mesh on it; None = origin, as for BOP-centred toolsight instruments).
        bound: normalised-XYZ bound.
        out_size: crop side.
    Returns:
        (rendered, observed), each (N, 6, out_size, out_size) float32 NCHW, channels
        [R,G,B,X,Y,Z] (`FoundationPoseNetwork.run` converts to the file's layout).
    """
    T = np.asarray(T_cam_from_obj, dtype=np.float64).reshape(-1, 4, 4)
    c = np.zeros(3) if model_center is None else np.asarray(model_center, np.float64)
    Tc = _shift(T, c)
    t = Tc[:, :3, 3]
    radius = float(diameter) / 2.0
    tfs = crop_window_tf(obs.camera.K, t, diameter, crop_ratio, out_size)
    cams = [crop_camera(obs.camera, tf, out_size) for tf in tfs]
    renders = _render(renderer, [[RenderItem(mesh_key, Ti, 1)] for Ti in T], cams)
    n = len(T)
    # channel-planar (N, 6, S, S) while building: the per-pixel passes stay contiguous
    A = np.zeros((n, 6, out_size, out_size), np.float32)
    B = np.zeros((n, 6, out_size, out_size), np.float32)
    obs_rgb = obs.rgb.astype(np.float32)
    size = (out_size, out_size)
    for i, (r, tf) in enumerate(zip(renders, tfs, strict=True)):
        if r.rgb is not None:
            A[i, :3] = r.rgb.transpose(2, 0, 1)
        A[i, 5] = r.depth
        M = tf[:2].astype(np.float64)
        B[i, :3] = cv2.warpAffine(
            obs_rgb, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        ).transpose(2, 0, 1)
        B[i, 3:] = cv2.warpAffine(
            obs.xyz, M, size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        ).transpose(2, 0, 1)
    # rendered depth -> camera-frame XYZ through each crop's intrinsics
    Kc = np.stack([cam.K for cam in cams]).astype(np.float32)
    z = A[:, 5]
    u = np.arange(out_size, dtype=np.float32)
    A[:, 3] = (u[None, None, :] - Kc[:, 0, 2, None, None]) * z / Kc[:, 0, 0, None, None]
    A[:, 4] = (u[None, :, None] - Kc[:, 1, 2, None, None]) * z / Kc[:, 1, 1, None, None]
    for X in (A, B):
        X[:, :3] *= np.float32(1.0 / 255.0)
        normalise_xyz(X[:, 3:], t, radius, min_z_mm, bound, channels_first=True)
    return A, B


# -- networks ---------------------------------------------------------------------------------


def find_foundationpose_file(
    models_dir: str | Path | None,
    kind: str,
    family: str = "auto",
    explicit: str | Path | None = None,
) -> Path:
    """Locate the refiner or scorer file (`family`: "auto", "isaac" or "tao")."""
    if family not in ("auto", "isaac", "tao"):
        raise ValueError(f"family must be 'auto', 'isaac' or 'tao', got {family!r}")
    names = _FILES[kind]
    expected = describe_contracts(contracts(kind))
    what = f"FoundationPose {kind}"
    if explicit is not None or family != "auto":
        cands = [names[family]] if family != "auto" else list(names.values())
        return find_model_file(
            models_dir,
            cands,
            what=what,
            expected=expected,
            subdir="foundationpose",
            explicit=explicit,
        )
    found: list[Path] = []
    for fam in ("isaac", "tao"):
        try:
            found.append(
                find_model_file(
                    models_dir, [names[fam]], what=what, expected=expected, subdir="foundationpose"
                )
            )
        except ModelFileError:
            continue
    if len(found) > 1:
        raise ModelFileError(
            f"{what}: both families found ({[str(p) for p in found]}); pass family='isaac' or "
            f"family='tao' (or an explicit path)"
        )
    if not found:
        return find_model_file(
            models_dir, list(names.values()), what=what, expected=expected, subdir="foundationpose"
        )
    return found[0]


class FoundationPoseNetwork:
    """One FoundationPose ONNX file with its family and layout resolved at load time.

    Attributes:
        kind: "refiner" or "scorer"; family: "isaac" or "tao"; layout: "NHWC" or "NCHW".
        rendered_input, observed_input: input names (first = rendered, second = observed).
        fixed_batch: the file's fixed batch size, or None when the batch axis is dynamic.
    """

    def __init__(
        self,
        kind: str,
        models_dir: str | Path | None = None,
        *,
        model_path: str | Path | None = None,
        family: str = "auto",
        providers: str | Sequence[str] | None = None,
        threads: int | None = None,
    ) -> None:
        path = find_foundationpose_file(models_dir, kind, family, model_path)
        self.kind = kind
        self.onnx: OnnxModel = load_session_any(
            path,
            contracts(kind),
            what=f"FoundationPose {kind}",
            models_dir=models_dir,
            providers=providers,
            threads=threads,
        )
        fam, layout = self.onnx.contract.split("/")
        self.family: str = fam
        self.layout: str = layout
        self.rendered_input, self.observed_input = _INPUT_NAMES[fam]
        self.output_names: tuple[str, ...] = (
            _REFINER_OUTPUTS[fam] if kind == "refiner" else (_SCORER_OUTPUT[fam],)
        )
        self.fixed_batch: int | None = self.onnx.inputs[self.rendered_input].fixed(0)

    def _to_layout(self, x: np.ndarray) -> np.ndarray:
        if self.layout == "NHWC":
            return np.ascontiguousarray(x.transpose(0, 2, 3, 1))
        return np.ascontiguousarray(x)

    def run(self, rendered: np.ndarray, observed: np.ndarray) -> dict[str, np.ndarray]:
        """(N, 6, 160, 160) NCHW float32 rendered / observed inputs (`make_pair_batch`) ->
        raw outputs by name."""
        feeds = {
            self.rendered_input: self._to_layout(rendered),
            self.observed_input: self._to_layout(observed),
        }
        return self.onnx.run(feeds, self.output_names)


class _FoundationPoseModel:
    """One FoundationPose network (`role`) with its pre/post-processing constants; the
    arguments are those of `FoundationPoseRefiner`."""

    role: ClassVar[str]

    def __init__(
        self,
        models_dir: str | Path | None = None,
        *,
        model_path: str | Path | None = None,
        family: str = "auto",
        config: FoundationPoseConfig | None = None,
        **runtime: Unpack[RuntimeOptions],
    ) -> None:
        self.config = config or FoundationPoseConfig()
        self.network = FoundationPoseNetwork(
            self.role, models_dir, model_path=model_path, family=family, **runtime
        )


class FoundationPoseRefiner(_FoundationPoseModel):
    """FoundationPose pose refiner (see the module docstring).

    Args:
        models_dir: directory with `refine_model.onnx` (Isaac ROS) or `refiner_net.onnx` (TAO).
        model_path: explicit file instead.
        family: "auto" (by file name / tensors), "isaac" or "tao".
        config: pre/post-processing constants.
        **runtime: ONNX Runtime `providers` (None/"cpu", "cuda", "auto" or a list) and
            `threads` (intra-op), passed to `FoundationPoseNetwork`.
    """

    role = "refiner"

    def predict(self, rendered: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw (trans (N, 3), rot (N, 3)) float64 for (N, 6, 160, 160) inputs, in chunks."""
        n = len(rendered)
        net = self.network
        bs = net.fixed_batch or self.config.refine_batch
        trans = np.zeros((n, 3))
        rot = np.zeros((n, 3))
        for s in range(0, n, bs):
            a, b = rendered[s : s + bs], observed[s : s + bs]
            m = len(a)
            if net.fixed_batch is not None and m < bs:
                pad = np.zeros((bs - m,) + a.shape[1:], np.float32)
                a, b = np.concatenate([a, pad]), np.concatenate([b, pad])
            out = net.run(a, b)
            trans[s : s + m] = out[net.output_names[0]].reshape(-1, 3)[:m]
            rot[s : s + m] = out[net.output_names[1]].reshape(-1, 3)[:m]
        return trans, rot

    def refine_observation(
        self,
        renderer: Renderer,
        mesh_key: str,
        diameter: float,
        obs: FPObservation,
        T_cam_from_obj: np.ndarray,
        iterations: int = 5,
        *,
        model_center: np.ndarray | None = None,
    ) -> np.ndarray:
        """Refine (N, 4, 4) hypotheses (mm) in a prepared view; returns (N, 4, 4) float64."""
        if int(iterations) < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        cfg = self.config
        c = np.zeros(3) if model_center is None else np.asarray(model_center, np.float64)
        T = np.array(T_cam_from_obj, dtype=np.float64).reshape(-1, 4, 4)
        for _ in range(int(iterations)):
            A, B = make_pair_batch(
                renderer,
                mesh_key,
                diameter,
                obs,
                T,
                cfg.refine_crop_ratio,
                cfg.refine_min_z_mm,
                model_center=c,
                bound=cfg.xyz_bound,
            )
            trans, rot = self.predict(A, B)
            Tc = apply_refiner_update(_shift(T, c), trans, rot, diameter, cfg.rot_normalizer)
            T = _shift(Tc, -c)
        return T

    def refine(
        self,
        renderer: Renderer,
        mesh_key: str,
        diameter: float,
        camera: Camera,
        rgb: np.ndarray,
        depth: np.ndarray,
        T_cam_from_obj: np.ndarray,
        iterations: int = 5,
        *,
        model_center: np.ndarray | None = None,
    ) -> np.ndarray:
        """Refine (N, 4, 4) hypotheses `T_cam_from_obj` (mm) against one view.

        Args:
            renderer: with `mesh_key` uploaded.
            mesh_key: renderer key of the instrument mesh.
            diameter: mesh diameter, mm.
            camera: the view's camera; rgb: (H, W, 3) uint8; depth: (H, W) float mm (0 =
                missing).
            T_cam_from_obj: (N, 4, 4) hypotheses.
            iterations: refiner passes (FoundationPose: 5 to register, 2 to track).
            model_center: mesh bbox centre in the object frame (None = origin).
        Returns:
            (N, 4, 4) float64 refined poses, mm.
        """
        obs = prepare_observation(camera, rgb, depth, self.config)
        return self.refine_observation(
            renderer, mesh_key, diameter, obs, T_cam_from_obj, iterations, model_center=model_center
        )


class FoundationPoseScorer(_FoundationPoseModel):
    """FoundationPose pose scorer (see the module docstring); same arguments as
    `FoundationPoseRefiner` with `score_model.onnx` / `score_net.onnx`."""

    role = "scorer"

    def predict(self, rendered: np.ndarray, observed: np.ndarray) -> np.ndarray:
        """(L,) float64 logits of L (L, 6, 160, 160) pairs in ONE forward pass (the scorer
        attends across the sequence, so it is never chunked)."""
        n = len(rendered)
        fb = self.network.fixed_batch
        if fb is not None and fb != n:
            raise ValueError(
                f"scorer {self.network.onnx.path} has a fixed batch of {fb} but {n} pairs must "
                f"be scored in one pass; export it with a dynamic batch axis"
            )
        out = self.network.run(rendered, observed)[self.network.output_names[0]].reshape(-1)
        if out.size != n:
            raise ValueError(f"scorer returned {out.size} logits for {n} pairs")
        return out.astype(np.float64)

    def score_pairs(
        self,
        renderer: Renderer,
        mesh_key: str,
        diameter: float,
        observations: Sequence[FPObservation],
        T_cam_from_obj: np.ndarray,
        *,
        model_center: np.ndarray | None = None,
    ) -> np.ndarray:
        """Scores of every (hypothesis, view) pair from one scorer pass over all N*V pairs.

        Args:
            observations: V prepared views (`prepare_observation`).
            T_cam_from_obj: (N, V, 4, 4) hypothesis i in view v's camera frame, mm.
        Returns:
            (N, V) float64 logits (higher is better); average over views per hypothesis.
        """
        T = np.asarray(T_cam_from_obj, dtype=np.float64)
        V = len(observations)
        if T.ndim != 4 or T.shape[1:] != (V, 4, 4):
            raise ValueError(f"T_cam_from_obj must be (N, {V}, 4, 4), got {T.shape}")
        n = T.shape[0]
        if n == 0:
            return np.zeros((0, V))
        cfg = self.config
        As, Bs = [], []
        for v, obs in enumerate(observations):
            A, B = make_pair_batch(
                renderer,
                mesh_key,
                diameter,
                obs,
                T[:, v],
                cfg.score_crop_ratio,
                cfg.score_min_z_mm,
                model_center=model_center,
                bound=cfg.xyz_bound,
            )
            As.append(A)
            Bs.append(B)
        # sequence order: hypothesis-major, (i, v) -> i * V + v
        A_all = np.stack(As, axis=1).reshape((n * V,) + As[0].shape[1:])
        B_all = np.stack(Bs, axis=1).reshape((n * V,) + Bs[0].shape[1:])
        return self.predict(A_all, B_all).reshape(n, V)

    def score(
        self,
        renderer: Renderer,
        mesh_key: str,
        diameter: float,
        camera: Camera,
        rgb: np.ndarray,
        depth: np.ndarray,
        T_cam_from_obj: np.ndarray,
        *,
        model_center: np.ndarray | None = None,
    ) -> np.ndarray:
        """Single-view convenience: (N, 4, 4) hypotheses -> (N,) logits (one pass)."""
        obs = prepare_observation(camera, rgb, depth, self.config)
        T = np.asarray(T_cam_from_obj, dtype=np.float64).reshape(-1, 1, 4, 4)
        return self.score_pairs(renderer, mesh_key, diameter, [obs], T, model_center=model_center)[
            :, 0
        ]


__all__ = [
    "CROP_SIZE",
    "ROT_NORMALIZER",
    "FPObservation",
    "FoundationPoseConfig",
    "FoundationPoseNetwork",
    "FoundationPoseRefiner",
    "FoundationPoseScorer",
    "apply_refiner_update",
    "bilateral_filter_depth",
    "contracts",
    "crop_camera",
    "crop_window_tf",
    "depth_to_xyz",
    "erode_depth",
    "find_foundationpose_file",
    "make_pair_batch",
    "normalise_xyz",
    "prepare_observation",
    "rodrigues",
]
