"""Builders of the held-out bundled instruments (never used while tuning the methods).

Same family as the tuning set in `bundled`: swept superellipse parts (`_shapes.sweep`), mm,
x along the instrument, y across, z its thickness; each builder places its parts' UVs with the
given atlas and returns (parts, discrete symmetries, continuous symmetries). None of these four
is symmetric: the curette's spoon and the suction tube are bent out of the handle axis, the
osteotome blade is single-bevelled with depth marks on one face, and the rongeur's jaws curve
out of the handle plane (its halves are mirror images, a reflection, not a rotation).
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
    Placer,
    along_x,
    arc_length,
    arc_xz,
    asymmetric,
    bezier,
    dome,
    polyline,
    profile,
    semi_axes,
    sweep,
    taper_mm,
    y_strip,
    z_pin,
)

_MIRROR_Y = np.diag([1.0, -1.0, 1.0, 1.0])  # reflection y -> -y (the rongeur's other half)


def _curette(at: Placer) -> Build:
    """Volkmann-style curette, ~170 mm: rounded-square handle, thin shank bent up at the end,
    a small oval spoon (a cambered shell, ~4 x 7 mm)."""
    hp = along_x(0.0, 100.0, 44)
    s = arc_length(hp)
    r = np.minimum(dome(s, 5.0, 2.5, 5.0, "start"), np.interp(s, [0, 80, 100], [5.0, 5.0, 3.6]))
    r = r - np.where(
        (s > 66) & (s < 84), 0.35 * (0.5 - 0.5 * np.cos((s - 66) / 18 * 6 * np.pi)), 0.0
    )
    handle = sweep(hp, r, material=GRIP, segments=24, power=3.0)
    fp = along_x(98.0, 110.0, 5)
    ferrule = sweep(fp, profile(arc_length(fp), [0, 1], [3.6, 1.8]), material=SATIN, segments=16)
    sp = np.concatenate(
        [
            polyline([[108.0, 0.0, 0.0], [150.0, 0.0, 0.0]], 10),
            bezier([[150.0, 0.0, 0.0], [157.0, 0.0, 0.0], [161.0, 0.0, 1.0], [164.0, 0.0, 3.0]], 9)[
                1:
            ],
        ]
    )
    shank = sweep(
        sp, taper_mm(sp, [0, 42], [1.6, 1.1, 0.8]), material=STEEL, segments=12, up=(0.0, 1.0, 0.0)
    )
    # the spoon continues the shank's end direction, curling further up
    d = (sp[-1] - sp[-2]) / np.linalg.norm(sp[-1] - sp[-2])
    p0 = sp[-1] - 0.6 * d
    cp = bezier(
        [p0, p0 + 3.0 * d, p0 + 5.5 * d + [0.0, 0.0, 0.8], p0 + 7.5 * d + [0.0, 0.0, 2.2]], 14
    )
    t = np.linspace(0.0, 1.0, len(cp))
    outline = np.sqrt(np.clip(1.0 - (2.0 * t - 1.0) ** 2, 0.0, 1.0))
    half_w = 0.45 + 1.65 * outline
    spoon = y_strip(cp, 0.3, half_w, material=STEEL, segments=16, power=2.5, camber=-1.1 * outline)
    return asymmetric(at, (handle, ferrule, shank, spoon))


def _osteotome(at: Placer) -> Build:
    """Lambotte-style osteotome, ~200 mm: strike cap, oval handle, flat shank widening into a
    12 mm single-bevel blade (flat underside), etched depth marks on the top face."""
    cp = along_x(0.0, 7.0, 5)
    cap = sweep(
        cp, dome(arc_length(cp), 3.0, 5.0, 7.2, "start"), material=SATIN, segments=32, turned=True
    )
    hp = along_x(5.0, 106.0, 40)
    s = arc_length(hp)
    a = profile(s, [0, 0.1, 0.5, 0.9, 1], [7.6, 8.6, 9.4, 8.4, 6.5])
    handle = sweep(hp, np.stack([a, 0.8 * a], 1), material=GRIP, segments=28, power=2.4)
    bp = along_x(104.0, 117.0, 6)
    bolster = sweep(
        bp, profile(arc_length(bp), [0, 1], [6.4, 4.2]), material=SATIN, segments=24, power=2.0
    )
    shaft = sweep(along_x(115.0, 178.0, 14), (3.5, 1.8), material=STEEL, segments=20, power=5.0)
    x = np.linspace(176.0, 202.0, 16)
    u = (x - x[0]) / (x[-1] - x[0])
    half_w = np.interp(u, [0, 0.35, 1], [3.5, 6.0, 6.0])
    half_t = np.interp(u, [0, 0.45, 1], [1.8, 1.8, 0.12])
    blade = sweep(
        np.stack([x, np.zeros_like(x), half_t - 1.8], 1),  # underside stays flat at z = -1.8
        np.stack([half_w, half_t], 1),
        material=STEEL,
        segments=20,
        power=6.0,
    )
    marks = [
        sweep(
            polyline([[xm, -2.2, 1.8], [xm, 2.2, 1.8]], 3),
            (0.35, 0.07),
            material=DARK,
            segments=8,
            power=4.0,
        )
        for xm in (140.0, 150.0, 160.0, 170.0)
    ]
    return asymmetric(at, (cap, handle, bolster, shaft, blade, *marks))


def _inner_edge(path: np.ndarray, half_width: np.ndarray, x: float) -> np.ndarray:
    """(3,) point on the -y side edge of an xy-plane bar (path (N, 3), half widths (N,)) at x."""
    i = int(np.argmin(np.abs(path[:, 0] - x)))
    return np.array([path[i, 0], path[i, 1] - half_width[i], 0.0])


def _bone_rongeur(at: Placer) -> Build:
    """Luer-style double-spring bone rongeur, ~180 mm: two handles with grip sleeves, two leaf
    springs between them, a box joint with a pivot screw, and heavy blunt jaws (~6 mm bite)
    curving up (+z) out of the handle plane."""
    hp = bezier([[0.0, 26.0, 0.0], [40.0, 24.0, 0.0], [85.0, 12.0, 0.0], [120.0, 3.4, 0.0]], 28)
    s = arc_length(hp)
    a = np.minimum(dome(s, 4.0, 2.0, 4.0, "start"), profile(s, [0, 1], [4.0, 3.2]))
    b = np.minimum(dome(s, 4.0, 1.4, 2.7, "start"), 2.7)
    handle = sweep(hp, np.stack([a, b], 1), material=STEEL, segments=16, power=3.0)
    sl = slice(2, 18)
    sleeve = sweep(
        hp[sl], np.stack([a[sl] + 0.6, b[sl] + 0.6], 1), material=GRIP, segments=16, power=2.6
    )
    start = _inner_edge(hp, a, 58.0) + [0.0, 0.6, 0.0]
    ctrl = np.array([start, start + [13.0, -3.0, 0.0], [85.0, 2.5, 0.0], [95.0, 0.0, 0.0]])
    spring = sweep(bezier(ctrl, 14), (0.9, 2.4), material=SATIN, segments=10, power=4.0)
    ju = np.linspace(0.0, 1.0, 15)
    half_w = np.interp(ju, [0, 0.6, 1], [3.0, 2.6, 3.2])  # the cups bulge at the tip
    jp = np.stack([132.0 + 47.0 * ju, half_w, 7.0 * ju**2], 1)  # closed: jaws touch at y = 0
    sj = arc_length(jp)
    jaw = sweep(
        jp,
        np.stack(
            [
                np.minimum(dome(sj, 3.5, 1.4, 3.2, "end"), half_w),
                np.minimum(dome(sj, 3.5, 1.2, 3.8, "end"), profile(sj, [0, 1], [3.8, 2.3])),
            ],
            1,
        ),
        material=STEEL,
        segments=16,
        power=3.0,
    )
    box = sweep(along_x(112.0, 136.0, 6), (7.0, 4.0), material=SATIN, segments=20, power=5.0)
    screw = z_pin(124.0, 3.6, 4.7, 2.8, material=STEEL, segments=20)
    half = [at.place(p) for p in (handle, sleeve, spring, jaw)]
    parts = half + [p.transformed(_MIRROR_Y) for p in half] + [at.place(box), at.place(screw)]
    return parts, [], []


def _suction_tube(at: Placer) -> Build:
    """Frazier suction tube, ~180 mm: ribbed hose barb, oval handle with a teardrop thumb valve
    on top, collar, 3 mm tube bent 30 degrees down 40 mm before its open (dark) tip."""
    bp = along_x(0.0, 22.0, 34)
    sb = arc_length(bp)
    saw = np.where(sb < 15.0, (sb % 5.0) / 5.0, 0.0)
    barb = sweep(bp, 2.6 + 0.9 * saw, material=STEEL, segments=24, turned=True)
    hp = along_x(18.0, 80.0, 30)
    sh = arc_length(hp)
    knots = [0, 0.15, 0.55, 0.85, 1]
    body = sweep(
        hp,
        np.stack(
            [
                profile(sh, knots, [4.0, 6.0, 7.0, 5.5, 3.0]),
                profile(sh, knots, [3.5, 4.8, 5.2, 4.2, 2.6]),
            ],
            1,
        ),
        material=GRIP,
        segments=28,
        power=2.2,
    )
    vp = along_x(36.0, 56.0, 12, z=4.3)
    valve = sweep(
        vp,
        semi_axes(vp, profile(arc_length(vp), [0, 0.3, 1], [0.4, 2.6, 0.7]), 1.4),
        material=DARK,
        segments=16,
        power=2.0,
    )
    cp = along_x(78.0, 90.0, 6)
    collar = sweep(cp, profile(arc_length(cp), [0, 1], [3.0, 2.0]), material=SATIN, segments=20)
    d = np.array([np.sin(np.radians(60.0)), 0.0, -np.cos(np.radians(60.0))])
    bend = arc_xz(140.0, -25.0, 25.0, 90.0, 60.0, 9)
    tp = np.concatenate(
        [
            polyline([[88.0, 0.0, 0.0], [140.0, 0.0, 0.0]], 14),
            bend[1:],
            polyline([bend[-1], bend[-1] + 30.0 * d], 8)[1:],
        ]
    )
    tube = sweep(
        tp, taper_mm(tp, [0, 8], [2.0, 1.5, 1.5]), material=STEEL, segments=14, up=(0.0, 1.0, 0.0)
    )
    lumen = sweep(
        polyline([tp[-1] - 0.1 * d, tp[-1] + 0.04 * d], 2),
        1.05,
        material=DARK,
        segments=14,
        up=(0.0, 1.0, 0.0),
    )
    return asymmetric(at, (barb, body, valve, collar, tube, lumen))


#: Held-out builders in obj_id order (after the tuning set).
HELD_OUT_BUILDERS: dict[str, Callable[[Placer], Build]] = {
    "curette": _curette,
    "osteotome": _osteotome,
    "bone_rongeur": _bone_rongeur,
    "suction_tube": _suction_tube,
}

__all__ = ["HELD_OUT_BUILDERS"]
