"""A bundled set of procedurally generated, textured surgical instruments (no files needed).

Each instrument is built deterministically from swept superellipse parts (see `_shapes`) with
realistic sizes in mm, a 1024x1024 texture atlas (2x2 tiles: brushed steel, satin steel,
knurled grip, dark anodised) and per-face material labels (`Instrument.face_parts`, indexing
`PART_NAMES`). Frame: x along the instrument, y across, z its thickness (flat instruments lie
in the xy-plane); BOP-centred.

style="normal": grips in a per-instrument hue (`BUNDLED_GRIP_RGB`). style="steel" (hard mode):
grips in neutral grey `STEEL_GRIP_RGB` (tile = luminance x colour, so a grip can be recoloured
by the gain rgb / STEEL_GRIP_RGB), or in `grip_rgb` when given. The luminance noise is one
fixed-seed pattern shared by all instruments (parts sample it at their own offsets) and does
not depend on style or colour. Meshes returned by `bundled_instrument` are fresh array copies;
the texture image is shared with the cache: treat it as read-only.

Declared symmetries are exact in geometry and texture: the screwdriver is a surface of
revolution about x with turned (v-only) texture; forceps, needle holder and towel clamp are
built as one half plus its 180-degree rotation about x (the other half shares its UVs).

Splits: `BUNDLED_NAMES` (obj_ids 1..8) is the tuning set, the default everywhere;
`HELD_OUT_NAMES` (obj_ids 9..12, built in `_held_out`) must never be used while tuning
detection or pose methods, only for reporting. `ALL_NAMES` is both, in obj_id order.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace

import numpy as np
from PIL import Image

from toolsight.instruments._held_out import HELD_OUT_BUILDERS
from toolsight.instruments._meshops import copy_mesh
from toolsight.instruments._shapes import (
    DARK,
    GRIP,
    SATIN,
    STEEL,
    Build,
    Part,
    Placer,
    along_x,
    arc_length,
    arc_xz,
    asymmetric,
    bezier,
    circle_xy,
    dome,
    instrument_from_build,
    polyline,
    profile,
    semi_axes,
    sweep,
    taper_mm,
    turned,
    x_turned_pair,
    y_strip,
)
from toolsight.instruments.instrument import Instrument
from toolsight.instruments.model_info import ContinuousSymmetry

#: The tuning set (the default): bundled instrument names; obj_id = position + 1.
BUNDLED_NAMES: tuple[str, ...] = (
    "drill",
    "screwdriver",
    "scalpel",
    "forceps",
    "needle_holder",
    "retractor",
    "awl",
    "towel_clamp",
)

#: The held-out set, never used while tuning methods; obj_id = 9 + position.
HELD_OUT_NAMES: tuple[str, ...] = ("curette", "osteotome", "bone_rongeur", "suction_tube")

#: Every bundled instrument in obj_id order (obj_id = position + 1).
ALL_NAMES: tuple[str, ...] = BUNDLED_NAMES + HELD_OUT_NAMES

#: Names accepted by `bundled_instruments(split=...)`.
SPLITS: tuple[str, ...] = ("tuning", "held_out", "all")

#: Grip colour per instrument in style="normal" (RGB uint8).
BUNDLED_GRIP_RGB: dict[str, tuple[int, int, int]] = {
    "drill": (232, 118, 28),
    "screwdriver": (38, 88, 200),
    "scalpel": (40, 158, 78),
    "forceps": (128, 68, 172),
    "needle_holder": (212, 172, 52),
    "retractor": (188, 38, 44),
    "awl": (22, 148, 160),
    "towel_clamp": (204, 62, 142),
    "curette": (150, 196, 46),
    "osteotome": (84, 70, 200),
    "bone_rongeur": (70, 170, 230),
    "suction_tube": (150, 96, 56),
}

#: Grip colour in style="steel" when no grip_rgb is given.
STEEL_GRIP_RGB: tuple[int, int, int] = (120, 122, 126)

STYLES: tuple[str, ...] = ("normal", "steel")

_TILE = 512  # atlas tile size, px
_PX_PER_MM = 2.0  # texel density of the procedural textures
_PAD = 4  # px kept free at tile borders against bilinear bleeding


class _Atlas:
    """Places each part's mm UVs into its material's tile at a deterministic random offset."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.size = 2 * _TILE

    def place(self, part: Part) -> Part:
        uvmm = part.uv_mm
        lo = uvmm.min(axis=0)
        ext = uvmm.max(axis=0) - lo
        usable = _TILE - 2 * _PAD
        scale = min(_PX_PER_MM, *(usable / e for e in ext if e > 1e-9))
        room = usable - ext * scale
        offset = _PAD + self.rng.random(2) * room
        col, row = part.material % 2, part.material // 2
        px = col * _TILE + offset[0] + (uvmm[:, 0] - lo[0]) * scale
        py = row * _TILE + offset[1] + (uvmm[:, 1] - lo[1]) * scale
        part.uv = np.stack([px / self.size, 1.0 - py / self.size], axis=1)
        return part


def _smooth_noise(rng: np.random.Generator, coarse: tuple[int, int], size: int) -> np.ndarray:
    """(size, size) float32 noise with unit std, bicubically upsampled from `coarse` (rows,
    cols) samples: few rows and many columns give streaks along the image y axis."""
    small = rng.standard_normal(coarse, dtype=np.float32)
    img = Image.fromarray(small, mode="F").resize((size, size), Image.Resampling.BICUBIC)
    arr = np.asarray(img, dtype=np.float32)
    return arr / max(float(arr.std()), 1e-6)


@functools.lru_cache(maxsize=1)
def _knurl(size: int, period: float = 7.0) -> np.ndarray:
    """(size, size) float32 diamond knurl pattern in [-1, 1], `period` px (7 px = 3.5 mm)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    k = np.sin(2 * np.pi * (xx + yy) / period) * np.sin(2 * np.pi * (xx - yy) / period)
    k.setflags(write=False)
    return k


@functools.lru_cache(maxsize=1)
def _luminance(seed: int = 1234) -> np.ndarray:
    """(4, T, T) float32 relative brightness of the atlas tiles, shared by all instruments
    (each part samples it at its own offset): brushed steel (streaks along v), satin
    (fine isotropic grain), knurled grip, dark anodised."""
    rng = np.random.default_rng(seed)
    T = _TILE
    grain = rng.standard_normal((4, T, T), dtype=np.float32)
    lum = np.empty((4, T, T), dtype=np.float32)
    lum[0] = 1.0 + 0.07 * _smooth_noise(rng, (24, T), T) + 0.035 * _smooth_noise(rng, (6, 6), T)
    lum[0] += 0.02 * grain[0]
    lum[1] = 1.0 + 0.03 * _smooth_noise(rng, (T // 2, T // 2), T)
    lum[1] += 0.03 * _smooth_noise(rng, (5, 5), T) + 0.02 * grain[1]
    lum[2] = 1.0 + 0.10 * _knurl(T) + 0.04 * _smooth_noise(rng, (8, 8), T) + 0.03 * grain[2]
    lum[3] = 1.0 + 0.05 * _smooth_noise(rng, (32, T), T) + 0.04 * grain[3]
    lum.setflags(write=False)
    return lum


#: Base colours of the steel, satin and dark tiles (the grip tile takes the grip colour).
_TILE_RGB: dict[int, tuple[int, int, int]] = {
    STEEL: (172, 175, 180),
    SATIN: (196, 198, 202),
    DARK: (54, 56, 61),
}


@functools.lru_cache(maxsize=32)
def _tile(k: int, rgb: tuple[int, int, int]) -> np.ndarray:
    """(T, T, 3) uint8 tile k (a `PART_NAMES` index) in colour rgb: colour x luminance."""
    tile = _luminance()[k][..., None] * np.asarray(rgb, dtype=np.float32) + 0.5
    out = np.clip(tile, 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


def _texture(grip_rgb: tuple[int, int, int]) -> Image.Image:
    """The 1024x1024 RGB atlas: 2x2 tiles indexed like `PART_NAMES`."""
    T = _TILE
    out = np.empty((2 * T, 2 * T, 3), dtype=np.uint8)
    for k in range(4):
        r, c = k // 2, k % 2
        out[r * T : (r + 1) * T, c * T : (c + 1) * T] = _tile(
            k, grip_rgb if k == GRIP else _TILE_RGB[k]
        )
    return Image.fromarray(out, mode="RGB")


def _drill(at: Placer) -> Build:
    body_p = along_x(0.0, 145.0, 30)
    s = arc_length(body_p)
    a = np.minimum(dome(s, 18.0, 8.0, 26.0, "start"), profile(s, [0, 0.83, 1], [26, 26, 19]))
    b = np.minimum(dome(s, 18.0, 9.0, 30.0, "start"), profile(s, [0, 0.79, 1], [30, 30, 20]))
    body = sweep(body_p, np.stack([a, b], 1), material=SATIN, segments=32, power=2.6)
    grip_p = polyline([[52.0, 0.0, -15.0], [32.0, 0.0, -112.0]], 16)
    grip = sweep(
        grip_p,
        semi_axes(grip_p, (21, 18.5), 16.0),
        material=GRIP,
        segments=28,
        up=(0.0, 1.0, 0.0),
        power=2.4,
    )
    battery = sweep(
        along_x(8.0, 88.0, 8, z=-122.0), (31.0, 13.0), material=DARK, segments=28, power=5.0
    )
    trig_p = bezier(
        [[67.0, 0.0, -25.0], [77.0, 0.0, -38.0], [71.0, 0.0, -52.0], [61.0, 0.0, -58.0]], 10
    )
    trigger = sweep(trig_p, (3.5, 5.0), material=DARK, segments=12, up=(0.0, 1.0, 0.0), power=2.5)
    chuck_p = along_x(142.0, 182.0, 10)
    sc = arc_length(chuck_p)
    chuck = sweep(
        chuck_p,
        profile(sc, [0, 0.3, 0.35, 0.8, 1.0], [14.5, 14.5, 12.0, 11.0, 9.0]),
        material=STEEL,
        segments=28,
    )
    bit_p = along_x(179.0, 260.0, 12)
    sb = arc_length(bit_p)
    bit = sweep(
        bit_p, profile(sb, [0, 0.925, 1.0], [1.75, 1.75, 0.15]), material=STEEL, segments=12
    )
    return asymmetric(at, (body, grip, battery, trigger, chuck, bit))


def _screwdriver(at: Placer) -> Build:
    hp = along_x(0.0, 100.0, 50)
    s = arc_length(hp)
    r = dome(s, 8.0, 4.0, 14.0, "start")
    groove = np.where((s > 18) & (s < 82), np.cos((s - 18) / 64 * 8 * np.pi) * 0.5 + 0.5, 1.0)
    r = r - 1.1 * (1.0 - groove)
    r = np.minimum(r, profile(s, [0, 0.85, 1.0], [14, 14, 9]))
    handle = sweep(hp, r, material=GRIP, segments=32, turned=True)
    fp = along_x(97.0, 110.0, 6)
    ferrule = turned(fp, [0, 1], [9.0, 5.5], material=SATIN, segments=32)
    shaft = sweep(along_x(108.0, 188.0, 8), 3.0, material=STEEL, segments=24, turned=True)
    tp = along_x(188.0, 200.0, 5)
    tip = turned(tp, [0, 1], [3.0, 0.6], material=STEEL, segments=24)
    parts = [at.place(p) for p in (handle, ferrule, shaft, tip)]
    return parts, [], [ContinuousSymmetry((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))]


def _scalpel(at: Placer) -> Build:
    hp = along_x(0.0, 108.0, 26)
    s = arc_length(hp)
    a = np.minimum(
        dome(s, 4.0, 2.0, 6.0, "start"),
        np.interp(s, [0, 15, 70, 90, 108], [5.4, 5.4, 5.0, 4.0, 4.2]),
    )
    handle = sweep(
        hp, np.stack([a, profile(s, [0, 1], [2.0, 1.8])], 1), material=GRIP, segments=20, power=3.0
    )
    neck = sweep(along_x(104.0, 122.0, 4), (3.3, 1.0), material=STEEL, segments=16, power=4.0)
    t = np.linspace(0.0, 1.0, 20)
    top = 2.6 - 0.8 * t**4
    width = 8.0 * (1.0 - t**2.5) ** 0.55 + 0.25
    bp = np.stack([119.0 + 31.0 * t, top - width / 2, np.zeros_like(t)], 1)
    blade = sweep(
        bp, np.stack([width / 2, np.full_like(t, 0.35)], 1), material=STEEL, segments=16, power=8.0
    )
    return asymmetric(at, (handle, neck, blade))


def _forceps(at: Placer) -> Build:
    tp = bezier([[0.0, 0.0, 1.6], [50.0, 0.0, 3.4], [110.0, 0.0, 5.6], [150.0, 0.0, 4.2]], 30)
    s = arc_length(tp)
    half_w = profile(s, [0, 0.3, 0.6, 1.0], [4.3, 4.8, 3.0, 0.9])
    tine = y_strip(tp, 1.2, half_w, material=STEEL, segments=16, power=4.0)
    sl = slice(9, 19)
    sleeve = y_strip(tp[sl], 1.75, half_w[sl] + 0.5, material=GRIP, segments=16, power=3.0)
    block = sweep(
        along_x(-1.0, 13.0, 4), (4.4, 3.0), material=STEEL, segments=20, power=4.0, turned=True
    )
    half = [at.place(p) for p in (tine, sleeve)]
    return x_turned_pair(half, [at.place(block)])


def _ring_clamp(
    at: Placer,
    *,
    ring_c: tuple[float, float],
    ring_r: float,
    ring_ab: tuple[float, float],
    shank_ctrl: list[list[float]],
    shank_a: tuple[float, float],
    shank_b: tuple[float, float],
    tab: tuple[list[float], list[float]],
    lock_x: tuple[float, float],
    lock_ab: tuple[float, float],
    jaw_half: Part | None,
    jaw_shared: Part | None,
) -> Build:
    """A ring-handled clamp: one half (ring, shank, ratchet tab, optional jaw) plus its rotation
    by 180 degrees about x, and a shared box lock (and optional shared straight jaws)."""
    ring = sweep(
        circle_xy(ring_c[0], ring_c[1], ring_r, 32),
        ring_ab,
        material=GRIP,
        segments=10,
        closed=True,
    )
    sp = bezier(shank_ctrl, 22)
    shank = sweep(sp, semi_axes(sp, shank_a, shank_b), material=STEEL, segments=12, power=3.0)
    tab_part = sweep(
        polyline([tab[0], tab[1]], 4), (1.4, 0.9), material=SATIN, segments=10, power=3.0
    )
    lock = sweep(
        along_x(lock_x[0], lock_x[1], 5),
        lock_ab,
        material=SATIN,
        segments=20,
        power=5.0,
        turned=True,
    )
    half = [ring, shank, tab_part] + ([jaw_half] if jaw_half is not None else [])
    half = [at.place(p) for p in half]
    shared = [lock] + ([jaw_shared] if jaw_shared is not None else [])
    return x_turned_pair(half, [at.place(p) for p in shared])


def _needle_holder(at: Placer) -> Build:
    jp = along_x(122.0, 160.0, 10)
    jaws = sweep(
        jp,
        semi_axes(jp, (3.0, 1.4), (2.5, 1.3)),
        material=STEEL,
        segments=16,
        power=3.0,
        turned=True,
    )
    return _ring_clamp(
        at,
        ring_c=(11.0, 16.0),
        ring_r=9.0,
        ring_ab=(2.2, 2.0),
        shank_ctrl=[[19.5, 13.0, 0.0], [50.0, 10.0, 0.0], [88.0, 4.0, 0.0], [112.0, 1.6, 0.0]],
        shank_a=(1.9, 2.6),
        shank_b=(1.9, 2.4),
        tab=([26.0, 12.3, 1.0], [32.0, -1.5, 1.0]),
        lock_x=(108.0, 124.0),
        lock_ab=(5.2, 3.0),
        jaw_half=None,
        jaw_shared=jaws,
    )


def _towel_clamp(at: Placer) -> Build:
    jp = bezier([[86.0, 1.2, 0.0], [99.0, 16.0, 0.0], [121.0, 14.0, 0.0], [128.5, 0.6, 0.0]], 26)
    jaw = sweep(jp, semi_axes(jp, (2.0, 0.25), (1.7, 0.3)), material=STEEL, segments=12, power=2.5)
    return _ring_clamp(
        at,
        ring_c=(9.0, 13.5),
        ring_r=7.5,
        ring_ab=(1.8, 1.7),
        shank_ctrl=[[15.8, 10.3, 0.0], [40.0, 8.0, 0.0], [64.0, 3.0, 0.0], [80.0, 1.4, 0.0]],
        shank_a=(1.6, 2.3),
        shank_b=(1.6, 2.0),
        tab=([20.0, 9.9, 0.9], [25.0, -1.2, 0.9]),
        lock_x=(77.0, 89.0),
        lock_ab=(4.6, 2.5),
        jaw_half=jaw,
        jaw_shared=None,
    )


def _retractor(at: Placer) -> Build:
    pieces = [
        polyline([[3.0, 0.0, -24.0], [3.0, 0.0, -6.0]], 6),
        arc_xz(9.0, -6.0, 6.0, 180.0, 90.0, 7)[1:],
        polyline([[9.0, 0.0, 0.0], [191.0, 0.0, 0.0]], 19)[1:],
        arc_xz(191.0, -6.0, 6.0, 90.0, 0.0, 7)[1:],
        polyline([[197.0, 0.0, -6.0], [197.0, 0.0, -30.0]], 8)[1:],
    ]
    bp = np.concatenate(pieces)
    s = arc_length(bp)
    L = s[-1]
    half_w = np.interp(s, [0, 14, 30, L - 34, L - 16, L], [10.0, 10.0, 6.5, 6.5, 12.5, 12.5])
    bar = y_strip(bp, 1.25, half_w, material=STEEL, segments=16, power=6.0)
    sp = along_x(55.0, 145.0, 12)
    ss = arc_length(sp)
    sleeve = sweep(
        sp,
        np.stack(
            [
                np.minimum(dome(ss, 4.0, 7.5, 9.0, "start"), dome(ss, 4.0, 7.5, 9.0, "end")),
                np.minimum(dome(ss, 4.0, 2.6, 3.8, "start"), dome(ss, 4.0, 2.6, 3.8, "end")),
            ],
            1,
        ),
        material=GRIP,
        segments=24,
        power=3.0,
    )
    return asymmetric(at, (bar, sleeve))


def _awl(at: Placer) -> Build:
    hp = along_x(0.0, 78.0, 40)
    s = arc_length(hp)
    r = dome(s, 4.0, 1.5, 4.5, "start")
    r = r - np.where(
        (s > 14) & (s < 62), 0.3 * (0.5 - 0.5 * np.cos((s - 14) / 48 * 12 * np.pi)), 0.0
    )
    r = np.minimum(r, np.interp(s, [0, 70, 78], [4.5, 4.5, 3.2]))
    handle = sweep(hp, r, material=GRIP, segments=20)
    fp = along_x(76.0, 86.0, 5)
    ferrule = sweep(fp, profile(arc_length(fp), [0, 1], [3.2, 2.0]), material=SATIN, segments=16)
    sp = np.concatenate(
        [
            polyline([[84.0, 0.0, 0.0], [140.0, 0.0, 0.0]], 12),
            bezier(
                [[140.0, 0.0, 0.0], [147.0, 0.0, 0.0], [151.0, 0.0, 1.0], [153.0, 0.0, 4.5]], 11
            )[1:],
        ]
    )
    shaft = sweep(
        sp, taper_mm(sp, [0, 56], [1.2, 0.9, 0.25]), material=STEEL, segments=12, up=(0.0, 1.0, 0.0)
    )
    return asymmetric(at, (handle, ferrule, shaft))


_BUILDERS: dict[str, Callable[[Placer], Build]] = {
    "drill": _drill,
    "screwdriver": _screwdriver,
    "scalpel": _scalpel,
    "forceps": _forceps,
    "needle_holder": _needle_holder,
    "retractor": _retractor,
    "awl": _awl,
    "towel_clamp": _towel_clamp,
    **HELD_OUT_BUILDERS,
}


def _check_rgb(rgb: Sequence[int], what: str) -> tuple[int, int, int]:
    vals = tuple(int(c) for c in rgb)
    if len(vals) != 3 or any(c < 0 or c > 255 for c in vals):
        raise ValueError(f"{what} must be 3 integers in 0..255, got {rgb!r}")
    return (vals[0], vals[1], vals[2])


@functools.lru_cache(maxsize=32)  # ~4 MB per entry (texture + meshes)
def _build(
    name: str, style: str, grip_rgb: tuple[int, int, int] | None, decimate_faces: int | None
) -> Instrument:
    index = ALL_NAMES.index(name)
    build = _BUILDERS[name](_Atlas(np.random.default_rng(2000 + index)))
    if grip_rgb is None:
        grip_rgb = BUNDLED_GRIP_RGB[name] if style == "normal" else STEEL_GRIP_RGB
    source = f"bundled:{name}"
    if style != "normal" or grip_rgb != BUNDLED_GRIP_RGB[name]:
        source += f"?style={style}&grip={grip_rgb[0]},{grip_rgb[1]},{grip_rgb[2]}"
    return instrument_from_build(
        build,
        _texture(grip_rgb),
        obj_id=index + 1,
        name=name,
        source=source,
        decimate_faces=decimate_faces,
    )


def bundled_instrument(
    name: str,
    *,
    style: str = "normal",
    grip_rgb: Sequence[int] | None = None,
    obj_id: int | None = None,
    decimate_faces: int | None = 5000,
) -> Instrument:
    """One bundled instrument (a fresh copy; built once per argument set and cached).

    name: one of `ALL_NAMES` (tuning `BUNDLED_NAMES` or `HELD_OUT_NAMES`); style: "normal"
    (per-instrument grip hue) or "steel" (neutral grips); grip_rgb: override grip colour
    (RGB 0..255) in either style; obj_id: defaults to the position in `ALL_NAMES` + 1.
    """
    if name not in ALL_NAMES:
        raise ValueError(f"name must be one of {', '.join(ALL_NAMES)}; got {name!r}")
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    rgb = None if grip_rgb is None else _check_rgb(grip_rgb, "grip_rgb")
    dec = None if decimate_faces is None else int(decimate_faces)
    inst = _build(name, style, rgb, dec)
    out = replace(
        inst,
        mesh=copy_mesh(inst.mesh),
        render_mesh=copy_mesh(inst.render_mesh),
        face_parts=None if inst.face_parts is None else inst.face_parts.copy(),
        render_face_parts=None if inst.render_face_parts is None else inst.render_face_parts.copy(),
    )
    if obj_id is not None:
        out = replace(out, obj_id=int(obj_id))
    return out


def split_names(split: str) -> tuple[str, ...]:
    """Instrument names of a split in obj_id order: "tuning" -> `BUNDLED_NAMES`, "held_out" ->
    `HELD_OUT_NAMES`, "all" -> `ALL_NAMES`."""
    if split == "tuning":
        return BUNDLED_NAMES
    if split == "held_out":
        return HELD_OUT_NAMES
    if split == "all":
        return ALL_NAMES
    raise ValueError(f"split must be one of {', '.join(SPLITS)}; got {split!r}")


def bundled_instruments(
    style: str = "normal",
    *,
    split: str = "tuning",
    grip_rgb: Mapping[str, Sequence[int]] | None = None,
    decimate_faces: int | None = 5000,
) -> list[Instrument]:
    """The bundled instruments of one split in obj_id order.

    split: "tuning" (default: `BUNDLED_NAMES`, obj_ids 1..8), "held_out" (`HELD_OUT_NAMES`,
    obj_ids 9..12, for reporting only) or "all" (`ALL_NAMES`, 1..12).
    grip_rgb: optional colour per instrument name (e.g. drawn from one shared palette); names
    of `ALL_NAMES` outside the split are ignored, other names raise ValueError.
    """
    names = split_names(split)
    grip_rgb = grip_rgb or {}
    unknown = sorted(set(grip_rgb) - set(ALL_NAMES))
    if unknown:
        raise ValueError(f"grip_rgb has unknown instrument names {unknown}")
    return [
        bundled_instrument(n, style=style, grip_rgb=grip_rgb.get(n), decimate_faces=decimate_faces)
        for n in names
    ]
