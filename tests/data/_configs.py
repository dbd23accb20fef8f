"""Small synthetic datasets: the `SynthConfig` arguments the tests of tests/data write."""

from __future__ import annotations

from typing import Any


def small_config(
    size: tuple[int, int], *, frames: int, seed: int, recordings: int = 1, **rest: Any
) -> dict[str, Any]:
    """`SynthConfig` keyword arguments of `recordings` recordings of `frames` frames each,
    images of size (width, height) px, drawn from `seed`, plus `rest`."""
    width, height = size
    return dict(recordings=recordings, frames=frames, width=width, height=height, seed=seed, **rest)
