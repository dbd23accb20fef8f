"""What an evaluation scores: a BOP targets file, an obj_id filter, the multi-view grouping.

`EvalSelection` wraps a dataset for `evaluate_poses` / `evaluate_answers` /
`evaluate_detections`:

- with targets (`test_targets*.json`: {scene_id, im_id, obj_id, inst_count}), the GT of an image
  is that of its listed objects only, at most `inst_count` instances per object (the most
  visible ones); images not listed have no GT. The visibility threshold
  (`PoseEvalConfig.visib_fract_min`) still applies on top, as in the BOP toolkit.
- with `obj_ids`, only those objects' GT (and, through `keep_obj_ids`, estimates and
  detections) are scored. Without it, a reported instrument the targets never name still
  counts as a false answer in `evaluate_answers` (it was registered and is not there).
- `min_views` is passed to `multiview_samples` (None: complete samples only).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from toolsight.data.bop_reader import DEFAULT_TOL_US
from toolsight.data.bop_types import GtInstance, MultiViewSample

if TYPE_CHECKING:
    from toolsight.data.bop_reader import BopMultiViewDataset
    from toolsight.instruments.model_info import ModelInfo

_Row = TypeVar("_Row")


def targets_index(
    targets: Iterable[Mapping[str, int]],
) -> dict[tuple[int, int], dict[int, int]]:
    """(scene_id, im_id) -> obj_id -> inst_count (counts of repeated entries add up)."""
    out: dict[tuple[int, int], dict[int, int]] = {}
    for t in targets:
        per = out.setdefault((int(t["scene_id"]), int(t["im_id"])), {})
        per[int(t["obj_id"])] = per.get(int(t["obj_id"]), 0) + int(t["inst_count"])
    return out


class EvalSelection:
    """A dataset seen through a targets file, an obj_id filter and a grouping rule (the
    `EvalDataset` methods of `toolsight.eval.evaluate`)."""

    def __init__(
        self,
        dataset: BopMultiViewDataset,
        targets: Sequence[Mapping[str, int]] | None = None,
        obj_ids: Iterable[int] | None = None,
        min_views: int | None = None,
    ) -> None:
        self.dataset = dataset
        self.targets = None if targets is None else targets_index(targets)
        self.obj_ids = None if obj_ids is None else frozenset(int(o) for o in obj_ids)
        self.min_views = min_views

    def gt(self, scene_id: int, im_id: int) -> list[GtInstance]:
        gts = list(self.dataset.gt(scene_id, im_id))
        if self.obj_ids is not None:
            gts = [g for g in gts if g.obj_id in self.obj_ids]
        if self.targets is None:
            return gts
        wanted = self.targets.get((int(scene_id), int(im_id)), {})
        out: list[GtInstance] = []
        for obj_id, count in wanted.items():
            mine = [g for g in gts if g.obj_id == obj_id]
            vis = [g.info.visib_fract if g.info is not None else 1.0 for g in mine]
            order = np.argsort(-np.asarray(vis, dtype=np.float64), kind="stable")[:count]
            out += [mine[i] for i in sorted(order)]
        return sorted(out, key=lambda g: g.gt_idx)

    def load_mask(
        self, scene_id: int, im_id: int, gt_idx: int, visible: bool = True
    ) -> np.ndarray | None:
        return self.dataset.load_mask(scene_id, im_id, gt_idx, visible)

    def multiview_samples(
        self, cams: Sequence[int] | None = None, tol_us: int = DEFAULT_TOL_US
    ) -> list[MultiViewSample]:
        return self.dataset.multiview_samples(cams, tol_us=tol_us, min_views=self.min_views)

    def models_info(self) -> Mapping[int, ModelInfo]:
        return self.dataset.models_info()

    def model_path(self, obj_id: int) -> Path:
        return self.dataset.model_path(obj_id)

    def keep_obj_ids(self, rows: Sequence[_Row]) -> list[_Row]:
        """Estimates or detections (anything with `obj_id`) of the `obj_ids` objects."""
        keep: Any = self.obj_ids
        if keep is None:
            return list(rows)
        return [r for r in rows if int(getattr(r, "obj_id")) in keep]  # noqa: B009

    def describe(self, targets_path: Path | None = None) -> str:
        """One line for the CLI: what is scored."""
        parts = []
        if self.targets is not None:
            n = sum(len(v) for v in self.targets.values())
            where = f" {targets_path}" if targets_path is not None else ""
            parts.append(
                f"targets{where}: {n} (image, object) entries in {len(self.targets)} images"
            )
        else:
            parts.append("no targets file: every GT instance above the visibility threshold")
        if self.targets is not None:
            listed = sorted({o for per in self.targets.values() for o in per})
            parts.append(f"target objects {','.join(str(o) for o in listed) or 'none'}")
        if self.obj_ids is not None:
            parts.append(f"--obj-ids {','.join(str(o) for o in sorted(self.obj_ids))}")
        return "; ".join(parts)
