"""Rig import: COLMAP (files written by pycolmap), Kalibr, OpenCV (files written by
cv2.FileStorage) and ROS, against one known rig; the rig file round trip; errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import inverse, look_at, rotation_log
from toolsight.rig import Rig, RigError, import_rig, read_rig, rig_to_dict, write_rig


def _truth() -> Rig:
    """Four cameras 0.8-1.1 m around the origin with distinct intrinsics and distortion."""
    cams = {}
    for i in range(4):
        az = np.radians(90.0 * i + 20.0)
        r = 800.0 + 100.0 * i
        eye = np.array([r * np.cos(az), r * np.sin(az), 400.0 + 50.0 * i])
        K = np.array(
            [[900.0 + 13 * i, 0.0, 640.3 - i], [0.0, 905.0 + 11 * i, 359.7 + i], [0, 0, 1]]
        )
        dist = np.array([-0.1 + 0.01 * i, 0.02, 0.001 * i, -0.0005, 0.0])[:4]
        T = inverse(look_at(eye, np.array([10.0, -20.0, 30.0]), np.array([0.0, 0.0, 1.0])))
        cams[i] = Camera(K, 1280, 720, T, dist)
    return Rig(cams)


def _relative(rig: Rig) -> dict[int, np.ndarray]:
    """T_cam_from_cam0 of every camera (the rig without its world frame)."""
    T0 = rig.cameras[min(rig.cameras)].T_world_from_cam
    return {c: cam.T_cam_from_world @ T0 for c, cam in rig.cameras.items()}


def assert_same_rig(a: Rig, b: Rig, rel_K: float = 1e-6, rad: float = 1e-6, mm: float = 1e-3):
    """Same cam_ids, sizes, distortion; K to `rel_K` relative; relative poses to `rad`/`mm`."""
    assert list(a.cameras) == list(b.cameras)
    ra, rb = _relative(a), _relative(b)
    for c in a.cameras:
        ca, cb = a.cameras[c], b.cameras[c]
        assert (ca.width, ca.height) == (cb.width, cb.height)
        np.testing.assert_allclose(ca.K, cb.K, rtol=rel_K, atol=0)
        np.testing.assert_allclose(ca.dist, cb.dist, atol=1e-12)
        dR = ra[c][:3, :3] @ rb[c][:3, :3].T
        assert np.linalg.norm(rotation_log(dR)) < rad, c
        assert np.linalg.norm(ra[c][:3, 3] - rb[c][:3, 3]) < mm, c


# --- COLMAP ------------------------------------------------------------------------------


def _write_colmap(rig: Rig, out: Path, scale: float = 1e-3, offset: np.ndarray | None = None):
    """The rig as a COLMAP text model written by pycolmap (translations * `scale`, world moved
    by `offset` (4x4 T_world_from_colmapworld) when given)."""
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction()
    W = np.eye(4) if offset is None else offset
    for c, cam in rig.cameras.items():
        K, d = cam.K, cam.dist
        params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, *d]  # COLMAP pixel centres
        pc = pycolmap.Camera(
            model="OPENCV", width=cam.width, height=cam.height, params=params, camera_id=c + 1
        )
        rec.add_camera_with_trivial_rig(pc)
        T = cam.T_cam_from_world @ W
        pose = pycolmap.Rigid3d(np.hstack([T[:3, :3], T[:3, 3:4] * scale]))
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"cam{c}/000000.jpg", camera_id=c + 1, image_id=10 + c), pose
        )
    out.mkdir(parents=True, exist_ok=True)
    rec.write_text(str(out))
    return out


def test_colmap_model_written_by_pycolmap(tmp_path: Path) -> None:
    truth = _truth()
    model = _write_colmap(truth, tmp_path / "sparse" / "0")
    rig = import_rig("colmap", [model], units="m")
    assert rig.names[2] == "cam2/000000.jpg"
    for c, cam in rig.cameras.items():  # absolute poses too: COLMAP's world is the truth's
        np.testing.assert_allclose(
            cam.T_cam_from_world, truth.cameras[c].T_cam_from_world, atol=1e-9
        )
    assert_same_rig(rig, truth)
    # the same model named by its two files
    files = [model / "images.txt", model / "cameras.txt"]
    assert_same_rig(import_rig("colmap", files, units="m"), truth)


def test_colmap_pixel_convention_matches_pycolmap_projection(tmp_path: Path) -> None:
    """COLMAP's own projection (OPENCV model, distortion included) less COLMAP's 0.5 px
    pixel-centre offset is the imported camera's (cv2) projection: the parameters map."""
    pycolmap = pytest.importorskip("pycolmap")
    model = _write_colmap(_truth(), tmp_path / "m")
    rig = import_rig("colmap", [model], units="m")
    rec = pycolmap.Reconstruction(str(model))
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-200, 200, (50, 2)), rng.uniform(500, 1500, 50)]
    for cid, pc in rec.cameras.items():
        uv_colmap = np.asarray(pc.img_from_cam(X), dtype=np.float64)
        np.testing.assert_allclose(rig.cameras[cid - 1].project_cam(X), uv_colmap - 0.5, atol=1e-6)


def test_colmap_errors(tmp_path: Path) -> None:
    model = _write_colmap(_truth(), tmp_path / "m")
    with pytest.raises(RigError, match="--units"):
        import_rig("colmap", [model])
    text = (model / "images.txt").read_text().splitlines()
    data = [ln for ln in text if ln and not ln.startswith("#")]
    # a second image of camera 1 (a model of two frames)
    extra = data[0].split()
    extra[0], extra[-1] = "99", "cam0/000001.jpg"
    (model / "images.txt").write_text("\n".join([*text, " ".join(extra), ""]) + "\n")
    with pytest.raises(RigError, match=r"no rig holds every camera \[1, 2, 3, 4\]"):
        import_rig("colmap", [model], units="m")  # pycolmap wrote one trivial rig per camera
    (model / "rigs.txt").unlink()
    with pytest.raises(RigError, match="camera 1 has 2 images and the model has no rigs.txt"):
        import_rig("colmap", [model], units="m")
    cams = tmp_path / "f" / "cameras.txt"
    cams.parent.mkdir()
    cams.write_text("1 OPENCV_FISHEYE 640 480 500 500 320 240 0 0 0 0\n")
    (cams.parent / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.jpg\n\n")
    with pytest.raises(RigError, match="OPENCV_FISHEYE is not supported"):
        import_rig("colmap", [cams.parent], units="m")


def test_colmap_rig_calibration_of_many_frames(tmp_path: Path) -> None:
    """A COLMAP model of three frames of the rig (COLMAP's rig support, written by pycolmap):
    the cameras come from rigs.txt with the reference camera as the world (as Kalibr's)."""
    pycolmap = pytest.importorskip("pycolmap")
    truth = _truth()
    rec = pycolmap.Reconstruction()
    for c, cam in truth.cameras.items():
        K = cam.K
        params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, *cam.dist]
        rec.add_camera(
            pycolmap.Camera(
                model="OPENCV", width=cam.width, height=cam.height, params=params, camera_id=c + 1
            )
        )
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 1))
    rel = _relative(truth)
    for c in list(truth.cameras)[1:]:
        T = rel[c]
        rig.add_sensor(
            pycolmap.sensor_t(pycolmap.SensorType.CAMERA, c + 1),
            pycolmap.Rigid3d(np.hstack([T[:3, :3], T[:3, 3:4] / 1000.0])),
        )
    rec.add_rig(rig)
    image_id = 1
    for f in range(3):
        frame = pycolmap.Frame(frame_id=f + 1, rig_id=1)
        R = cv2.Rodrigues(np.array([0.1 * f, -0.2, 0.05 * f]))[0]
        frame.rig_from_world = pycolmap.Rigid3d(np.hstack([R, [[0.3 * f], [0.1], [1.0]]]))
        ids = {c: image_id + c for c in truth.cameras}
        for c, i in ids.items():
            frame.add_data_id(
                pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, c + 1), i)
            )
        rec.add_frame(frame)
        for c, i in ids.items():
            im = pycolmap.Image(name=f"cam{c}/{f:06d}.jpg", camera_id=c + 1, image_id=i)
            im.frame_id = f + 1
            rec.add_image(im)
        image_id += len(ids)
    model = tmp_path / "rig_model"
    model.mkdir()
    rec.write_text(str(model))
    rig_in = import_rig("colmap", [model], units="m")
    np.testing.assert_allclose(rig_in.cameras[0].T_cam_from_world, np.eye(4), atol=1e-12)
    assert rig_in.names[1] == "cam1/000000.jpg"
    chain = tmp_path / "camchain.yaml"
    chain.write_text(yaml.safe_dump(_kalibr_camchain(truth)))
    assert_same_rig(rig_in, import_rig("kalibr", [chain]))
    for c in rig_in.cameras:
        np.testing.assert_allclose(rig_in.cameras[c].T_cam_from_world, rel[c], atol=1e-9)


# --- Kalibr ------------------------------------------------------------------------------


def _kalibr_camchain(rig: Rig) -> dict[str, object]:
    """The rig as Kalibr writes a camchain: T_cn_cnm1 in metres, world = cam0."""
    out: dict[str, object] = {}
    prev = None
    for c, cam in rig.cameras.items():
        e: dict[str, object] = {
            "camera_model": "pinhole",
            "intrinsics": [
                float(cam.K[0, 0]),
                float(cam.K[1, 1]),
                float(cam.K[0, 2]),
                float(cam.K[1, 2]),
            ],
            "distortion_model": "radtan",
            "distortion_coeffs": [float(v) for v in cam.dist],
            "resolution": [cam.width, cam.height],
            "rostopic": f"/cam{c}/image_raw",
            "cam_overlaps": [],
        }
        if prev is not None:
            T = cam.T_cam_from_world @ prev.T_world_from_cam
            T[:3, 3] /= 1000.0
            e["T_cn_cnm1"] = T.tolist()
        out[f"cam{c}"] = e
        prev = cam
    return out


def test_kalibr_camchain(tmp_path: Path) -> None:
    truth = _truth()
    path = tmp_path / "camchain-rig.yaml"
    path.write_text(yaml.safe_dump(_kalibr_camchain(truth)))
    rig = import_rig("kalibr", [path])
    np.testing.assert_allclose(rig.cameras[0].T_cam_from_world, np.eye(4))
    assert rig.names == {0: "cam0", 1: "cam1", 2: "cam2", 3: "cam3"}
    assert_same_rig(rig, truth)


def test_kalibr_hand_checked_fixture(tmp_path: Path) -> None:
    """A two-camera camchain laid out as Kalibr writes it; cam1 turned 90 degrees about z:
    x_cam1 = Rz(90) x_cam0 + t, t = (0, -0.11, 0.002) m."""
    path = tmp_path / "camchain.yaml"
    path.write_text(
        """cam0:
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.28, 0.07, 0.0002, 1.7e-05]
  distortion_model: radtan
  intrinsics: [461.6, 460.3, 366.2, 248.3]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
cam1:
  T_cn_cnm1:
  - [0.0, -1.0, 0.0, 0.0]
  - [1.0, 0.0, 0.0, -0.11]
  - [0.0, 0.0, 1.0, 0.002]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [0]
  camera_model: pinhole
  distortion_coeffs: [-0.27, 0.06, 0.0001, 1.0e-05]
  distortion_model: radtan
  intrinsics: [460.0, 459.0, 379.0, 255.0]
  resolution: [752, 480]
  rostopic: /cam1/image_raw
"""
    )
    rig = import_rig("kalibr", [path])
    cam1 = rig.cameras[1]
    np.testing.assert_allclose(cam1.K, [[460.0, 0, 379.0], [0, 459.0, 255.0], [0, 0, 1]])
    np.testing.assert_allclose(cam1.dist, [-0.27, 0.06, 0.0001, 1.0e-05])
    # cam1's centre in the world (= cam0) frame: -R^T t, R^T t = Rz(-90) (0, -110, 2) mm
    # = (-110, 0, 2): cam1 is 110 mm along cam0's +x and 2 mm behind it
    np.testing.assert_allclose(cam1.center_world, [110.0, 0.0, -2.0], atol=1e-9)
    # the x axis of cam0 is cam1's y axis
    np.testing.assert_allclose(cam1.T_cam_from_world[:3, :3] @ [1, 0, 0], [0, 1, 0])


def test_kalibr_errors(tmp_path: Path) -> None:
    chain = _kalibr_camchain(_truth())
    chain["cam1"]["distortion_model"] = "equidistant"  # type: ignore[index]
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(chain))
    with pytest.raises(RigError, match="cam1: distortion_model 'equidistant'"):
        import_rig("kalibr", [path])
    chain = _kalibr_camchain(_truth())
    del chain["cam2"]["T_cn_cnm1"]  # type: ignore[attr-defined]
    path.write_text(yaml.safe_dump(chain))
    with pytest.raises(RigError, match="cam2: field 'T_cn_cnm1' is missing"):
        import_rig("kalibr", [path])


def test_colmap_and_kalibr_of_one_rig_import_to_the_same_cameras(tmp_path: Path) -> None:
    """Done-when of issue 18: K to 1e-6 relative, relative rotations to 1e-6 rad, relative
    translations to 1e-3 mm. COLMAP's world is an arbitrary frame (not cam0), in metres."""
    truth = _truth()
    W = np.eye(4)
    W[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.2, 1.1]))[0]
    W[:3, 3] = [250.0, -40.0, 900.0]
    colmap = import_rig("colmap", [_write_colmap(truth, tmp_path / "m", offset=W)], units="m")
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump(_kalibr_camchain(truth)))
    kalibr = import_rig("kalibr", [path])
    assert not np.allclose(colmap.cameras[0].T_cam_from_world, np.eye(4))
    assert_same_rig(colmap, kalibr)
    assert_same_rig(colmap.relative_to(0), kalibr)
    np.testing.assert_allclose(
        colmap.relative_to(0).cameras[3].T_cam_from_world,
        kalibr.cameras[3].T_cam_from_world,
        atol=1e-6,
    )
    # and a visible difference is caught: one camera turned by 2e-6 rad
    moved = dict(kalibr.cameras)
    c3 = moved[3]
    dR = np.eye(4)
    dR[:3, :3] = cv2.Rodrigues(np.array([2e-6, 0.0, 0.0]))[0]
    moved[3] = Camera(c3.K, c3.width, c3.height, dR @ c3.T_cam_from_world, c3.dist)
    with pytest.raises(AssertionError):
        assert_same_rig(colmap, Rig(moved))


# --- OpenCV ------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".yaml", ".xml"])
@pytest.mark.parametrize("rotation", ["R", "rvec"])
def test_opencv_filestorage(tmp_path: Path, ext: str, rotation: str) -> None:
    truth = _truth()
    paths = []
    for c, cam in truth.cameras.items():
        p = tmp_path / f"cam{c}{ext}"
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", cam.width)
        fs.write("image_height", cam.height)
        fs.write("camera_matrix", cam.K)
        fs.write("distortion_coefficients", cam.dist.reshape(1, -1))
        T = cam.T_cam_from_world
        if rotation == "R":
            fs.write("R", T[:3, :3])
            fs.write("T", T[:3, 3:4])
        else:
            fs.write("rvec", cv2.Rodrigues(T[:3, :3])[0])
            fs.write("tvec", T[:3, 3:4])
        fs.release()
        paths.append(p)
    rig = import_rig("opencv", paths, units="mm")
    assert rig.names[1] == "cam1"
    for c, cam in rig.cameras.items():
        np.testing.assert_allclose(
            cam.T_cam_from_world, truth.cameras[c].T_cam_from_world, atol=1e-9
        )
    assert_same_rig(rig, truth)


def test_opencv_short_keys_and_errors(tmp_path: Path) -> None:
    cam = _truth().cameras[1]
    p = tmp_path / "c.yml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("K", cam.K)
    fs.write("D", cam.dist)
    fs.write("width", 1280)
    fs.write("height", 720)
    fs.release()
    rig = import_rig("opencv", [p], units="m")
    np.testing.assert_allclose(rig.cameras[0].K, cam.K)
    np.testing.assert_allclose(rig.cameras[0].T_cam_from_world, np.eye(4))
    with pytest.raises(RigError, match="--units"):
        import_rig("opencv", [p])
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("K", cam.K)
    fs.write("width", 1280)
    fs.write("height", 720)
    fs.write("R", np.eye(3))
    fs.release()
    with pytest.raises(RigError, match="'R' and 'T' must be given together"):
        import_rig("opencv", [p], units="mm")
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("width", 1280)
    fs.release()
    with pytest.raises(RigError, match="no intrinsics"):
        import_rig("opencv", [p], units="mm")


# --- ROS ---------------------------------------------------------------------------------

_CAMERA_INFO = """image_width: 1280
image_height: 720
camera_name: {name}
camera_matrix:
  rows: 3
  cols: 3
  data: [{fx}, 0, {cx}, 0, {fy}, {cy}, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [{d0}, {d1}, {d2}, {d3}, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [{fx}, 0, {cx}, 0, 0, {fy}, {cy}, 0, 0, 0, 1, 0]
"""


def test_ros_camera_info_and_tf_extrinsics(tmp_path: Path) -> None:
    """camera_calibration YAMLs + a tf-shaped extrinsics file with a chain world -> rig ->
    camera (one entry in TransformStamped shape); matches the truth."""
    from toolsight.export import quaternion_xyzw_from_R

    truth = _truth()
    paths = []
    T_world_from_rig = np.eye(4)
    T_world_from_rig[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, 0.7]))[0]
    T_world_from_rig[:3, 3] = [100.0, 0.0, 50.0]
    transforms: list[dict[str, object]] = [
        {
            "frame_id": "world",
            "child_frame_id": "rig",
            "translation": (T_world_from_rig[:3, 3] / 1000).tolist(),
            "rotation": quaternion_xyzw_from_R(T_world_from_rig[:3, :3]).tolist(),
        }
    ]
    for c, cam in truth.cameras.items():
        K, d = cam.K, cam.dist
        p = tmp_path / f"cam{c}.yaml"
        p.write_text(
            _CAMERA_INFO.format(
                name=f"cam{c}",
                fx=K[0, 0],
                fy=K[1, 1],
                cx=K[0, 2],
                cy=K[1, 2],
                d0=d[0],
                d1=d[1],
                d2=d[2],
                d3=d[3],
            )
        )
        paths.append(p)
        T = inverse(T_world_from_rig) @ cam.T_world_from_cam  # T_rig_from_cam
        q = quaternion_xyzw_from_R(T[:3, :3])
        t = T[:3, 3] / 1000
        if c == 2:  # as `ros2 topic echo /tf_static` prints a TransformStamped
            transforms.append(
                {
                    "header": {"frame_id": "rig"},
                    "child_frame_id": "cam2_optical_frame",
                    "transform": {
                        "translation": dict(zip("xyz", t.tolist(), strict=True)),
                        "rotation": dict(zip("xyzw", q.tolist(), strict=True)),
                    },
                }
            )
        else:
            transforms.append(
                {
                    "frame_id": "rig",
                    "child_frame_id": f"cam{c}",
                    "translation": t.tolist(),
                    "rotation": q.tolist(),
                }
            )
    extr = tmp_path / "extrinsics.yaml"
    extr.write_text(yaml.safe_dump({"world_frame": "world", "transforms": transforms}))
    rig = import_rig("ros", [extr, *paths])
    assert rig.names == {0: "cam0", 1: "cam1", 2: "cam2", 3: "cam3"}
    for c, cam in rig.cameras.items():
        np.testing.assert_allclose(
            cam.T_cam_from_world, truth.cameras[c].T_cam_from_world, atol=1e-6
        )
        np.testing.assert_allclose(cam.dist, np.r_[truth.cameras[c].dist, 0.0])
    # a camera frame not connected to the world
    extr.write_text(yaml.safe_dump({"transforms": transforms[1:]}))
    with pytest.raises(RigError, match="camera 'cam0': no transform from 'world'"):
        import_rig("ros", [extr, *paths])
    with pytest.raises(RigError, match="exactly one extrinsics YAML"):
        import_rig("ros", paths)


# --- rig file ----------------------------------------------------------------------------


def test_rig_file_round_trip_and_errors(tmp_path: Path) -> None:
    truth = _truth().relabelled([0, 1, 2, 7])
    path = write_rig(tmp_path / "rig.json", truth)
    back = read_rig(path)
    assert list(back.cameras) == [0, 1, 2, 7]
    for c in back.cameras:
        a, b = back.cameras[c], truth.cameras[c]
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.T_cam_from_world, b.T_cam_from_world)
        np.testing.assert_array_equal(a.dist, b.dist)
    doc = rig_to_dict(truth)
    assert set(doc["cameras"][0]) == {"cam_id", "K", "dist", "width", "height", "T_cam_from_world"}
    doc["cameras"][1]["T_cam_from_world"][0][0] = 2.0
    path.write_text(json.dumps(doc))
    with pytest.raises(RigError, match=r"cameras\[1\] field 'T_cam_from_world': not a rotation"):
        read_rig(path)
    doc["cameras"][1] = dict(doc["cameras"][0])
    path.write_text(json.dumps(doc))
    with pytest.raises(RigError, match="cam_id 0 appears twice"):
        read_rig(path)
    with pytest.raises(RigError, match="not found"):
        read_rig(tmp_path / "nope.json")
    with pytest.raises(RigError, match="3 ids for 4 cameras"):
        _truth().relabelled([0, 1, 2])


def test_ros_hand_checked_fixture(tmp_path: Path) -> None:
    """tf semantics: the transform world -> left is the pose of `left` in `world`: a camera
    0.1 m along world x, turned 90 degrees about world z, has its centre at (100, 0, 0) mm
    and its x axis along world y."""
    (tmp_path / "left.yaml").write_text(
        _CAMERA_INFO.format(
            name="left", fx=600.0, fy=601.0, cx=639.5, cy=359.5, d0=0.0, d1=0.0, d2=0.0, d3=0.0
        )
    )
    (tmp_path / "extrinsics.yaml").write_text(
        """transforms:
  - frame_id: world
    child_frame_id: left_optical_frame
    translation: [0.1, 0.0, 0.0]
    rotation: [0.0, 0.0, 0.7071067811865476, 0.7071067811865476]
"""
    )
    rig = import_rig("ros", [tmp_path / "left.yaml", tmp_path / "extrinsics.yaml"])
    cam = rig.cameras[0]
    np.testing.assert_allclose(cam.center_world, [100.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(cam.T_world_from_cam[:3, 0], [0.0, 1.0, 0.0], atol=1e-12)
    assert not cam.has_distortion and cam.K[0, 0] == 600.0
