"""Synthetic MVPSP-like multi-view benchmark (the paper's synthetic ablation set).

`generate_dataset(out_dir, SynthConfig(...))` renders recordings of a surgical site seen by five
static RGB-D cameras (`toolsight.data.synth.rig`: 0 left, 1 opposite-left, 2 opposite-right,
3 right, 4 ceiling; {1, 2} is the 2-camera subset opposite the surgeon) and writes an MVPSP-style
BOP dataset (`toolsight.data.bop`): `scene_id = recording * 1000 + camera`, `im_id` = frame,
`time_us = frame * 33333 + per-camera jitter (< 3 ms)`, depth in mm (depth_scale 0.1).

Scene content per recording (`toolsight.data.synth.scene`): a folded, textured drape over a
table in a tiled room; 1-3 registered instruments (one instance per instrument) lying on the
drape or held 30-200 mm above it, moving a few mm / degrees per frame; unregistered
distractors (the bundled instruments not registered, gauze, sponges, tubes, clamps),
tripod-leg-like poles and gloved hands that occlude; one light per recording with per-part
materials (steel parts shiny). Sensor models (`toolsight.data.synth.sensor`): RGB noise, blur,
JPEG artefacts, vignetting; depth noise growing with z**2, random / depth-edge / metal dropouts.
`hard=True`: grey steel instruments whose grips share one palette (colour does not identify an
instrument), steel distractors and poles near the site, clustered depth holes and multipath bias
on metal, dark / over-exposed images and motion blur.

Ground truth: every registered instrument whose amodal (unoccluded) mask is non-empty in an
image, with its exact `T_cam_from_obj`, amodal mask (the object rendered alone, 3x3 subsamples
per pixel so sub-pixel tips are kept) and modal mask (its pixels in the full scene render, plus
amodal pixels that nothing occludes by more than 2 mm: bop_toolkit's depth-test visibility).
Distractors, poles and hands are not in the ground truth and not in `models/` (hard-mode
models: style="steel", neutral grey grips; `synth_recording.HARD_GRIP_PALETTE` in the scenes).
The same config gives byte-identical files.

Held-out split: tune methods on datasets generated with seeds in `TUNING_SEEDS` (1-99) and
report final figures on seeds in `HELD_OUT_SEEDS` (>= 1000, e.g. `seed=1000`) only; never tune on
seeds >= 1000.

Domains (`SynthConfig.domain`): "standard" is everything above. "or"
(`toolsight.data.synth.or_domain`)
is a second validation domain with other instrument designs (obj_ids 21..26), specular steel
under one OR lamp, trays / towels / folded drapes, instruments lying on each other and more
missing depth on metal; the same rig, writer and ground truth. It is for reporting only: never
tune on domain "or", whatever the seed.
"""

from __future__ import annotations

import functools
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from toolsight.data.bop_types import scene_id_of
from toolsight.data.bop_writer import BopMultiViewWriter
from toolsight.data.synth import or_domain, real_rig
from toolsight.data.synth.config import SynthConfig
from toolsight.data.synth.recording import (
    STREAM_MOTION,
    STREAM_RIG,
    STREAM_SENSOR,
    STREAM_TIME,
    Body,
    InstrumentAsset,
    Recording,
    Track,
    advance,
    build_recording,
    resolve_names,
    rng_stream,
    upload_instrument,
)
from toolsight.data.synth.rig import MVPSP_RIG, make_rig_camera
from toolsight.data.synth.sensor import (
    apply_depth_sensor,
    apply_rgb_sensor,
)
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import transform_points
from toolsight.instruments.bundled import (
    ALL_NAMES,
    BUNDLED_NAMES,
    HELD_OUT_NAMES,
    SPLITS,
    bundled_instrument,
    split_names,
)
from toolsight.instruments.instrument import Instrument
from toolsight.instruments.loading import save_instrument_ply
from toolsight.render import RenderItem, create_renderer
from toolsight.render.base import Renderer


@dataclass(frozen=True)
class SynthSummary:
    """What `generate_dataset` wrote.

    Attributes:
        out_dir: dataset root.
        n_images: images written.
        n_instances: ground-truth instances written (over all images).
        seconds: wall time of the generation.
        instruments: (obj_id, name) of the registered instruments (the models/ folder).
    """

    out_dir: Path
    n_images: int
    n_instances: int
    seconds: float
    instruments: tuple[tuple[int, str], ...]


# --- instruments ---------------------------------------------------------------------------------


def _select_instruments(
    spec: tuple[str | int, ...] | None, hard: bool
) -> tuple[list[Instrument], list[Callable[[], Instrument]]]:
    """(registered instruments, factories of the other bundled ones) in obj_id order; in hard
    mode style="steel" (neutral grey grips), re-tinted per recording in the scene."""
    style = "steel" if hard else "normal"
    expanded: list[str | int] = []
    for s in spec if spec is not None else BUNDLED_NAMES:
        if isinstance(s, str) and s in SPLITS:  # "tuning", "held_out", "all"
            expanded.extend(split_names(s))
        else:
            expanded.append(s)
    names = resolve_names(
        expanded,
        ALL_NAMES,
        1,
        "bundled names or obj_ids",
        f"; bundled names {list(ALL_NAMES)}, obj_ids 1..{len(ALL_NAMES)}, "
        f"or a split name {list(SPLITS)}",
    )
    registered = [bundled_instrument(n, style=style) for n in names]
    # Held-out designs never appear in tuning data, not even as unregistered distractors.
    pool = ALL_NAMES if any(n in HELD_OUT_NAMES for n in names) else BUNDLED_NAMES
    others: list[Callable[[], Instrument]] = [
        functools.partial(bundled_instrument, n, style=style) for n in pool if n not in names
    ]
    return registered, others


# --- rendering one view --------------------------------------------------------------------------


def _distortion_maps(camera: Camera) -> tuple[np.ndarray, np.ndarray] | None:
    """cv2.remap maps giving, for every (distorted) pixel of `camera`, its ideal-pinhole
    pixel; None without distortion."""
    if not camera.has_distortion:
        return None
    h, w = camera.height, camera.width
    yy, xx = np.mgrid[0:h, 0:w]
    uv = np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float64)
    ideal = camera.undistort_points(uv)
    return (
        ideal[:, 0].reshape(h, w).astype(np.float32),
        ideal[:, 1].reshape(h, w).astype(np.float32),
    )


def _warp(img: np.ndarray, maps: tuple[np.ndarray, np.ndarray] | None, nearest: bool) -> np.ndarray:
    """Ideal-pinhole image -> distorted image (identity when `maps` is None)."""
    if maps is None:
        return img
    src = img.astype(np.uint8) if img.dtype == bool else img
    if src.dtype == np.int32:
        src = src.astype(np.float32)  # remap has no int32 support; ids < 2**24 stay exact
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    out = cv2.remap(src, maps[0], maps[1], interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(img.dtype)


#: Amodal masks are rendered at this many subsamples per pixel and axis (odd: the middle
#: subsample is the pixel centre, so the 1x silhouette is contained in the pooled one).
AMODAL_SUPERSAMPLE = 3
#: An object pixel counts as visible when nothing in the scene is more than this in front, mm.
VISIBILITY_TOL_MM = 2.0


def _amodal(
    renderer: Renderer, camera: Camera, tracks: Sequence[Track]
) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Per track: ((H, W) bool silhouette of the instrument alone, (H, W) float32 its nearest
    depth mm, 0 outside), or None when it misses the image.

    Rendered depth-only in a crop around the projected convex hull at `AMODAL_SUPERSAMPLE`
    subsamples per pixel and axis (one batch); a pixel is in the silhouette when any subsample
    is, so parts thinner than a pixel (tips, drill bits) are not lost.
    """
    h, w = camera.height, camera.width
    s = AMODAL_SUPERSAMPLE
    T_cw = camera.T_cam_from_world
    crops: list[tuple[int, int, int, int]] = []
    items: list[list[RenderItem]] = []
    cams: list[Camera] = []
    which: list[int] = []
    for i, tr in enumerate(tracks):
        T_co = T_cw @ tr.body.T_world_from_obj
        X = transform_points(T_co, tr.asset.shape.hull_vertices)
        front = X[:, 2] > 1.0
        if not front.any():
            continue
        if front.all():
            uv = X[:, :2] / X[:, 2:3] @ camera.K[:2, :2].T + camera.K[:2, 2]
            x0, y0 = (int(v) - 2 for v in np.floor(uv.min(axis=0)))
            x1, y1 = (int(v) + 3 for v in np.ceil(uv.max(axis=0)))
        else:  # straddles the camera plane: render the whole image
            x0, y0, x1, y1 = 0, 0, w, h
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            continue
        cw, ch = x1 - x0, y1 - y0
        crops.append((x0, y0, cw, ch))
        # crop pixel j samples x0 + (j + 0.5) / s - 0.5: subsamples x0 - 1/3, x0, x0 + 1/3 ...
        cams.append(camera.crop(x0, y0, cw * s, ch * s, scale=float(s)))
        items.append([RenderItem(key, T_co, 1) for key, _, _ in tr.body.parts])
        which.append(i)
    out: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(tracks)
    if not items:
        return out
    renders = renderer.render_many(items, cams, rgb=False)
    for i, (x0, y0, cw, ch), r in zip(which, crops, renders, strict=True):
        d = r.depth.reshape(ch, s, cw, s)
        hit = d > 0
        m_crop = hit.any(axis=(1, 3))
        if not m_crop.any():
            continue
        z_crop = np.where(hit, d, np.inf).min(axis=(1, 3))
        m = np.zeros((h, w), bool)
        z = np.zeros((h, w), np.float32)
        m[y0 : y0 + ch, x0 : x0 + cw] = m_crop
        z[y0 : y0 + ch, x0 : x0 + cw] = np.where(m_crop, z_crop, 0.0)
        out[i] = (m, z)
    return out


def _gt_masks(
    amodal: np.ndarray, own_depth: np.ndarray, scene_depth: np.ndarray, own_pixels: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(amodal, modal) masks: the amodal silhouette joined with the object's own pixels of the
    scene render; visible where the scene render shows the object or nothing lies more than
    `VISIBILITY_TOL_MM` in front of it (bop_toolkit's depth-test visibility)."""
    full = amodal | own_pixels
    unoccluded = (scene_depth <= 0) | (scene_depth >= own_depth - VISIBILITY_TOL_MM)
    return full, full & (own_pixels | (amodal & unoccluded))


@dataclass(frozen=True)
class _View:
    """One camera of one recording: rig camera and its distortion warp."""

    cam_id: int
    camera: Camera
    maps: tuple[np.ndarray, np.ndarray] | None


def _sensor_images(
    cfg: SynthConfig,
    rgb: np.ndarray,
    depth: np.ndarray,
    metal: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """The rendered image and depth as the sensors give them (the domain's noise and
    effects; glare dropout on metal in domain "or")."""
    if cfg.domain == "or":
        od = cfg.or_domain
        rgb_s = apply_rgb_sensor(rgb, rng, cfg.rgb_noise, od.rgb_effects)
        depth_s = apply_depth_sensor(depth, metal, rng, od.depth_noise, od.depth_effects)
        depth_s = or_domain.drop_glare(depth_s, rgb, metal, rng, od)
    else:
        hard = cfg.hard_effects if cfg.hard else None
        rgb_s = apply_rgb_sensor(rgb, rng, cfg.rgb_noise, hard)
        depth_s = apply_depth_sensor(depth, metal, rng, cfg.depth_noise, hard)
    return rgb_s, depth_s


def _instance_gt(
    scene: Recording,
    amodal: Sequence[tuple[np.ndarray, np.ndarray] | None],
    view: _View,
    depth: np.ndarray,
    instance: np.ndarray,
    T_cw: np.ndarray,
) -> tuple[list[tuple[int, np.ndarray]], list[np.ndarray], list[np.ndarray]]:
    """Ground truth of the tracks in view: (obj_id, T_cam_from_obj) and the full and visible
    masks on the (distorted) image grid, per instance."""
    gt: list[tuple[int, np.ndarray]] = []
    masks: list[np.ndarray] = []
    masks_visib: list[np.ndarray] = []
    for tr, am in zip(scene.tracks, amodal, strict=True):
        if am is None:
            continue
        m = _warp(am[0], view.maps, nearest=True)
        if not m.any():
            continue
        own_depth = _warp(am[1], view.maps, nearest=True)
        full, visib = _gt_masks(m, own_depth, depth, np.isin(instance, tr.instance_ids))
        gt.append((tr.asset.inst.obj_id, T_cw @ tr.body.T_world_from_obj))
        masks.append(full)
        masks_visib.append(visib)
    return gt, masks, masks_visib


def _render_view(
    renderer: Renderer,
    writer: BopMultiViewWriter,
    cfg: SynthConfig,
    scene: Recording,
    bodies: Sequence[Body],
    view: _View,
    rec: int,
    frame: int,
    real: _RealView | None = None,
) -> int:
    """Render, degrade and write one image; returns its number of ground-truth instances."""
    cam = view.camera
    ideal = cam.undistorted()
    T_cw = cam.T_cam_from_world
    items = [
        RenderItem(key, T_cw @ b.T_world_from_obj, iid) for b in bodies for key, iid, _ in b.parts
    ]
    metal_ids = [iid for b in bodies for _, iid, metal in b.parts if metal]
    r = renderer.render(
        items, ideal, rgb=True, light=scene.light_for(T_cw), background=scene.background
    )
    if r.rgb is None:
        raise RuntimeError("the renderer returned no colour image")
    amodal = _amodal(renderer, ideal, scene.tracks)
    rgb_ideal = r.rgb
    if real is not None and real.exposure:
        rgb_ideal = _exposure_rgb(renderer, scene, ideal, real, r.rgb)
    rgb = _warp(rgb_ideal, view.maps, nearest=False)
    depth = _warp(r.depth, view.maps, nearest=True)
    instance = _warp(r.instance, view.maps, nearest=True)

    rng = rng_stream(cfg.seed, STREAM_SENSOR, rec, frame, view.cam_id)
    metal = np.isin(instance, metal_ids)
    rgb_s, depth_s = _sensor_images(cfg, rgb, depth, metal, rng)
    gt, masks, masks_visib = _instance_gt(scene, amodal, view, depth, instance, T_cw)
    offset = _jitter_us(cfg, rec, frame, view.cam_id) + (real.sync_us if real else 0)
    writer.add_image(
        scene_id_of(rec, view.cam_id),
        frame,
        real.written if real is not None else cam,
        rgb_s,
        depth_s,
        frame * cfg.frame_period_us + offset,
        gt=gt,
        masks=masks,
        masks_visib=masks_visib,
    )
    return len(gt)


def _jitter_us(cfg: SynthConfig, rec: int, frame: int, cam_id: int) -> int:
    """Capture time jitter of one image, [0, time_jitter_us) microseconds."""
    t_rng = rng_stream(cfg.seed, STREAM_TIME, rec, frame, cam_id)
    return int(t_rng.integers(0, cfg.time_jitter_us)) if cfg.time_jitter_us > 0 else 0


@dataclass(frozen=True)
class _RealView:
    """Real-rig state of one camera in one frame: the camera as written, its capture offset
    and the exposure (callables that move the scene to 3 times across it; the last one back
    to the capture time)."""

    written: Camera
    sync_us: int
    exposure: tuple[Callable[[], None], ...] = ()


def _exposure_rgb(
    renderer: Renderer, scene: Recording, ideal: Camera, real: _RealView, rgb_now: np.ndarray
) -> np.ndarray:
    """Motion-blurred colour image: the mean of renders across the exposure."""
    T_cw = ideal.T_cam_from_world
    acc = rgb_now.astype(np.float32)
    for move in real.exposure[:-1]:
        move()
        items = [
            RenderItem(key, T_cw @ b.T_world_from_obj, iid)
            for b in scene.bodies()
            for key, iid, _ in b.parts
        ]
        out = renderer.render(
            items, ideal, rgb=True, light=scene.light_for(T_cw), background=scene.background
        )
        assert out.rgb is not None
        acc += out.rgb.astype(np.float32)
    real.exposure[-1]()
    return np.clip(np.rint(acc / len(real.exposure)), 0, 255).astype(np.uint8)


def _real_rig_recording(
    renderer: Renderer,
    writer: BopMultiViewWriter,
    cfg: SynthConfig,
    scene: Recording,
    views: Sequence[_View],
    rec: int,
    step: Callable[[Recording, np.random.Generator, SynthConfig], None],
    progress: Callable[[], None],
) -> tuple[int, dict[int, tuple[np.ndarray, int]]]:
    """Render one recording with real-rig errors (`synth_real_rig`); returns its ground-truth
    instance count and per camera (T_written_from_true, sync offset us)."""
    rr = cfg.real_rig
    assert rr is not None
    frames = [real_rig.snapshot(scene)]
    for f in range(1, cfg.frames + 1):  # one frame more: the last frame's views interpolate
        step(scene, rng_stream(cfg.seed, STREAM_MOTION, rec, f), cfg)
        frames.append(real_rig.snapshot(scene))
    injected = {
        v.cam_id: (
            real_rig.extrinsic_error(cfg.seed, rec, v.cam_id, rr),
            real_rig.sync_offset_us(cfg.seed, rec, v.cam_id, rr),
        )
        for v in views
    }
    n = 0
    period = float(cfg.frame_period_us)
    for f in range(cfg.frames):
        for view in views:
            D, sync = injected[view.cam_id]
            alpha = (sync + _jitter_us(cfg, rec, f, view.cam_id)) / period
            moves: tuple[Callable[[], None], ...] = ()
            if rr.exposure_us > 0:
                half = 0.5 * rr.exposure_us / period
                moves = tuple(
                    functools.partial(real_rig.set_time, scene, frames, f, alpha + d)
                    for d in (-half, half, 0.0)
                )
            real_rig.set_time(scene, frames, f, alpha)
            real = _RealView(real_rig.written_camera(view.camera, D), sync, moves)
            n += _render_view(renderer, writer, cfg, scene, scene.bodies(), view, rec, f, real)
            progress()
    return n, injected


def _rig(cfg: SynthConfig, rec: int) -> list[_View]:
    """The recording's cameras: nominal rig jittered by per-camera streams (a camera's pose
    does not depend on which other cameras are rendered)."""
    p = cfg.rig_perturbation
    site = np.zeros(3)
    site[:2] = rng_stream(cfg.seed, STREAM_RIG, rec, len(MVPSP_RIG)).uniform(
        -p.site_mm, p.site_mm, 2
    )
    views = []
    for c in sorted(int(c) for c in cfg.cameras):
        cam = make_rig_camera(
            c,
            cfg.width,
            cfg.height,
            rng_stream(cfg.seed, STREAM_RIG, rec, c),
            site_mm=(float(site[0]), float(site[1]), 0.0),
            perturbation=p,
            distortion=cfg.distortion,
        )
        views.append(_View(c, cam, _distortion_maps(cam)))
    return views


def _write_models(
    out: Path, writer: BopMultiViewWriter, cfg: SynthConfig, reg_inst: Sequence[Instrument]
) -> None:
    """The registered instruments' PLYs (with textures) under `out/models` and models_info
    (the real rig's registered models when `cfg.real_rig`); a copy as models_eval when
    `cfg.models_eval`."""
    models_dir = out / "models"
    models_dir.mkdir(parents=True, exist_ok=True)
    # the PLY (and its texture PNG, named after it) is written at its final name first:
    # a callable PlySource would be called with a temporary path
    written = reg_inst
    if cfg.real_rig is not None:
        written = [real_rig.registered_model(i, cfg.seed, cfg.real_rig) for i in reg_inst]
    models = [
        (i.obj_id, i.info, save_instrument_ply(i, models_dir / f"obj_{i.obj_id:06d}.ply"))
        for i in written
    ]
    writer.write_models(models)
    if cfg.models_eval:
        shutil.copytree(models_dir, out / "models_eval", dirs_exist_ok=True)


def generate_dataset(
    out_dir: Path | str,
    config: SynthConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
    motion: Callable[[Recording, np.random.Generator, SynthConfig], None] | None = None,
) -> SynthSummary:
    """Render and write a synthetic MVPSP-style BOP dataset (see the module docstring).

    Args:
        out_dir: dataset root (created); must not already hold scenes of `config.split`.
        config: what to render; None = `SynthConfig()`.
        progress: called as progress(images_done, images_total) after every image.
        motion: moves a recording by one frame, `motion(scene, rng, config)`; None =
            `synth_recording.advance` (small random motion; see `toolsight.data.synth.sequence`
            for tracking sequences), in domain "or" `or_domain.advance` (lying objects stay).

    Returns:
        `SynthSummary` (counts, wall time, registered instruments).

    Raises:
        ValueError: invalid config (the message names the field), or `out_dir` already holds
            a dataset.
        RendererUnavailableError: no EGL context could be created.
    """
    cfg = config if config is not None else SynthConfig()
    t0 = time.perf_counter()
    out = Path(out_dir)
    existing = sorted((out / cfg.split).glob("*/scene_camera.json"))
    if existing:
        raise ValueError(
            f"out_dir {out} already holds a dataset ({existing[0]}); use an empty folder"
        )
    if cfg.domain == "or":
        reg_inst, reg_look, other_inst = or_domain.select_instruments(cfg.instruments)
    else:
        reg_inst, other_inst = _select_instruments(cfg.instruments, cfg.hard)
        reg_look = reg_inst
    writer = BopMultiViewWriter(out, split=cfg.split, depth_scale=0.1, image_ext=cfg.image_ext)
    renderer = create_renderer("egl", near=50.0, far=12000.0)
    n_images = n_instances = 0
    total = cfg.recordings * cfg.frames * len(cfg.cameras)
    try:
        _write_models(out, writer, cfg, reg_inst)
        build, default_motion = build_recording, advance
        registered: list[InstrumentAsset]
        others: list[InstrumentAsset]
        if cfg.domain == "or":
            registered = [or_domain.upload_instrument(renderer, i, "reg") for i in reg_look]
            others = [or_domain.upload_instrument(renderer, i, "oth") for i in other_inst]
            build, default_motion = or_domain.build_recording, or_domain.advance
        else:
            registered = [upload_instrument(renderer, i, "reg", cfg.hard) for i in reg_inst]
            others = [upload_instrument(renderer, i, "oth", cfg.hard) for i in other_inst]
        injected: dict[int, dict[int, tuple[np.ndarray, int]]] = {}
        step = motion or default_motion
        for rec in range(cfg.recordings):
            views = _rig(cfg, rec)
            scene = build(rec, cfg, renderer, registered, others)
            if cfg.real_rig is not None:

                def done() -> None:
                    nonlocal n_images
                    n_images += 1
                    if progress is not None:
                        progress(n_images, total)

                n_rec, injected[rec] = _real_rig_recording(
                    renderer, writer, cfg, scene, views, rec, step, done
                )
                n_instances += n_rec
            for f in range(cfg.frames if cfg.real_rig is None else 0):
                if f > 0:
                    step(scene, rng_stream(cfg.seed, STREAM_MOTION, rec, f), cfg)
                bodies = scene.bodies()
                for view in views:
                    n_instances += _render_view(renderer, writer, cfg, scene, bodies, view, rec, f)
                    n_images += 1
                    if progress is not None:
                        progress(n_images, total)
            for key in scene.keys:
                renderer.remove_mesh(key)
        writer.finish()
        if cfg.domain == "or":
            or_domain.write_domain_note(out)
        if cfg.real_rig is not None:
            real_rig.write_real_rig_json(out, cfg.real_rig, injected)
    finally:
        renderer.release()
    return SynthSummary(
        out_dir=out,
        n_images=n_images,
        n_instances=n_instances,
        seconds=time.perf_counter() - t0,
        instruments=tuple((i.obj_id, i.name) for i in reg_inst),
    )
