"""ModernGLRenderer (EGL): geometry of every pass checked against analytic projections."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import cv2
import numpy as np
import pytest
import trimesh
from PIL import Image

from tests.conftest import require_gl
from toolsight.geometry.camera import Camera
from toolsight.geometry.se3 import make_T
from toolsight.render import (
    MATTE,
    STEEL,
    Light,
    Material,
    RendererUnavailableError,
    RenderItem,
    RenderOutput,
    create_renderer,
)
from toolsight.render.moderngl_renderer import ModernGLRenderer, mesh_arrays

K = np.array([[520.0, 0.0, 318.3], [0.0, 540.0, 241.7], [0.0, 0.0, 1.0]])
K_SKEW = np.array([[520.0, 35.0, 300.0], [0.0, 500.0, 250.0], [0.0, 0.0, 1.0]])
CAM = Camera(K, 640, 480)
#: Flat light: colour = albedo exactly (no diffuse / specular term).
FLAT = Light(ambient=1.0, diffuse=0.0, specular=0.0)
#: 180 deg about x: object +z faces the camera, object +y points up in the image.
R_FACE = np.diag([1.0, -1.0, -1.0])


def rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return trimesh.transformations.euler_matrix(rx, ry, rz)[:3, :3]


def plane(size: float = 100.0, subdivisions: int = 0) -> trimesh.Trimesh:
    """Square in z = 0, normal +z, UVs u = left->right, v = bottom->top (object y)."""
    n = 2**subdivisions + 1
    xs = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(xs, xs)
    verts = np.stack([X.ravel(), Y.ravel(), np.zeros(n * n)], axis=1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [[a, b, d], [a, d, c]]  # counter-clockwise seen from +z
    uv = (verts[:, :2] + size / 2) / size
    mesh = trimesh.Trimesh(verts, np.array(faces), process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
    return mesh


def textured_plane() -> trimesh.Trimesh:
    """Plane whose texture is red in its top half and blue in its bottom half (PIL rows)."""
    img = np.zeros((16, 16, 3), dtype=np.uint8)
    img[:8] = (255, 0, 0)
    img[8:] = (0, 0, 255)
    mesh = plane()
    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(img))
    mesh.visual = trimesh.visual.TextureVisuals(uv=mesh.visual.uv, material=material)
    return mesh


@pytest.fixture(scope="module")
def renderer() -> Iterator[ModernGLRenderer]:
    require_gl()
    r = create_renderer("egl", near=10.0, far=10000.0)
    assert isinstance(r, ModernGLRenderer)
    r.add_mesh("box", trimesh.creation.box((80.0, 60.0, 40.0)))
    r.add_mesh("capsule", trimesh.creation.capsule(height=90.0, radius=15.0, count=[24, 24]))
    r.add_mesh("plane", plane())
    r.add_mesh("grid", plane(120.0, subdivisions=3))
    r.add_mesh("textured", textured_plane())
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=40.0)
    r.add_mesh("sphere", sphere)
    r.add_mesh("sphere_steel", sphere, material=STEEL)
    r.add_mesh("sphere_matte", sphere, material=MATTE)
    yield r
    r.release()


def render(r: ModernGLRenderer, key: str, T: np.ndarray, cam: Camera = CAM, **kw) -> RenderOutput:
    return r.render([RenderItem(key, T)], cam, **kw)


# -- geometry -------------------------------------------------------------------------------------


@pytest.mark.parametrize("Kmat", [K, K_SKEW], ids=["K", "K_skew"])
@pytest.mark.parametrize("key", ["capsule", "box"])
def test_projected_vertices_lie_in_mask_and_mask_in_hull(
    renderer: ModernGLRenderer, key: str, Kmat: np.ndarray
) -> None:
    cam0 = Camera(Kmat, 640, 480)
    T = make_T(rot(0.4, -0.7, 0.3), [12.0, -8.0, 420.0])
    out = render(renderer, key, T, cam0)
    assert out.mask.dtype == bool and out.mask.shape == (480, 640)
    assert out.instance.dtype == np.int32 and out.depth.dtype == np.float32
    mesh = trimesh.creation.box((80.0, 60.0, 40.0)) if key == "box" else None
    verts = (
        mesh.vertices
        if mesh is not None
        else trimesh.creation.capsule(height=90.0, radius=15.0, count=[24, 24]).vertices
    )
    cam = Camera(Kmat, 640, 480, T_cam_from_world=T)  # world = object frame
    uv, z = cam.project(verts)
    assert np.all(z > 0)
    # every vertex (projected to its nearest pixel centre) is inside the 1-px dilated mask
    dilated = cv2.dilate(out.mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    px = np.rint(uv).astype(int)
    assert dilated[px[:, 1], px[:, 0]].all()
    # and the mask stays inside the convex hull of the projected vertices (shapes are convex)
    hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2)
    hull_img = np.zeros((480, 640), np.uint8)
    cv2.fillConvexPoly(hull_img, np.rint(hull * 16).astype(np.int32), 1, shift=4)
    hull_img = cv2.dilate(hull_img, np.ones((3, 3), np.uint8))
    assert out.mask.sum() > 1000
    assert not np.any(out.mask & (hull_img == 0))
    assert np.array_equal(out.instance, out.mask.astype(np.int32))


def test_depth_of_camera_facing_box_face_is_exact(renderer: ModernGLRenderer) -> None:
    T = make_T(np.eye(3), [5.0, -3.0, 600.0])
    out = render(renderer, "box", T, rgb=False)
    ys, xs = np.nonzero(out.mask)
    assert len(xs) > 1000
    # the face at z = 600 - 20 (box depth 40) covers the whole silhouette
    np.testing.assert_allclose(out.depth[out.mask], 580.0, atol=0.01)
    assert np.all(out.depth[~out.mask] == 0)
    # silhouette: pixel centres inside [x0, x1] x [y0, y1] of the projected face
    u0, u1 = K[0, 0] * (5.0 - 40.0) / 580.0 + K[0, 2], K[0, 0] * (5.0 + 40.0) / 580.0 + K[0, 2]
    v0, v1 = K[1, 1] * (-3.0 - 30.0) / 580.0 + K[1, 2], K[1, 1] * (-3.0 + 30.0) / 580.0 + K[1, 2]
    assert xs.min() == int(np.ceil(u0)) and xs.max() == int(np.floor(u1))
    assert ys.min() == int(np.ceil(v0)) and ys.max() == int(np.floor(v1))


def test_depth_of_tilted_plane_matches_ray_plane_intersection(renderer: ModernGLRenderer) -> None:
    R = rot(0.5, 0.35, 0.2) @ R_FACE
    T = make_T(R, [-10.0, 15.0, 380.0])
    out = render(renderer, "grid", T, rgb=False)
    mask = cv2.erode(out.mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    vs, us = np.nonzero(mask)
    assert len(us) > 5000
    # plane n . X = d in the camera frame; pixel ray X = z K^-1 (u, v, 1)
    n = R[:, 2]
    d = n @ T[:3, 3]
    rays = np.stack([us, vs, np.ones_like(us)], axis=1) @ np.linalg.inv(K).T
    z_true = d / (rays @ n)
    np.testing.assert_allclose(out.depth[vs, us], z_true, atol=0.01)
    # rendered depth at projected interior vertices equals the vertex z (up to the depth
    # change within half a pixel)
    grid = plane(120.0, subdivisions=3)
    cam = Camera(K, 640, 480, T_cam_from_world=T)
    uv, z = cam.project(grid.vertices)
    px = np.rint(uv).astype(int)
    inside = mask[px[:, 1], px[:, 0]]
    assert inside.sum() >= 30
    slope = np.abs(np.gradient(np.where(mask, out.depth, np.nan), axis=(0, 1)))
    tol = 0.75 * (np.nanmax(slope[0]) + np.nanmax(slope[1]))
    err = np.abs(out.depth[px[inside, 1], px[inside, 0]] - z[inside])
    assert err.max() < tol


def test_near_and_far_planes_clip(renderer: ModernGLRenderer) -> None:
    assert render(renderer, "box", make_T(np.eye(3), [0, 0, 12000.0]), rgb=False).mask.sum() == 0
    assert render(renderer, "box", make_T(np.eye(3), [0, 0, 9000.0]), rgb=False).mask.sum() > 0
    # a plane through the near plane: only its part beyond z = 10 mm is drawn
    T = make_T(rot(0.0, 1.2, 0.0) @ R_FACE, [0, 0, 10.0])
    out = render(renderer, "grid", T, rgb=False)
    assert out.mask.sum() > 1000 and np.all(out.depth[out.mask] >= 10.0 - 1e-3)


def test_back_face_culling_changes_nothing_outside_closed_meshes(
    renderer: ModernGLRenderer,
) -> None:
    capsule = trimesh.creation.capsule(height=90.0, radius=15.0, count=[24, 24])
    assert capsule.is_volume  # so the fixture's "capsule" is culled by default
    renderer.add_mesh("capsule_nocull", capsule, cull_back_faces=False)
    assert renderer._meshes["capsule"].cull_back_faces
    assert not renderer._meshes["capsule_nocull"].cull_back_faces
    assert not renderer._meshes["plane"].cull_back_faces
    for T in (
        make_T(rot(0.4, -0.7, 0.3), [12.0, -8.0, 420.0]),
        make_T(np.diag([1.0, 1.0, -1.0]) @ rot(1.0, 0.2, 0.0), [0.0, 0.0, 300.0]),  # mirror
    ):
        a = render(renderer, "capsule", T, normals=True)
        b = render(renderer, "capsule_nocull", T, normals=True)
        assert a.mask.sum() > 1000
        assert np.array_equal(a.mask, b.mask) and np.array_equal(a.depth, b.depth)
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.normals, b.normals)


# -- crops ----------------------------------------------------------------------------------------


@pytest.fixture
def no_auto_crop(renderer: ModernGLRenderer) -> Iterator[ModernGLRenderer]:
    """The shared renderer drawing whole images (no crop to the objects' boxes)."""
    renderer.crop_to_objects = False
    yield renderer
    renderer.crop_to_objects = True


@pytest.mark.parametrize("key", ["capsule", "textured"])
def test_crop_render_equals_window_of_full_render(no_auto_crop: ModernGLRenderer, key: str) -> None:
    renderer = no_auto_crop
    T = make_T(rot(0.3, 0.6, -0.2) @ R_FACE, [20.0, 10.0, 400.0])
    full = render(renderer, key, T, normals=True)
    left, top, w, h = 251, 173, 160, 120
    crop = render(renderer, key, T, CAM.crop(left, top, w, h), normals=True)
    win = np.s_[top : top + h, left : left + w]
    assert crop.mask.sum() > 1000
    assert np.count_nonzero(crop.mask != full.mask[win]) <= 3
    both = crop.mask & full.mask[win]
    np.testing.assert_allclose(crop.depth[both], full.depth[win][both], atol=1e-3)
    diff = np.abs(crop.rgb.astype(int) - full.rgb[win].astype(int))[both]
    assert diff.max() <= 2
    np.testing.assert_allclose(crop.normals[both], full.normals[win][both], atol=1e-4)


def test_scaled_crop_equals_window_of_upscaled_render(no_auto_crop: ModernGLRenderer) -> None:
    renderer = no_auto_crop
    T = make_T(rot(-0.4, 0.2, 0.9), [-15.0, 5.0, 450.0])
    big = CAM.crop(0, 0, 1280, 960, scale=2.0)  # the same view at twice the resolution
    full = render(renderer, "capsule", T, big, rgb=False)
    left, top = 280.0, 190.0  # window in the original image; x2 in the big one
    crop = render(renderer, "capsule", T, CAM.crop(left, top, 160, 160, scale=2.0), rgb=False)
    win = np.s_[int(2 * top) : int(2 * top) + 160, int(2 * left) : int(2 * left) + 160]
    assert crop.mask.sum() > 1000
    assert np.count_nonzero(crop.mask != full.mask[win]) <= 3
    both = crop.mask & full.mask[win]
    np.testing.assert_allclose(crop.depth[both], full.depth[win][both], atol=1e-3)


def test_auto_crop_to_objects_equals_full_render(renderer: ModernGLRenderer) -> None:
    T1 = make_T(rot(0.3, 0.6, -0.2), [20.0, 10.0, 400.0])
    cases = [
        [RenderItem("capsule", T1)],
        [RenderItem("capsule", make_T(rot(1.0, 0.0, 0.5), [-290.0, 0.0, 500.0]))],  # at an edge
        [RenderItem("box", T1, 2), RenderItem("textured", make_T(R_FACE, [90, 40, 600.0]), 5)],
        [RenderItem("box", make_T(np.eye(3), [0.0, 0.0, 25.0]))],  # box reaches the near plane
        [RenderItem("capsule", make_T(np.eye(3), [900.0, 0.0, 400.0]))],  # outside the image
    ]
    for items in cases:
        assert renderer.crop_to_objects
        window = renderer._object_window(items, CAM)
        auto = renderer.render(items, CAM, normals=True, background=(3, 4, 5))
        renderer.crop_to_objects = False
        try:
            full = renderer.render(items, CAM, normals=True, background=(3, 4, 5))
        finally:
            renderer.crop_to_objects = True
        assert np.count_nonzero(auto.mask != full.mask) <= 3
        assert np.count_nonzero(auto.instance != full.instance) <= 3
        both = auto.mask & full.mask
        # float32 interpolation relative to another origin: ~1e-5 relative at grazing angles
        np.testing.assert_allclose(auto.depth[both], full.depth[both], rtol=2e-5, atol=1e-4)
        assert np.abs(auto.rgb.astype(int) - full.rgb.astype(int))[both].max(initial=0) <= 2
        assert np.all(auto.rgb[~auto.mask] == [3, 4, 5]) and np.all(auto.normals[~auto.mask] == 0)
        assert auto.depth.shape == (480, 640) and auto.rgb.shape == (480, 640, 3)
        if window is not None and window[2] > 0:
            left, top, w, h = window
            outside = np.ones((480, 640), bool)
            outside[top : top + h, left : left + w] = False
            assert not np.any(full.mask & outside)  # the window holds the whole object
    assert renderer._object_window(cases[0], CAM) is not None
    assert renderer._object_window(cases[3], CAM) is None
    assert renderer._object_window(cases[4], CAM) == (0, 0, 0, 0)


# -- instances, colours, normals -------------------------------------------------------------------


def test_instance_ids_of_two_objects_with_occlusion(renderer: ModernGLRenderer) -> None:
    T_back = make_T(np.eye(3), [-30.0, 0.0, 700.0])
    T_front = make_T(np.eye(3), [30.0, 0.0, 500.0])
    items = [RenderItem("box", T_back, instance_id=3), RenderItem("box", T_front, instance_id=7)]
    out = renderer.render(items, CAM)
    assert set(np.unique(out.instance)) == {0, 3, 7}
    assert np.array_equal(out.mask, out.instance > 0)
    np.testing.assert_allclose(out.depth[out.instance == 7], 480.0, atol=0.01)
    np.testing.assert_allclose(out.depth[out.instance == 3], 680.0, atol=0.01)
    # the back box's left part is visible, its right part hidden by the front box
    alone = render(renderer, "box", T_back)
    hidden = alone.mask & (out.instance == 7)
    assert hidden.sum() > 500
    assert np.array_equal(alone.mask & ~hidden, out.instance == 3)
    # drawing order does not matter
    swapped = renderer.render(items[::-1], CAM)
    assert np.array_equal(swapped.instance, out.instance)


def test_texture_halves_show_up_upright(renderer: ModernGLRenderer) -> None:
    T = make_T(R_FACE, [0.0, 0.0, 400.0])
    out = render(renderer, "textured", T, light=FLAT)
    cy, cx = int(round(K[1, 2])), int(round(K[0, 2]))
    dy = int(K[1, 1] * 25.0 / 400.0)  # a quarter of the plane's height
    np.testing.assert_array_equal(out.rgb[cy - dy, cx], [255, 0, 0])  # top half red
    np.testing.assert_array_equal(out.rgb[cy + dy, cx], [0, 0, 255])  # bottom half blue
    # away from the half-texel borders (bilinear filtering, repeat wrap) each half is uniform
    inner = cv2.erode(out.mask.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    top, bottom = inner.copy(), inner.copy()
    top[cy - 5 :] = False
    bottom[: cy + 5] = False
    assert top.sum() > 1000 and bottom.sum() > 1000
    np.testing.assert_array_equal(np.unique(out.rgb[top], axis=0), [[255, 0, 0]])
    np.testing.assert_array_equal(np.unique(out.rgb[bottom], axis=0), [[0, 0, 255]])
    # the same orientation as trimesh's own uv lookup
    mesh = textured_plane()
    colors = mesh.visual.material.to_color(np.array([[0.5, 0.75], [0.5, 0.25]]))
    np.testing.assert_array_equal(colors[:, :3], [[255, 0, 0], [0, 0, 255]])


def test_textured_and_plain_meshes_in_one_scene(renderer: ModernGLRenderer) -> None:
    items = [
        RenderItem("textured", make_T(R_FACE, [-60.0, 0.0, 400.0]), instance_id=1),
        RenderItem("box", make_T(R_FACE, [70.0, 0.0, 400.0]), instance_id=2),
    ]
    out = renderer.render(items, CAM, light=FLAT)
    colours = {tuple(c) for c in out.rgb[out.instance == 2]}
    assert colours == {(180, 180, 180)}
    red = np.all(out.rgb == [255, 0, 0], axis=2)
    assert red.sum() > 1000 and np.all(out.instance[red] == 1)


def test_material_colour_without_image(renderer: ModernGLRenderer) -> None:
    T = make_T(R_FACE, [0.0, 0.0, 400.0])
    for key, material in [
        ("simple_green", trimesh.visual.material.SimpleMaterial(diffuse=[0, 200, 0, 255])),
        ("pbr_orange", trimesh.visual.material.PBRMaterial(baseColorFactor=[1.0, 0.5, 0.0, 1.0])),
    ]:
        mesh = plane()
        mesh.visual = trimesh.visual.TextureVisuals(uv=mesh.visual.uv, material=material)
        renderer.add_mesh(key, mesh)
        out = render(renderer, key, T, light=FLAT)
        expected = np.asarray(material.main_color[:3], dtype=int)
        assert np.abs(out.rgb[out.mask].astype(int) - expected).max() <= 1


def test_vertex_and_face_colours_show_up(renderer: ModernGLRenderer) -> None:
    T = make_T(np.eye(3), [0.0, 0.0, 500.0])
    box = trimesh.creation.box((80.0, 60.0, 40.0))
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=np.tile([0, 255, 0, 255], (8, 1)))
    renderer.add_mesh("green_box", box)
    out = render(renderer, "green_box", T, light=FLAT)
    np.testing.assert_array_equal(np.unique(out.rgb[out.mask], axis=0), [[0, 255, 0]])
    # per-face colours do not bleed: the camera-facing faces (-z normal) are magenta
    box = trimesh.creation.box((80.0, 60.0, 40.0))
    colors = np.tile([50, 50, 50, 255], (len(box.faces), 1))
    colors[box.face_normals[:, 2] < -0.9] = [255, 0, 255, 255]
    box.visual = trimesh.visual.ColorVisuals(box, face_colors=colors)
    renderer.add_mesh("face_box", box)
    out = render(renderer, "face_box", T, light=FLAT)
    np.testing.assert_array_equal(np.unique(out.rgb[out.mask], axis=0), [[255, 0, 255]])


def test_plain_mesh_is_default_grey_and_background_colour(renderer: ModernGLRenderer) -> None:
    out = render(
        renderer, "box", make_T(np.eye(3), [0, 0, 500.0]), light=FLAT, background=(9, 8, 7)
    )
    np.testing.assert_array_equal(np.unique(out.rgb[out.mask], axis=0), [[180, 180, 180]])
    assert np.all(out.rgb[~out.mask] == [9, 8, 7])
    assert np.all(out.depth[~out.mask] == 0) and np.all(out.instance[~out.mask] == 0)


def test_normals_of_camera_facing_plane_and_sphere(renderer: ModernGLRenderer) -> None:
    out = render(renderer, "plane", make_T(R_FACE, [10.0, 0.0, 400.0]), normals=True)
    assert out.normals is not None and out.normals.dtype == np.float32
    np.testing.assert_allclose(
        out.normals[out.mask], np.tile([0, 0, -1.0], (out.mask.sum(), 1)), atol=1e-5
    )
    assert np.all(out.normals[~out.mask] == 0)
    # back side of the plane (seen from behind): normals still point at the camera
    out = render(renderer, "plane", make_T(np.eye(3), [10.0, 0.0, 400.0]), normals=True)
    np.testing.assert_allclose(out.normals[out.mask][:, 2], -1.0, atol=1e-5)
    # sphere: normal = (X - C) / r at the surface point X = backprojected pixel
    C = np.array([0.0, 0.0, 300.0])
    out = render(renderer, "sphere", make_T(np.eye(3), C), rgb=False, normals=True)
    m = cv2.erode(out.mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    vs, us = np.nonzero(m)
    X = CAM.backproject(np.stack([us, vs], axis=1), out.depth[vs, us])
    np.testing.assert_allclose(np.linalg.norm(out.normals[out.mask], axis=1), 1.0, atol=1e-5)
    n_true = (X - C) / np.linalg.norm(X - C, axis=1, keepdims=True)
    assert np.median(np.sum(out.normals[vs, us] * n_true, axis=1)) > 0.999


def test_blinn_phong_and_materials(renderer: ModernGLRenderer) -> None:
    T = make_T(np.eye(3), [0.0, 0.0, 300.0])
    light = Light(direction_cam=(0.0, 0.0, 1.0), ambient=0.2, diffuse=0.3, specular=0.25)
    out = render(renderer, "sphere", T, light=light)
    # sphere point facing the camera: n = l = v = h = -z -> albedo (ka + kd) + ks
    cy, cx = int(round(K[1, 2])), int(round(K[0, 2]))
    expected = 255 * (180 / 255 * (0.2 + 0.3) + 0.25)
    assert np.abs(out.rgb[cy, cx].astype(float) - expected).max() <= 1.5
    # steel has a much brighter, tighter highlight than the drape material
    steel = render(renderer, "sphere_steel", T, light=light).rgb.astype(int).sum(axis=2)
    matte = render(renderer, "sphere_matte", T, light=light).rgb.astype(int).sum(axis=2)
    assert steel.max() >= 3 * 250 and matte.max() < steel.max() - 150
    # grazing areas of the steel sphere are darker than its highlight: the highlight is local
    assert (steel > 3 * 240).sum() < 0.1 * (steel > 0).sum()


def test_rgb_false_is_the_same_geometry(renderer: ModernGLRenderer) -> None:
    T = make_T(rot(0.1, 0.2, 0.3), [0.0, 0.0, 400.0])
    a = render(renderer, "capsule", T)
    b = render(renderer, "capsule", T, rgb=False)
    assert a.rgb is not None and b.rgb is None and b.normals is None
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.mask, b.mask)


def test_mirroring_pose_keeps_normals_towards_camera(renderer: ModernGLRenderer) -> None:
    T = make_T(np.diag([-1.0, 1.0, 1.0]) @ R_FACE, [0.0, 0.0, 400.0])  # det = -1
    out = render(renderer, "plane", T, normals=True)
    np.testing.assert_allclose(out.normals[out.mask][:, 2], -1.0, atol=1e-5)


# -- batching and caches ------------------------------------------------------------------------


def test_render_many_equals_single_renders(renderer: ModernGLRenderer) -> None:
    rng = np.random.default_rng(1)
    items, cams = [], []
    for i in range(7):
        q = rng.standard_normal(4)
        R = trimesh.transformations.quaternion_matrix(q / np.linalg.norm(q))[:3, :3]
        items.append([RenderItem("capsule", make_T(R, [0.0, 0.0, 300.0 + 10 * i]))])
        size = 96 if i % 3 else 64  # two image sizes in one call
        cams.append(CAM.crop(260 + i, 180, size, size, scale=size / 120.0))
    items[2] = []  # an empty scene
    items[4] = items[4] + [RenderItem("box", make_T(np.eye(3), [0, 0, 330.0]), instance_id=2)]
    many = renderer.render_many(items, cams)
    assert len(many) == 7
    for it, cam, out in zip(items, cams, many, strict=True):
        one = renderer.render(it, cam)
        assert out.depth.shape == (cam.height, cam.width)
        assert out.depth.flags["C_CONTIGUOUS"] and out.rgb.flags["C_CONTIGUOUS"]
        # tiles sit at other framebuffer offsets: the same pixels, float rounding aside
        assert np.count_nonzero(out.mask != one.mask) <= 2
        assert np.count_nonzero(out.instance != one.instance) <= 2
        both = out.mask & one.mask
        np.testing.assert_allclose(out.depth[both], one.depth[both], rtol=0, atol=1e-3)
        assert np.abs(out.rgb[both].astype(int) - one.rgb[both].astype(int)).max(initial=0) <= 1
    assert many[2].mask.sum() == 0 and set(np.unique(many[4].instance)) == {0, 1, 2}


def test_framebuffers_are_cached_per_size_and_bounded(renderer: ModernGLRenderer) -> None:
    r = ModernGLRenderer(max_cached_sizes=2)
    try:
        r.add_mesh("box", trimesh.creation.box((10.0, 10.0, 10.0)))
        item = [RenderItem("box", make_T(np.eye(3), [0, 0, 100.0]))]
        cams = [CAM.crop(300, 220, s, s) for s in (32, 48, 64)]
        r.render(item, cams[0])
        first = r._targets[(32, 32)]
        r.render(item, cams[0], rgb=False)
        assert r._targets[(32, 32)] is first
        for cam in cams:
            out = r.render(item, cam)
            assert out.mask.sum() > 0
            # two renderers (two GL contexts) in one process, used alternately
            other = renderer.render([RenderItem("box", item[0].T_cam_from_obj)], cam)
            c = cam.width // 2
            assert abs(out.depth[c, c] - 95.0) < 0.01 and abs(other.depth[c, c] - 80.0) < 0.01
        assert list(r._targets) == [(48, 48), (64, 64)]
    finally:
        r.release()
    with pytest.raises(RuntimeError, match="released"):
        r.render([], CAM)


# -- mesh data and errors -------------------------------------------------------------------------


def test_mesh_arrays_fixes_vanishing_normals() -> None:
    mesh = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], [[0, 1, 2]], process=False)
    arrays = mesh_arrays(mesh)
    np.testing.assert_allclose(np.linalg.norm(arrays.normals, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(arrays.normals[:3], np.tile([0, 0, 1.0], (3, 1)), atol=1e-6)
    with pytest.raises(ValueError, match="Scene"):
        mesh_arrays(trimesh.Scene())  # type: ignore[arg-type]


def test_errors_name_the_problem(renderer: ModernGLRenderer) -> None:
    with pytest.raises(ValueError, match="egl"):
        create_renderer("vulkan")
    with pytest.raises(ValueError, match="unknown mesh_key 'nope'"):
        renderer.render([RenderItem("nope", np.eye(4))], CAM)
    with pytest.raises(ValueError, match="undistorted"):
        renderer.render([], Camera(K, 640, 480, dist=np.array([0.1, 0.0, 0.0, 0.0])))
    with pytest.raises(ValueError, match="instance_id"):
        renderer.render([RenderItem("box", np.eye(4), instance_id=0)], CAM)
    with pytest.raises(ValueError, match="T_cam_from_obj"):
        renderer.render([RenderItem("box", np.eye(3))], CAM)
    with pytest.raises(ValueError, match="near < far"):
        ModernGLRenderer(near=100.0, far=10.0)
    with pytest.raises(ValueError, match="shininess"):
        Material(shininess=0.0)
    with pytest.raises(ValueError, match="direction_cam"):
        renderer.render([], CAM, light=Light(direction_cam=(0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="background"):
        renderer.render([], CAM, background=(0, 0, 300))
    with pytest.raises(ValueError, match="cameras"):
        renderer.render_many([[], []], [CAM])


def test_missing_egl_gives_actionable_runtime_error(monkeypatch: pytest.MonkeyPatch) -> None:
    import moderngl

    def fail(**kwargs: object) -> None:
        raise Exception("libEGL.so: cannot open shared object file")

    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    with pytest.raises(RuntimeError) as info:
        create_renderer("egl")
    assert isinstance(info.value, RendererUnavailableError)
    for package in ("libegl1", "libgl1-mesa-dri", "libegl-mesa0", "libgbm1"):
        assert package in str(info.value)


def test_package_import_does_not_load_moderngl() -> None:
    code = "import sys, toolsight.render; print('moderngl' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
