"""ROS adapters: CameraInfo <-> Camera, poses as geometry_msgs dicts, tf frame names."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from toolsight.geometry.camera import Camera
from toolsight.ros import (
    T_from_ros_pose,
    T_from_transform,
    camera_frame,
    camera_from_camera_info,
    camera_info_from_camera,
    frame_name,
    instrument_frame,
    pose_stamped,
    stamp_from_us,
    transform_stamped,
)

K = [615.2, 0.0, 322.1, 0.0, 614.8, 238.9, 0.0, 0.0, 1.0]
D5 = [0.11, -0.23, 0.001, -0.002, 0.05]


def test_camera_info_ros2_ros1_and_yaml_shapes() -> None:
    ros2 = {
        "header": {"frame_id": "cam"},
        "height": 480,
        "width": 640,
        "k": K,
        "d": D5,
        "distortion_model": "plumb_bob",
        "r": [1, 0, 0, 0, 1, 0, 0, 0, 1],
        "p": [0.0] * 12,
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }
    ros1 = {"height": 480, "width": 640, "K": K, "D": D5, "distortion_model": "plumb_bob"}
    yaml_doc = {
        "image_width": 640,
        "image_height": 480,
        "camera_name": "left",
        "camera_matrix": {"rows": 3, "cols": 3, "data": K},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": D5},
    }
    cams = [camera_from_camera_info(d) for d in (ros2, ros1, yaml_doc)]
    for cam in cams:
        assert (cam.width, cam.height) == (640, 480)
        np.testing.assert_array_equal(cam.K, np.reshape(K, (3, 3)))
        np.testing.assert_array_equal(cam.dist, D5)
        np.testing.assert_array_equal(cam.T_cam_from_world, np.eye(4))
    # ROS plumb_bob is OpenCV's (k1, k2, p1, p2, k3): cv2 projects the same pixels
    X = np.array([[30.0, -20.0, 400.0], [-100.0, 80.0, 700.0]])
    uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), np.reshape(K, (3, 3)), np.array(D5))
    np.testing.assert_allclose(cams[0].project_cam(X), uv.reshape(-1, 2), atol=1e-9)


def test_camera_info_round_trip_and_models() -> None:
    cam = Camera(np.reshape(K, (3, 3)), 640, 480, dist=np.array(D5[:4]))
    msg = camera_info_from_camera(cam, "toolsight_cam0_optical_frame", {"sec": 5, "nanosec": 7})
    assert msg["distortion_model"] == "plumb_bob" and msg["d"] == [*D5[:4], 0.0]
    assert msg["header"] == {
        "stamp": {"sec": 5, "nanosec": 7},
        "frame_id": "toolsight_cam0_optical_frame",
    }
    assert msg["p"][:3] == K[:3] and msg["p"][3] == 0.0
    back = camera_from_camera_info(msg)
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, [*D5[:4], 0.0])
    d8 = np.array([0.1, -0.2, 0.001, 0.002, 0.03, 0.01, -0.02, 0.005])
    msg8 = camera_info_from_camera(Camera(cam.K, 640, 480, dist=d8), "c")
    assert msg8["distortion_model"] == "rational_polynomial"
    np.testing.assert_array_equal(camera_from_camera_info(msg8).dist, d8)
    ideal = camera_from_camera_info(camera_info_from_camera(Camera(cam.K, 640, 480), "c"))
    assert not ideal.has_distortion


def test_camera_info_errors_name_the_field() -> None:
    base = {"height": 480, "width": 640, "k": K}
    with pytest.raises(ValueError, match="distortion_model 'equidistant' is not supported"):
        camera_from_camera_info(
            {**base, "d": [0.1, 0.0, 0.0, 0.0], "distortion_model": "equidistant"}
        )
    with pytest.raises(ValueError, match="field 'k'"):
        camera_from_camera_info({"height": 480, "width": 640})
    with pytest.raises(ValueError, match="field 'width'"):
        camera_from_camera_info({"height": 480, "k": K})
    with pytest.raises(ValueError, match="binning_x"):
        camera_from_camera_info({**base, "binning_x": 2})
    with pytest.raises(ValueError, match="roi"):
        camera_from_camera_info(
            {**base, "roi": {"x_offset": 10, "y_offset": 0, "width": 100, "height": 100}}
        )
    with pytest.raises(ValueError, match="12 coefficients have no ROS distortion model"):
        camera_info_from_camera(
            Camera(np.reshape(K, (3, 3)), 640, 480, dist=np.ones(12) * 1e-3), "c"
        )


def _T(rotvec: list[float], t_mm: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array(rotvec, dtype=np.float64))[0]
    T[:3, 3] = t_mm
    return T


def test_pose_stamped_metres_and_canonical_quaternion() -> None:
    T = _T([0.0, 0.0, np.pi / 2], [100.0, -20.0, 1500.0])
    msg = pose_stamped(T, "world", stamp_from_us(1_734_000_000_123_456))
    assert msg["header"] == {
        "stamp": {"sec": 1_734_000_000, "nanosec": 123_456_000},
        "frame_id": "world",
    }
    p, q = msg["pose"]["position"], msg["pose"]["orientation"]
    assert (p["x"], p["y"], p["z"]) == pytest.approx((0.1, -0.02, 1.5))
    assert (q["x"], q["y"], q["z"], q["w"]) == pytest.approx((0, 0, np.sqrt(0.5), np.sqrt(0.5)))
    # 270 degrees about z: SciPy's quaternion has w < 0; the message's has w >= 0
    msg = pose_stamped(_T([0.0, 0.0, 1.5 * np.pi], [0, 0, 0]), "world")
    q = msg["pose"]["orientation"]
    assert q["w"] >= 0 and q["z"] == pytest.approx(-np.sqrt(0.5))
    back = T_from_ros_pose(msg["pose"]["position"], msg["pose"]["orientation"])
    np.testing.assert_allclose(back, _T([0.0, 0.0, 1.5 * np.pi], [0, 0, 0]), atol=1e-12)
    with pytest.raises(ValueError, match="frame_id"):
        pose_stamped(T, "/world")


def test_transform_stamped_round_trip() -> None:
    T = _T([0.3, -0.2, 0.1], [12.5, 40.0, -300.0])
    msg = transform_stamped(T, "world", "toolsight_scalpel")
    assert msg["child_frame_id"] == "toolsight_scalpel"
    assert msg["header"]["frame_id"] == "world"
    assert set(msg["transform"]) == {"translation", "rotation"}
    np.testing.assert_allclose(T_from_transform(msg["transform"]), T, atol=1e-12)
    with pytest.raises(ValueError, match="field 'rotation'"):
        T_from_transform({"translation": {"x": 0, "y": 0, "z": 0}})


def test_frame_names() -> None:
    assert camera_frame(3) == "toolsight_cam3_optical_frame"
    assert camera_frame(0, prefix="or1") == "or1_cam0_optical_frame"
    assert instrument_frame("needle holder") == "toolsight_needle_holder"
    assert instrument_frame(7) == "toolsight_obj_7"
    assert frame_name("/world") == "world"
    assert frame_name("3d-cam") == "f_3d_cam"
    with pytest.raises(ValueError):
        camera_frame(-1)
    with pytest.raises(ValueError):
        frame_name("///")
