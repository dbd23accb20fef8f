"""Per-mesh surface material: overrides of the light's specular terms (steel vs. drape)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Material:
    """Blinn-Phong specular terms of one registered mesh; `None` keeps the `Light`'s value.

    Attributes:
        specular: highlight strength (>= 0), added to all colour channels (white highlight).
        shininess: Blinn-Phong exponent (> 0); larger means a smaller, sharper highlight.
    """

    specular: float | None = None
    shininess: float | None = None

    def __post_init__(self) -> None:
        if self.specular is not None and not (math.isfinite(self.specular) and self.specular >= 0):
            raise ValueError(f"Material.specular must be finite and >= 0, got {self.specular}")
        if self.shininess is not None and not (
            math.isfinite(self.shininess) and self.shininess > 0
        ):
            raise ValueError(f"Material.shininess must be finite and > 0, got {self.shininess}")


#: Polished stainless steel: strong, tight highlight.
STEEL = Material(specular=0.9, shininess=96.0)
#: Cloth / surgical drape: almost no highlight.
MATTE = Material(specular=0.02, shininess=4.0)
