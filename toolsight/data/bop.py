"""MVPSP variant of BOP scenewise: reader, writer and records (one import point).

`scene_id = recording * 1000 + camera`; per-image `cam_K`, `cam_R_w2c`, `cam_t_w2c` (mm),
`depth_scale`, `time_us` in `scene_camera.json`; a multi-view sample = the images of one recording
whose `time_us` lie within 8 ms (`BopMultiViewDataset.multiview_samples`). Layout and grouping
rules: `toolsight.data.bop_reader`.
"""

from __future__ import annotations

from toolsight.data.bop_reader import (
    DEFAULT_TOL_US,
    BopMultiViewDataset,
    group_by_im_id,
    group_by_time,
)
from toolsight.data.bop_types import (
    SCENE_ID_STRIDE,
    DatasetError,
    GtInfo,
    GtInstance,
    ImageInfo,
    MultiViewSample,
    scene_id_of,
    split_scene_id,
)
from toolsight.data.bop_writer import (
    BopMultiViewWriter,
    PlySource,
    compute_gt_info,
    encode_depth,
)

__all__ = [
    "DEFAULT_TOL_US",
    "SCENE_ID_STRIDE",
    "BopMultiViewDataset",
    "BopMultiViewWriter",
    "DatasetError",
    "GtInfo",
    "GtInstance",
    "ImageInfo",
    "MultiViewSample",
    "PlySource",
    "compute_gt_info",
    "encode_depth",
    "group_by_im_id",
    "group_by_time",
    "scene_id_of",
    "split_scene_id",
]
