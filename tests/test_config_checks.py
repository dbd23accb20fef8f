"""The settings' validation helper (`toolsight.config_checks`, issue 17 item 4)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from toolsight.config_checks import (
    check_at_least,
    check_choice,
    check_fraction,
    check_positive,
    check_range,
)
from toolsight.tracking import TrackingError


@dataclass
class _Cfg:
    a: float = 0.5
    b: float | None = None
    c: int = 3
    mode: str = "x"


def test_messages_name_the_field_and_the_value() -> None:
    cases = [
        (lambda: check_fraction(_Cfg(a=1.5), "a"), "a must be in [0, 1], got 1.5"),
        (lambda: check_positive(_Cfg(a=0.0), "a"), "a must be > 0, got 0.0"),
        (lambda: check_at_least(_Cfg(c=1), 2, "c"), "c must be >= 2, got 1"),
        (
            lambda: check_range(_Cfg(a=1.0), "a", lo=0, hi=1, hi_open=True),
            "a must be in [0, 1), got 1.0",
        ),
        (
            lambda: check_range(_Cfg(b=0.0), "b", lo=0, hi=1, lo_open=True, allow_none=True),
            "b must be in (0, 1] or None, got 0.0",
        ),
        (lambda: check_positive(_Cfg(), "b"), "b must be > 0, got None"),
        (
            lambda: check_at_least(_Cfg(a=math.inf), 0, "a", finite=True),
            "a must be finite and >= 0, got inf",
        ),
        (lambda: check_choice(_Cfg(mode="z"), "mode", ("x", "y")), "mode must be one of"),
    ]
    for call, message in cases:
        with pytest.raises(ValueError) as info:
            call()
        assert str(info.value).startswith(message), (str(info.value), message)


def test_valid_values_none_and_nan() -> None:
    cfg = _Cfg()
    check_fraction(cfg, "a")
    check_positive(cfg, "a", "c")
    check_at_least(cfg, 3, "c")
    check_range(cfg, "b", lo=0, allow_none=True)
    check_choice(cfg, "mode", ("x", "y"))
    with pytest.raises(ValueError, match="a must be >= 0, got nan"):
        check_at_least(_Cfg(a=math.nan), 0, "a")
    with pytest.raises(TrackingError, match="c must be >= 4"):
        check_at_least(cfg, 4, "c", error=TrackingError)
