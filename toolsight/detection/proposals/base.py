"""Masklet proposal interface: one view in, class-agnostic masks out (docs/architecture.md
step 2)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from toolsight.data.frameset import View
from toolsight.detection.types import Masklet


@runtime_checkable
class Proposer(Protocol):
    """A masklet proposal backend.

    Attributes:
        name: registry name (e.g. "classical", "sam2").
    """

    name: str

    def propose(self, view: View) -> list[Masklet]:
        """Class-agnostic masklets of one view, sorted by descending `score`.

        Each masklet has `cam_id = view.cam_id`, a full-size (H, W) bool mask and a proposal
        quality `score` in [0, 1]; `class_scores` is left empty. Masklets may overlap
        (alternatives at several granularities); an empty list is a valid answer.
        """
        ...
