"""The generator's settings: `SynthConfig` (every dataset option) and `OrDomain` (what domain
"or" changes), with the tuning / held-out seed splits. Kept apart from the generator modules so
that they can all read the settings without importing each other."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from toolsight.config_checks import check_fraction
from toolsight.data.synth.rig import MVPSP_RIG, RigPerturbation
from toolsight.data.synth.sensor import DepthNoise, HardEffects, RgbNoise


@dataclass(frozen=True)
class RealRig:
    """What a real rig gets wrong (defaults: the errors measured in issue 15).

    Attributes:
        extrinsic_deg: rotation error of every camera's written extrinsics, degrees.
        extrinsic_mm: translation error of every camera's written extrinsics, mm.
        model_scale: relative scale error of the registered model (0.005 = 0.5 %).
        surface_mm: amplitude of the smooth surface deviation of the registered model, mm.
        missing_tip_mm: the registered model's tip along its longest axis is this much
            shorter than the imaged instrument's, mm (0 = nothing missing).
        sync_offset_us: per-camera capture offsets are drawn in [0, value), microseconds;
            with `SynthConfig.time_jitter_us` they stay below 8 ms.
        exposure_us: motion-blur exposure, microseconds (0 = no blur).
    """

    extrinsic_deg: float = 0.15
    extrinsic_mm: float = 1.5
    model_scale: float = 0.005
    surface_mm: float = 0.4
    missing_tip_mm: float = 0.0
    sync_offset_us: int = 5000
    exposure_us: int = 0

    def __post_init__(self) -> None:
        for name in ("extrinsic_deg", "extrinsic_mm", "surface_mm", "missing_tip_mm"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"real_rig.{name} must be finite and >= 0, got {v}")
        if not -0.2 < self.model_scale < 0.2:
            raise ValueError(f"real_rig.model_scale must be in (-0.2, 0.2), got {self.model_scale}")
        if not 0 <= self.sync_offset_us < 8000:
            raise ValueError(
                f"real_rig.sync_offset_us must be in [0, 8000), got {self.sync_offset_us}"
            )
        if not 0 <= self.exposure_us <= 30000:
            raise ValueError(f"real_rig.exposure_us must be in [0, 30000], got {self.exposure_us}")


#: Background kinds of domain "or" (one drawn per recording).
OR_BACKGROUNDS: tuple[str, ...] = ("drape", "tray", "towel")


def _default_depth_noise() -> DepthNoise:
    return DepthNoise(sigma_at_1m_mm=1.2, dropout=0.008, metal_dropout=0.3)


def _default_rgb_effects() -> HardEffects:
    return HardEffects(dark_prob=0.15, dark_gain=(0.35, 0.6), bright_prob=0.0, motion_blur_prob=0.0)


def _default_depth_effects() -> HardEffects:
    return HardEffects(
        metal_blob_fraction=0.3, metal_blob_scale_px=6.0, multipath_bias_mm=(1.0, 6.0)
    )


@dataclass(frozen=True)
class OrDomain:
    """What domain "or" changes (`SynthConfig.or_domain`; unused in the standard domain).

    The clutter and hand counts, held-instrument pose and hold settings, motion, RGB sensor
    noise, rig and timing of `SynthConfig` apply to both domains; its `instruments_per_frame`,
    `air_prob`, `fold_mm`, `depth_noise`, `poles`, `hard_poles` and `hard_effects` are
    standard-only (the fields below replace them here; there are no poles).

    Attributes:
        instruments_per_frame: (min, max) registered instruments per recording (more than in
            the standard domain, so that they lie on each other).
        air_prob: probability that an instrument is held above the site instead of lying.
        backgrounds: kinds drawn per recording (uniformly): "drape" (drape only), "tray" (a
            steel instrument tray on the drape, instruments in it), "towel" (a patterned towel
            on the drape).
        fold_mm: amplitude of the drape's folds, mm.
        flat_radius_mm: radius around the site within which the folds are damped, mm.
        stack_prob: probability that a lying instrument (or unregistered design) is put down
            on top of something already lying (an instrument, clutter, the tray rim) instead
            of on a free spot.
        lamp_elevation_deg: (min, max) elevation of the OR lamp (a directional key light).
        lamp_diffuse, lamp_ambient: (min, max) intensities of the lamp and the ambient light.
        rgb_effects: exposure effects of the colour images (dark frames; `HardEffects`, of which
            only the exposure and motion blur fields are used).
        depth_noise: depth sensor model (more dropouts on metal than the standard one).
        depth_effects: clustered dropouts and multipath bias on metal (`HardEffects`, of which
            only the metal fields are used).
        glare_level: a metal pixel whose rendered colour reaches this (any channel, 0-255) is a
            specular highlight ...
        glare_dropout: ... and loses its depth with this probability.
    """

    instruments_per_frame: tuple[int, int] = (2, 4)
    air_prob: float = 0.2
    backgrounds: tuple[str, ...] = OR_BACKGROUNDS
    fold_mm: float = 22.0
    flat_radius_mm: float = 140.0
    stack_prob: float = 0.6
    lamp_elevation_deg: tuple[float, float] = (65.0, 89.0)
    lamp_diffuse: tuple[float, float] = (0.95, 1.25)
    lamp_ambient: tuple[float, float] = (0.08, 0.18)
    rgb_effects: HardEffects = field(default_factory=_default_rgb_effects)
    depth_noise: DepthNoise = field(default_factory=_default_depth_noise)
    depth_effects: HardEffects = field(default_factory=_default_depth_effects)
    glare_level: int = 240
    glare_dropout: float = 0.85

    def __post_init__(self) -> None:
        kinds = tuple(self.backgrounds)
        if (
            not kinds
            or len(set(kinds)) != len(kinds)
            or any(k not in OR_BACKGROUNDS for k in kinds)
        ):
            raise ValueError(
                f"or_domain.backgrounds must be distinct kinds of {OR_BACKGROUNDS}, got {kinds!r}"
            )
        lo, hi = self.instruments_per_frame
        if not 1 <= lo <= hi:
            raise ValueError(
                f"or_domain.instruments_per_frame must be (min, max) with 1 <= min <= max, "
                f"got {(lo, hi)}"
            )
        for name in ("air_prob", "stack_prob", "glare_dropout"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"or_domain.{name} must be in [0, 1], got {v}")
        for name in ("lamp_elevation_deg", "lamp_diffuse", "lamp_ambient"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(
                    f"or_domain.{name} must be (min, max) with 0 <= min <= max, got {(lo, hi)}"
                )
        if self.lamp_elevation_deg[1] > 90.0:
            raise ValueError(
                f"or_domain.lamp_elevation_deg must be <= 90, got {self.lamp_elevation_deg}"
            )
        if self.fold_mm < 0 or self.flat_radius_mm <= 0:
            raise ValueError(
                f"or_domain.fold_mm must be >= 0 and flat_radius_mm > 0, got "
                f"{self.fold_mm}, {self.flat_radius_mm}"
            )


#: Seeds of the tuning split (datasets used while developing / tuning a method).
TUNING_SEEDS: range = range(1, 100)
#: Seeds of the held-out split (report final numbers only on these; never tune on them).
HELD_OUT_SEEDS: range = range(1000, 2000)
#: Names accepted by `SynthConfig.domain`.
DOMAINS: tuple[str, ...] = ("standard", "or")


@dataclass(frozen=True)
class SynthConfig:
    """What `generate_dataset` renders.

    Attributes:
        recordings: number of recordings (each: one static rig, one scene).
        frames: frames per recording (multi-view samples), 33.3 ms apart.
        width, height: image size, pixels (focal lengths scale with width / 640).
        seed: master seed; see `TUNING_SEEDS` / `HELD_OUT_SEEDS`.
        instruments: registered instruments by bundled name, obj_id, or split name ("tuning",
            "held_out", "all"); None = the 8 tuning instruments.
            Bundled instruments not listed appear as unregistered distractors.
            Domain "or": its design names (`toolsight.instruments.or_set.OR_NAMES`), obj_ids
            21..26 or "all"; None = all six.
        hard: hard mode (see the module docstring); domain "standard" only.
        split: BOP split folder.
        cameras: rig cameras to render (subset of 0..4); the others are not rendered, and the
            images of a camera do not depend on which other cameras are rendered.
        instruments_per_frame: (min, max) registered instruments per recording (present in
            every frame of it), at most one instance each.
        air_prob: probability that an instrument is held above the drape instead of lying.
        air_height_mm: (min, max) height of a held instrument's lowest point above the drape.
        air_pitch_deg: (min, max) tilt of a held instrument's long axis, degrees.
        hold_prob: probability that a held instrument has a gloved hand on it.
        motion_mm, motion_deg: per-frame motion of instruments (sigma per axis), mm / degrees.
        distractors: (min, max) unregistered objects on the drape per recording.
        poles: (min, max) tripod-leg-like poles per recording (normal mode: beside the table).
        hard_poles: (min, max) steel poles standing on the drape near the site in hard mode.
        occluders: (min, max) free gloved hands above the site per recording.
        glove_clearance_mm: horizontal distance a free hand's palm centre keeps from every
            registered instrument, mm (hands occlude parts of instruments, not whole ones).
        site_radius_mm: (x, y) half size of the area where registered instruments are placed.
        rgb_noise, depth_noise: sensor models.
        hard_effects: hard-mode degradations (used only when `hard`).
        distortion: 0 = ideal pinhole cameras; > 0 = small lens distortion (~1: k1 ~ -0.1),
            rendered by warping the ideal images.
        frame_period_us: time between frames, microseconds.
        time_jitter_us: per-camera capture time jitter, [0, value) microseconds (< 8 ms).
        rig_perturbation: per-recording jitter of the rig.
        drape_texture_px: width of the drape texture (texels over ~2.6 m of cloth).
        fold_mm: amplitude of the drape's folds away from the site, mm.
        domain: "standard" (this generator as it always was) or "or" (the second validation
            domain, see the module docstring; never tune on it).
        or_domain: what domain "or" changes (`OrDomain`); unused in "standard". In
            domain "or" its fields replace instruments_per_frame, air_prob, fold_mm and
            depth_noise; poles, hard_poles and hard_effects do not apply there.
        real_rig: None = exact extrinsics, models and synchronisation (as always); a
            `RealRig` = the errors of a real rig: wrong written extrinsics,
            a registered model that differs from the imaged one, per-camera capture offsets
            with moving instruments, optional motion blur (ground truth in the true camera
            frames; what was injected goes to real_rig.json).
        image_ext: ".png" (lossless) or ".jpg" (as the published MVPSP tree) for rgb/.
        models_eval: also write `models_eval/` (a copy of `models/`) as the MVPSP reference
            loader reads it.
    """

    recordings: int = 4
    frames: int = 5
    width: int = 640
    height: int = 480
    seed: int = 1
    instruments: tuple[str | int, ...] | None = None
    hard: bool = False
    split: str = "test"
    cameras: tuple[int, ...] = (0, 1, 2, 3, 4)
    instruments_per_frame: tuple[int, int] = (1, 3)
    air_prob: float = 0.35
    air_height_mm: tuple[float, float] = (30.0, 200.0)
    air_pitch_deg: tuple[float, float] = (10.0, 55.0)
    hold_prob: float = 0.6
    motion_mm: float = 2.0
    motion_deg: float = 1.5
    distractors: tuple[int, int] = (1, 4)
    poles: tuple[int, int] = (0, 2)
    hard_poles: tuple[int, int] = (1, 3)
    occluders: tuple[int, int] = (0, 2)
    glove_clearance_mm: float = 60.0
    site_radius_mm: tuple[float, float] = (200.0, 150.0)
    rgb_noise: RgbNoise = field(default_factory=RgbNoise)
    depth_noise: DepthNoise = field(default_factory=DepthNoise)
    hard_effects: HardEffects = field(default_factory=HardEffects)
    distortion: float = 0.0
    frame_period_us: int = 33333
    time_jitter_us: int = 2500
    rig_perturbation: RigPerturbation = field(default_factory=RigPerturbation)
    drape_texture_px: int = 1024
    fold_mm: float = 8.0
    domain: str = "standard"
    or_domain: OrDomain = field(default_factory=OrDomain)
    real_rig: RealRig | None = None
    image_ext: str = ".png"
    models_eval: bool = False

    def __post_init__(self) -> None:
        if self.image_ext not in (".png", ".jpg"):
            raise ValueError(f"image_ext must be '.png' or '.jpg', got {self.image_ext!r}")
        if self.real_rig is not None:
            if not isinstance(self.real_rig, RealRig):
                raise ValueError(f"real_rig must be a RealRig or None, got {self.real_rig!r}")
            if self.time_jitter_us + self.real_rig.sync_offset_us >= 8000:
                raise ValueError(
                    f"time_jitter_us ({self.time_jitter_us}) + real_rig.sync_offset_us "
                    f"({self.real_rig.sync_offset_us}) must stay below 8000 (one frame set)"
                )
        if self.domain not in DOMAINS:
            raise ValueError(
                f"domain must be one of {', '.join(repr(d) for d in DOMAINS)}; got {self.domain!r}"
            )
        if self.domain == "or" and self.hard:
            raise ValueError(
                "hard applies to domain 'standard' only; domain 'or' has its own look "
                "(SynthConfig.or_domain)"
            )
        if not isinstance(self.or_domain, OrDomain):
            raise ValueError(f"or_domain must be a OrDomain, got {self.or_domain!r}")
        for name in ("recordings", "frames"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.width < 32 or self.height < 32:
            raise ValueError(f"width and height must be >= 32, got {self.width}x{self.height}")
        cams = tuple(int(c) for c in self.cameras)
        if (
            not cams
            or len(set(cams)) != len(cams)
            or any(not 0 <= c < len(MVPSP_RIG) for c in cams)
        ):
            raise ValueError(
                f"cameras must be distinct ids in [0, {len(MVPSP_RIG)}), got {self.cameras!r}"
            )
        for name in ("instruments_per_frame", "distractors", "poles", "hard_poles", "occluders"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be (min, max) with 0 <= min <= max, got {(lo, hi)}")
        if self.instruments_per_frame[0] < 1:
            raise ValueError(
                f"instruments_per_frame min must be >= 1, got {self.instruments_per_frame}"
            )
        check_fraction(self, "air_prob", "hold_prob")
        lo, hi = self.air_height_mm
        if not 0 <= lo <= hi:
            raise ValueError(
                f"air_height_mm must be (min, max) with 0 <= min <= max, got {(lo, hi)}"
            )
        if not 0 <= self.time_jitter_us < 8000:
            raise ValueError(f"time_jitter_us must be in [0, 8000), got {self.time_jitter_us}")
        if self.frame_period_us <= self.time_jitter_us + 8000:
            raise ValueError(
                f"frame_period_us ({self.frame_period_us}) must exceed time_jitter_us + 8 ms"
            )
        if self.distortion < 0:
            raise ValueError(f"distortion must be >= 0, got {self.distortion}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
