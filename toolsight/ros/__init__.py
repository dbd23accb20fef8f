"""ROS / ROS 2 adapters without ROS: plain dicts shaped like the messages, so that a node can
fill `sensor_msgs/CameraInfo`, `geometry_msgs/PoseStamped` and tf from them (and tests need no
rclpy). Frame conventions: ROS optical frames are OpenCV's (x right, y down, z forward); ROS
lengths are metres, toolsight's millimetres."""

from toolsight.ros.camera_info import camera_from_camera_info, camera_info_from_camera
from toolsight.ros.frames import camera_frame, frame_name, instrument_frame
from toolsight.ros.messages import (
    T_from_ros_pose,
    T_from_transform,
    pose_stamped,
    pose_to_ros,
    stamp_from_us,
    transform_stamped,
)

__all__ = [
    "T_from_ros_pose",
    "T_from_transform",
    "camera_frame",
    "camera_from_camera_info",
    "camera_info_from_camera",
    "frame_name",
    "instrument_frame",
    "pose_stamped",
    "pose_to_ros",
    "stamp_from_us",
    "transform_stamped",
]
