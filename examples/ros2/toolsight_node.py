"""toolsight as a ROS 2 node: synchronised images of a calibrated rig in, the pose of every
instrument found out (`geometry_msgs/PoseStamped` per instrument + tf).

Not run in CI: rclpy, message_filters, cv_bridge and tf2_ros come with a ROS 2 installation,
not from PyPI. The conversions it uses (`toolsight.ros`) are tested in tests/ros/. Run it in a
sourced ROS 2 environment where toolsight is installed (docs/ros2.md)::

    python examples/ros2/toolsight_node.py --rig rig.json \\
        --instrument 1:scalpel:models/scalpel.ply:mm --instrument 2:forceps:forceps.obj:mm

Topics (cam_id N from the rig file):
    in   /toolsight/camN/image_raw        sensor_msgs/Image (rgb8 / bgr8 / mono8)
    in   /toolsight/camN/depth            sensor_msgs/Image (16UC1 mm or 32FC1 m), with --depth
    out  /toolsight/camN/camera_info      sensor_msgs/CameraInfo of the rig (latched)
    out  /toolsight/pose/<instrument>     geometry_msgs/PoseStamped in --world-frame
    tf   <world> -> toolsight_camN_optical_frame (static), <world> -> toolsight_<instrument>
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import numpy as np


def parse_instrument(text: str) -> tuple[int, str, str, str]:
    """`OBJ_ID:NAME:PATH:UNITS` -> (obj_id, name, path, units)."""
    parts = text.split(":")
    if len(parts) != 4 or not parts[0].isdigit():
        raise argparse.ArgumentTypeError(f"expected OBJ_ID:NAME:PATH:UNITS, got {text!r}")
    return int(parts[0]), parts[1], parts[2], parts[3]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rig", required=True, help="rig.json (toolsight rig import)")
    p.add_argument("--instrument", type=parse_instrument, action="append", required=True)
    p.add_argument("--world-frame", default="world")
    p.add_argument("--depth", action="store_true", help="subscribe to depth images too")
    p.add_argument("--slop-s", type=float, default=0.008, help="synchronisation window (MVPSP)")
    p.add_argument("--template-cache", default=".cache/templates")
    return p


def depth_mm(image: np.ndarray, encoding: str) -> np.ndarray:
    """A ROS depth image -> float32 mm, 0 = missing (REP 118: 16UC1 in mm, 32FC1 in m)."""
    if encoding == "16UC1":
        return image.astype(np.float32)
    if encoding == "32FC1":
        d = image.astype(np.float32) * 1000.0
        d[~np.isfinite(d)] = 0.0
        return d
    raise ValueError(f"depth encoding {encoding!r}: expected 16UC1 (mm) or 32FC1 (m)")


def main(argv: Sequence[str] | None = None) -> None:
    args = build_parser().parse_args(argv)

    import message_filters
    import rclpy
    from cv_bridge import CvBridge
    from geometry_msgs.msg import PoseStamped, TransformStamped
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from rosidl_runtime_py.set_message import set_message_fields
    from sensor_msgs.msg import CameraInfo, Image
    from tf2_ros import StaticTransformBroadcaster, TransformBroadcaster

    from toolsight.data.frameset import FrameSet, View
    from toolsight.estimator import Estimator
    from toolsight.instruments.loading import load_instrument
    from toolsight.pose.acceptance import AnswerStatus
    from toolsight.render import create_renderer
    from toolsight.rig import read_rig
    from toolsight.ros import (
        camera_frame,
        camera_info_from_camera,
        instrument_frame,
        pose_stamped,
        transform_stamped,
    )

    def fill(msg_type: Any, data: dict[str, Any]) -> Any:
        msg = msg_type()
        set_message_fields(msg, data)
        return msg

    rig = read_rig(args.rig)
    instruments = [
        load_instrument(path, units=units, obj_id=obj_id, name=name)
        for obj_id, name, path, units in args.instrument
    ]
    names = {ins.obj_id: ins.name for ins in instruments}

    class ToolsightNode(Node):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__("toolsight")
            self.bridge = CvBridge()
            self.renderer = create_renderer("egl")
            self.estimator = Estimator(instruments, self.renderer, cache_dir=args.template_cache)
            latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            static_tf = StaticTransformBroadcaster(self)
            self.tf = TransformBroadcaster(self)
            self.pose_pubs = {
                o: self.create_publisher(PoseStamped, f"/toolsight/pose/{n}", 10)
                for o, n in names.items()
            }
            subs, statics = [], []
            for cam_id, cam in rig.cameras.items():
                frame = camera_frame(cam_id)
                info = self.create_publisher(
                    CameraInfo, f"/toolsight/cam{cam_id}/camera_info", latched
                )
                info.publish(fill(CameraInfo, camera_info_from_camera(cam, frame)))
                statics.append(
                    fill(
                        TransformStamped,
                        transform_stamped(cam.T_world_from_cam, args.world_frame, frame),
                    )
                )
                subs.append(
                    message_filters.Subscriber(self, Image, f"/toolsight/cam{cam_id}/image_raw")
                )
                if args.depth:
                    subs.append(
                        message_filters.Subscriber(self, Image, f"/toolsight/cam{cam_id}/depth")
                    )
            static_tf.sendTransform(statics)
            self.sync = message_filters.ApproximateTimeSynchronizer(subs, 10, args.slop_s)
            self.sync.registerCallback(self.on_frameset)

        def on_frameset(self, *msgs: Any) -> None:
            per_cam = 2 if args.depth else 1
            views = []
            for k, (cam_id, cam) in enumerate(rig.cameras.items()):
                img = msgs[k * per_cam]
                rgb = self.bridge.imgmsg_to_cv2(img, desired_encoding="rgb8")
                depth = None
                if args.depth:
                    d = msgs[k * per_cam + 1]
                    depth = depth_mm(self.bridge.imgmsg_to_cv2(d), d.encoding)
                stamp_us = img.header.stamp.sec * 1_000_000 + img.header.stamp.nanosec // 1000
                views.append(View(cam_id, cam, rgb, depth, stamp_us))
            est = self.estimator.estimate(FrameSet(views))
            stamp = {"sec": msgs[0].header.stamp.sec, "nanosec": msgs[0].header.stamp.nanosec}
            for a in est.answers:
                if a.status != AnswerStatus.OK or a.pose is None:
                    continue
                T = est.poses[a.pose].T_world_from_obj
                msg = pose_stamped(T, args.world_frame, stamp)
                self.pose_pubs[a.obj_id].publish(fill(PoseStamped, msg))
                child = instrument_frame(names[a.obj_id])
                tf = transform_stamped(T, args.world_frame, child, stamp)
                self.tf.sendTransform(fill(TransformStamped, tf))

        def destroy_node(self) -> None:
            self.estimator.close()
            self.renderer.release()
            super().destroy_node()

    rclpy.init()
    node = ToolsightNode()
    try:
        rclpy.spin(node)
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()
