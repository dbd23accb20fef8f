"""Builders of the domain-"or" instrument designs (a second validation domain, never tuned on).

Same construction as the bundled sets (`bundled`, `_held_out`): swept superellipse parts
(`_shapes.sweep`), mm, x along the instrument, y across, z its thickness / height; each builder
places its parts' UVs with the given atlas and returns (parts, discrete symmetries, continuous
symmetries). The shapes differ from the bundled ones on purpose: a boxy pistol-grip power
driver, scissors and a pointed reduction clamp whose arms cross at a pivot and are built
opened, an open-ended wrench, a Hohmann retractor with a broad cambered blade and a bone
mallet. Symmetries: the reduction clamp and the mallet are one half plus its 180-degree
rotation about x (the copy shares the UVs; the mallet's other parts are turned surfaces of
revolution about x), so that rotation is declared; the others have none (the scissors' blades
both curve to one side and its screw head is on one face only).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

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
    asymmetric,
    bezier,
    circle_xy,
    dome,
    polyline,
    profile,
    semi_axes,
    sweep,
    turned,
    x_turned_pair,
    y_strip,
    z_pin,
)


def _about_pivot(deg: float, x: float, y: float, z: float = 0.0) -> np.ndarray:
    """(4, 4) rotation by `deg` about the z axis through (x, y), then a shift by z mm."""
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([x, y, z]) - R @ np.array([x, y, 0.0])
    return T


def _power_driver(at: Placer) -> Build:
    """Battery power driver, ~245 x 76 x 230 mm: a boxy housing with a dark rear cap, a vertical
    grip with two stacked trigger buttons, a wide battery pack, a quick coupling, a Jacobs chuck
    and a short drill bit."""
    hp = along_x(0.0, 150.0, 36)
    s = arc_length(hp)
    a = np.minimum(dome(s, 14.0, 14.0, 31.0, "start"), profile(s, [0, 0.8, 1], [31, 31, 24]))
    b = np.minimum(dome(s, 14.0, 16.0, 38.0, "start"), profile(s, [0, 0.75, 1], [38, 38, 27]))
    housing = sweep(hp, np.stack([a, b], 1), material=SATIN, segments=40, power=4.0)
    cap = sweep(along_x(-5.0, 4.0, 5), (19.0, 24.0), material=DARK, segments=32, power=4.0)
    gp = polyline([[60.0, 0.0, -18.0], [53.0, 0.0, -152.0]], 18)
    grip = sweep(
        gp,
        semi_axes(gp, (20.0, 18.5), profile(arc_length(gp), [0, 0.5, 1], [27, 25, 24])),
        material=GRIP,
        segments=32,
        up=(1.0, 0.0, 0.0),
        power=3.0,
    )
    triggers = [
        sweep(along_x(78.0, 94.0, 5, z=z), (8.0, 6.0), material=DARK, segments=16, power=3.0)
        for z in (-36.0, -58.0)
    ]
    battery = sweep(
        along_x(14.0, 112.0, 10, z=-172.0), (38.0, 21.0), material=DARK, segments=32, power=6.0
    )
    latch = sweep(
        along_x(104.0, 118.0, 4, z=-160.0), (16.0, 4.0), material=SATIN, segments=16, power=4.0
    )
    cp = along_x(146.0, 164.0, 6)
    coupling = turned(cp, [0, 1], [21.0, 19.0], material=SATIN, segments=32)
    kp = along_x(162.0, 200.0, 14)
    chuck = turned(
        kp, [0, 0.15, 0.22, 0.75, 1.0], [15.5, 15.5, 13.0, 12.0, 8.0], material=STEEL, segments=32
    )
    bp = along_x(198.0, 246.0, 10)
    bit = turned(bp, [0, 0.92, 1.0], [1.6, 1.6, 0.2], material=STEEL, segments=12)
    return asymmetric(at, (housing, cap, grip, *triggers, battery, latch, coupling, chuck, bit))


def _scissors_half(sign: float) -> list[Part]:
    """One half of the scissors, closed: finger ring at y = sign * 15 mm, shank to the pivot
    at (100, 0) and a blade beyond it curving towards +y (both halves curve the same way)."""
    ring = sweep(
        circle_xy(16.0, sign * 15.0, 9.5, 32), (2.3, 1.6), material=SATIN, segments=10, closed=True
    )
    sp = bezier(
        [
            [24.0, sign * 11.5, 0.0],
            [52.0, sign * 9.0, 0.0],
            [80.0, sign * 3.5, 0.0],
            [101.0, 0.0, 0.0],
        ],
        20,
    )
    shank = sweep(sp, semi_axes(sp, (2.2, 3.4), 1.6), material=STEEL, segments=12, power=3.0)
    t = np.linspace(0.0, 1.0, 22)
    blade_p = np.stack([97.0 + 71.0 * t, 7.0 * t**2, np.zeros_like(t)], 1)
    blade = sweep(
        blade_p,
        np.stack(
            [np.interp(t, [0, 0.12, 1], [3.6, 4.4, 0.9]), np.interp(t, [0, 1], [1.5, 0.6])], 1
        ),
        material=STEEL,
        segments=16,
        power=5.0,
    )
    return [ring, shank, blade]


def _mayo_scissors(at: Placer) -> Build:
    """Curved Mayo scissors, ~165 mm, opened by 26 degrees: two halves on two layers (z = +-1.7
    mm) crossing at a pivot screw whose head is on the upper face only."""
    open_deg = 26.0
    parts: list[Part] = []
    for sign in (1.0, -1.0):
        T = _about_pivot(-sign * open_deg / 2.0, 100.0, 0.0, sign * 1.7)
        parts += [at.place(p).transformed(T) for p in _scissors_half(sign)]
    head = z_pin(100.0, 3.0, 4.4, 4.2, material=SATIN, segments=24)
    nut = z_pin(100.0, -3.9, -3.0, 2.6, material=STEEL, segments=16)
    return parts + [at.place(head), at.place(nut)], [], []


def _reduction_clamp(at: Placer) -> Build:
    """Pointed bone reduction clamp (Weber type), ~210 mm, opened by 16 degrees: ring handles,
    ratchet tabs, a box lock with screw heads on both faces and two long jaws bowing outwards
    into points. One half (upper layer) plus its rotation by 180 degrees about x."""
    ring = sweep(
        circle_xy(14.0, 17.0, 10.0, 32), (2.6, 2.2), material=SATIN, segments=10, closed=True
    )
    sp = bezier([[23.0, 13.0, 0.0], [55.0, 10.0, 0.0], [92.0, 4.0, 0.0], [117.0, 0.0, 0.0]], 22)
    shank = sweep(sp, semi_axes(sp, (2.4, 3.6), (2.2, 2.6)), material=STEEL, segments=12, power=3.0)
    tab = sweep(
        polyline([[32.0, 11.5, 0.9], [38.0, -2.0, 0.9]], 4),
        (1.5, 1.0),
        material=DARK,
        segments=10,
        power=3.0,
    )
    jp = bezier(
        [[114.0, 0.0, 0.0], [140.0, -34.0, 0.0], [182.0, -34.0, 0.0], [205.0, -1.2, 0.0]], 30
    )
    sj = arc_length(jp)
    jaw = sweep(
        jp,
        np.stack(
            [profile(sj, [0, 0.6, 1], [3.4, 2.6, 0.3]), profile(sj, [0, 0.6, 1], [2.6, 2.0, 0.4])],
            1,
        ),
        material=STEEL,
        segments=14,
        power=2.5,
    )
    T_half = _about_pivot(-8.0, 118.0, 0.0, 2.0)
    half = [at.place(p).transformed(T_half) for p in (ring, shank, tab, jaw)]
    head = z_pin(118.0, 4.4, 5.6, 3.8, material=SATIN, segments=24)
    half.append(at.place(head))
    lock = sweep(
        along_x(109.0, 127.0, 5), (7.0, 4.4), material=SATIN, segments=20, power=5.0, turned=True
    )
    return x_turned_pair(half, [at.place(lock)])


def _wrench_head(cx: float, opening: float, gap_deg: float, ring_w: float, half_t: float) -> Part:
    """Open jaw of a wrench around (cx, 0): a flat C-shaped bar whose inner face is `opening` mm
    across, the mouth (~110 degrees wide) facing `gap_deg`."""
    r = opening / 2.0 + ring_w
    a = np.radians(np.linspace(gap_deg + 55.0, gap_deg + 305.0, 48))
    path = np.stack([cx + r * np.cos(a), r * np.sin(a), np.zeros_like(a)], 1)
    return sweep(path, (ring_w, half_t), material=STEEL, segments=16, power=6.0)


def _open_wrench(at: Placer) -> Build:
    """Double open-ended wrench 13 / 17 mm, ~180 mm, 5.6 mm thick: both jaws angled 15 degrees
    the same way (so turning it over does not give the same shape) on a flat handle."""
    head13 = _wrench_head(0.0, 13.0, 195.0, 5.0, 2.8)
    head17 = _wrench_head(140.0, 17.0, 15.0, 6.0, 2.8)
    hp = along_x(9.0, 128.0, 24)
    handle = sweep(
        hp,
        semi_axes(hp, profile(arc_length(hp), [0, 0.2, 0.8, 1], [7.5, 6.2, 6.8, 9.0]), 2.5),
        material=SATIN,
        segments=16,
        power=6.0,
    )
    return asymmetric(at, (head13, handle, head17))


def _stadium(x0: float, x1: float, r: float, n: int) -> np.ndarray:
    """(N, 3) closed loop (first point not repeated): a stadium in the xy-plane, straight sides
    from x0 to x1 at y = +-r, half-circle ends of radius r, mm."""
    a = np.linspace(-np.pi / 2, np.pi / 2, n, endpoint=False)
    right = np.stack([x1 + r * np.cos(a), r * np.sin(a)], 1)
    left = np.stack([x0 - r * np.cos(a), -r * np.sin(a)], 1)
    side_top = np.stack([np.linspace(x1, x0, n, endpoint=False), np.full(n, r)], 1)
    side_bot = np.stack([np.linspace(x0, x1, n, endpoint=False), np.full(n, -r)], 1)
    xy = np.concatenate([side_bot, right, side_top, left])
    return np.concatenate([xy, np.zeros((len(xy), 1))], 1)


def _hohmann_retractor(at: Placer) -> Build:
    """Hohmann retractor, ~240 mm: an open loop handle, a flat neck and a broad blade (~38 mm)
    cambered across its width and curving down along its length into a narrow hooked tip."""
    loop = sweep(
        _stadium(14.0, 84.0, 11.0, 12),
        (4.0, 3.2),
        material=SATIN,
        segments=12,
        closed=True,
        power=3.0,
    )
    npth = along_x(94.0, 142.0, 10)
    neck = sweep(npth, semi_axes(npth, (6.0, 8.0), 2.0), material=STEEL, segments=16, power=4.0)
    body = bezier(
        [[138.0, 0.0, 0.0], [172.0, 0.0, -1.0], [204.0, 0.0, -10.0], [226.0, 0.0, -26.0]], 26
    )
    hook = bezier(
        [[226.0, 0.0, -26.0], [232.0, 0.0, -30.5], [236.0, 0.0, -37.0], [236.5, 0.0, -46.0]], 10
    )
    bpth = np.concatenate([body, hook[1:]])
    sb = arc_length(bpth)
    half_w = profile(sb, [0, 0.15, 0.55, 0.78, 0.9, 1.0], [8.0, 16.0, 19.0, 12.0, 4.0, 3.0])
    blade = y_strip(
        bpth, 1.1, half_w, material=STEEL, segments=24, power=4.0, camber=-3.5 * half_w / 19.0
    )
    return asymmetric(at, (loop, neck, blade))


def _bone_mallet(at: Placer) -> Build:
    """Orthopaedic mallet, ~250 x 122 x 40 mm: a steel head (40 mm across, along y) with nylon
    faces on both ends and a handle along x (steel neck, ribbed dark grip). The head is one half
    plus its rotation by 180 degrees about x; the handle is turned about x."""
    hp = polyline([[0.0, -1.0, 0.0], [0.0, 56.0, 0.0]], 16)
    head = turned(hp, [0, 0.9, 1.0], [20.0, 20.0, 17.5], material=STEEL, segments=32)
    fp = polyline([[0.0, 54.0, 0.0], [0.0, 61.0, 0.0]], 4)
    face = turned(fp, [0, 1], [16.5, 15.0], material=DARK, segments=32)
    half = [at.place(p) for p in (head, face)]
    npth = along_x(0.0, 80.0, 12)
    neck = turned(npth, [0, 1], [9.0, 10.5], material=STEEL, segments=24)
    gpth = along_x(74.0, 230.0, 40)
    sg = arc_length(gpth)
    ribs = np.where(
        (sg > 12) & (sg < 140), 0.5 - 0.5 * np.cos((sg - 12) / 128 * 16 * 2 * np.pi), 0.0
    )
    r = (
        np.minimum(profile(sg, [0, 0.08, 0.9, 0.96, 1.0], [11.0, 13.5, 14.0, 15.5, 12.0]), 16.0)
        - 0.6 * ribs
    )
    grip = sweep(gpth, r, material=GRIP, segments=24, turned=True)
    return x_turned_pair(half, [at.place(neck), at.place(grip)])


#: Domain-"or" builders in obj_id order.
OR_BUILDERS: dict[str, Callable[[Placer], Build]] = {
    "power_driver": _power_driver,
    "mayo_scissors": _mayo_scissors,
    "reduction_clamp": _reduction_clamp,
    "open_wrench": _open_wrench,
    "hohmann_retractor": _hohmann_retractor,
    "bone_mallet": _bone_mallet,
}

__all__ = ["OR_BUILDERS"]
