"""One validation helper for the settings dataclasses (`__post_init__`).

Every check raises `error` (default `ValueError`; the tracker passes `TrackingError`) with one
message format that names the field and the value, e.g. ``top_k must be >= 1, got 0``,
``member_blend must be in [0, 1], got 1.5``, ``min_depth_mm must be > 0 or None, got -1``,
``fusion must be one of ('information', 'svd'), got 'x'``, ``max_mm must be finite and >= 0,
got inf``. The services answer a config `ValueError` with 422 and this text, so the field stays
named there too. A NaN never passes a range check (the comparisons are written so that it
fails them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence


def _condition(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> tuple[str, str]:
    if lo is not None and hi is not None:
        return "in", f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    if lo is not None:
        return ">" if lo_open else ">=", f"{lo}"
    if hi is not None:
        return "<" if hi_open else "<=", f"{hi}"
    raise ValueError("check_range needs lo, hi or both")


def _in_range(v: float, lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> bool:
    if lo is not None and not (v > lo if lo_open else v >= lo):
        return False
    return hi is None or bool(v < hi if hi_open else v <= hi)


def check_range(
    obj: object,
    *names: str,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    allow_none: bool = False,
    finite: bool = False,
    error: type[ValueError] = ValueError,
) -> None:
    """Each field `names` of `obj` lies in the range [lo, hi] (an open end with `lo_open` /
    `hi_open`; lo or hi None: unbounded that side; `allow_none`: None passes too; `finite`:
    infinities fail too).

    Raises:
        error: ``<name> must be [finite and ]<range>[ or None], got <value>`` for the first
            field outside.
    """
    op, bound = _condition(lo, hi, lo_open, hi_open)
    for name in names:
        v = getattr(obj, name)
        if v is None and allow_none:
            continue
        if (
            v is None
            or not _in_range(v, lo, hi, lo_open, hi_open)
            or (finite and not math.isfinite(v))
        ):
            fin = "finite and " if finite else ""
            none = " or None" if allow_none else ""
            raise error(f"{name} must be {fin}{op} {bound}{none}, got {v}")


def check_positive(
    obj: object, *names: str, allow_none: bool = False, error: type[ValueError] = ValueError
) -> None:
    """Each field `names` of `obj` is > 0 (`allow_none`: or None)."""
    check_range(obj, *names, lo=0, lo_open=True, allow_none=allow_none, error=error)


def check_at_least(
    obj: object,
    lo: float,
    *names: str,
    allow_none: bool = False,
    finite: bool = False,
    error: type[ValueError] = ValueError,
) -> None:
    """Each field `names` of `obj` is >= `lo` (`allow_none`: or None; `finite`: and finite)."""
    check_range(obj, *names, lo=lo, allow_none=allow_none, finite=finite, error=error)


def check_fraction(
    obj: object, *names: str, allow_none: bool = False, error: type[ValueError] = ValueError
) -> None:
    """Each field `names` of `obj` lies in [0, 1] (`allow_none`: or is None)."""
    check_range(obj, *names, lo=0, hi=1, allow_none=allow_none, error=error)


def check_choice(
    obj: object, name: str, choices: Sequence[object], error: type[ValueError] = ValueError
) -> None:
    """Field `name` of `obj` is one of `choices`.

    Raises:
        error: ``<name> must be one of <choices>, got <value!r>``.
    """
    v = getattr(obj, name)
    if v not in choices:
        raise error(f"{name} must be one of {tuple(choices)}, got {v!r}")
