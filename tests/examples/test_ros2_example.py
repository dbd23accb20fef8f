"""The ROS 2 example node imports without ROS (rclpy is imported in main only) and its pure
helpers work; the node itself needs a ROS 2 installation and is not run here."""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import numpy as np
import pytest

NODE = Path(__file__).resolve().parents[2] / "examples" / "ros2" / "toolsight_node.py"


def _load():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("toolsight_node", NODE)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_node_helpers_without_ros() -> None:
    node = _load()
    assert node.parse_instrument("3:scalpel:models/s.ply:mm") == (
        3,
        "scalpel",
        "models/s.ply",
        "mm",
    )
    with pytest.raises(argparse.ArgumentTypeError, match="OBJ_ID:NAME:PATH:UNITS"):
        node.parse_instrument("scalpel.ply")
    args = node.build_parser().parse_args(["--rig", "r.json", "--instrument", "1:a:a.ply:mm"])
    assert args.slop_s == 0.008 and args.world_frame == "world"
    d16 = np.array([[0, 812]], dtype=np.uint16)
    np.testing.assert_array_equal(node.depth_mm(d16, "16UC1"), [[0.0, 812.0]])
    d32 = np.array([[np.nan, 0.8125]], dtype=np.float32)
    np.testing.assert_array_equal(node.depth_mm(d32, "32FC1"), [[0.0, 812.5]])
    with pytest.raises(ValueError, match="8UC1"):
        node.depth_mm(d16.astype(np.uint8), "8UC1")
