"""toolsight: training-free multi-view detection and 6D pose of unseen surgical instruments.

The core library is pure: it never imports service frameworks and never reads the environment.
Units are millimetres, cameras follow OpenCV (x right, y down, z forward) and transforms are
named by their frames (`T_cam_from_world`); see `toolsight.geometry.conventions`.
"""

__version__ = "0.1.0"
