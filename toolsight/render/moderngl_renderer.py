"""Offscreen renderer on moderngl with a headless EGL context (Mesa llvmpipe or NVIDIA EGL).

Passes per render: RGB (Blinn-Phong, textures / vertex colours), exact camera-frame depth (the
fragment shader writes camera z in mm into an R32F-class attachment, so no depth-buffer
linearisation), object mask, instance ids and optional camera-frame normals.

Several renders of one image size are drawn into one tall framebuffer (tiles stacked
vertically) and read back with one `glReadPixels` per pass; `render_many` uses this to make
hundreds of small hypothesis renders cheap.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import moderngl
import numpy as np
import trimesh
from PIL import Image

from toolsight.geometry.camera import Camera
from toolsight.geometry.conventions import T_gl_from_cv, flip_gl_image, gl_projection_from_K
from toolsight.render.base import Light, RenderItem, RenderOutput
from toolsight.render.errors import RendererUnavailableError
from toolsight.render.material import Material

#: Colour of meshes that carry no texture and no vertex / face colours, RGB uint8.
DEFAULT_MESH_COLOR: tuple[int, int, int] = (180, 180, 180)
#: `render` crops to the objects' window only when it is at most this fraction of the image.
_CROP_MAX_FRACTION = 0.5
#: Instance ids are stored as float32 on the GPU: exact below 2**24.
MAX_INSTANCE_ID = 2**24 - 1

_APT_HINT = (
    "On Debian/Ubuntu install Mesa's EGL stack: "
    "`apt-get install libegl1 libgl1-mesa-dri libegl-mesa0 libgbm1`. "
    "On an NVIDIA node the driver's EGL vendor library (libEGL_nvidia.so) must be visible, "
    "e.g. a container started with NVIDIA_DRIVER_CAPABILITIES including 'graphics'."
)

_VERTEX_SHADER = """
uniform mat4 u_clip_from_obj;
uniform mat4 u_cam_from_obj;
in vec3 in_pos;
#ifdef RGB
out vec3 v_pos_cam;
#else
out float v_z;  // geometry passes need camera z only: one varying instead of three
#endif
#if defined(RGB) || defined(NORMALS)
uniform mat3 u_normal_cam_from_obj;
in vec3 in_normal;
out vec3 v_normal_cam;
#endif
#ifdef RGB
in vec4 in_color;
out vec4 v_color;
#endif
#ifdef TEXTURED
in vec2 in_uv;
out vec2 v_uv;
#endif
void main() {
    vec4 p = vec4(in_pos, 1.0);
#ifdef RGB
    v_pos_cam = (u_cam_from_obj * p).xyz;
#else
    v_z = (u_cam_from_obj * p).z;
#endif
#if defined(RGB) || defined(NORMALS)
    v_normal_cam = u_normal_cam_from_obj * in_normal;
#endif
#ifdef RGB
    v_color = in_color;
#endif
#ifdef TEXTURED
    v_uv = in_uv;
#endif
    gl_Position = u_clip_from_obj * p;
}
"""

# Output declarations (`layout(location = i) out ...`) are prepended per program variant.
_FRAGMENT_SHADER = """
#ifdef RGB
in vec3 v_pos_cam;
#else
in float v_z;
#endif
#ifdef IDS
uniform float u_instance;
#endif
#if defined(RGB) || defined(NORMALS)
in vec3 v_normal_cam;
vec3 shading_normal() {
    // unit normal facing the viewer's side of the triangle; 0 (not NaN) where it vanishes
    vec3 n = v_normal_cam * inversesqrt(max(dot(v_normal_cam, v_normal_cam), 1e-30));
    return gl_FrontFacing ? n : -n;
}
#endif
#ifdef RGB
in vec4 v_color;
#ifdef TEXTURED
in vec2 v_uv;
uniform sampler2D u_texture;
#endif
uniform vec4 u_base_color;
uniform vec3 u_light_to;  // unit vector towards the light, OpenCV camera frame
uniform float u_ambient;
uniform float u_diffuse;
uniform float u_specular;
uniform float u_shininess;
#endif
void main() {
#if defined(RGB) || defined(NORMALS)
    vec3 n = shading_normal();
#endif
#ifdef RGB
#ifdef TEXTURED
    vec3 albedo = (texture(u_texture, v_uv) * v_color * u_base_color).rgb;
#else
    vec3 albedo = (v_color * u_base_color).rgb;
#endif
    vec3 view = normalize(-v_pos_cam);
    float ndl = max(dot(n, u_light_to), 0.0);
    float spec = 0.0;
    if (ndl > 0.0) {
        vec3 h = normalize(u_light_to + view);
        spec = u_specular * pow(max(dot(n, h), 0.0), u_shininess);
    }
    f_color = vec4(albedo * (u_ambient + u_diffuse * ndl) + vec3(spec), 1.0);
#endif
#ifdef RGB
    f_z = v_pos_cam.z;
#else
    f_z = v_z;
#endif
#ifdef IDS
    f_instance = u_instance;
#endif
#ifdef NORMALS
    f_normal = vec4(n, 0.0);
#endif
}
"""


@dataclass(frozen=True)
class _Variant:
    """Which passes a draw produces: colour, instance ids (several ids in a render), normals;
    and whether its colour samples a texture (untextured meshes skip the fetch). Colour
    attachments are, in this order: colour, z, instance, normals (those present)."""

    rgb: bool
    ids: bool
    normals: bool
    textured: bool = False

    @property
    def passes(self) -> tuple[bool, bool, bool]:
        """What decides the framebuffer layout."""
        return (self.rgb, self.ids, self.normals)

    @property
    def outputs(self) -> list[tuple[str, str]]:
        """(attachment name, GLSL output declaration) in attachment order."""
        outs = [("color", "vec4 f_color")] if self.rgb else []
        outs.append(("z", "float f_z"))
        if self.ids:
            outs.append(("instance", "float f_instance"))
        if self.normals:
            outs.append(("normal", "vec4 f_normal"))
        return outs

    def attachment(self, name: str) -> int:
        return [n for n, _ in self.outputs].index(name)

    def defines(self) -> str:
        flags = [
            ("RGB", self.rgb),
            ("IDS", self.ids),
            ("NORMALS", self.normals),
            ("TEXTURED", self.rgb and self.textured),
        ]
        return "#version 330\n" + "".join(f"#define {k}\n" for k, on in flags if on)

    def fragment_outputs(self) -> str:
        return "".join(
            f"layout(location = {i}) out {decl};\n" for i, (_, decl) in enumerate(self.outputs)
        )


_UNIFORMS = (
    "u_clip_from_obj",
    "u_cam_from_obj",
    "u_normal_cam_from_obj",
    "u_instance",
    "u_base_color",
    "u_light_to",
    "u_ambient",
    "u_diffuse",
    "u_specular",
    "u_shininess",
)

# Vertex attributes: name -> (moderngl format, _MeshArrays field).
_ATTRIBUTES: tuple[tuple[str, str, str], ...] = (
    ("in_pos", "3f", "positions"),
    ("in_normal", "3f", "normals"),
    ("in_uv", "2f", "uvs"),
    ("in_color", "4f1", "colors"),  # normalised uint8
)


@dataclass(frozen=True)
class MeshArrays:
    """CPU-side vertex data of one mesh, ready for upload.

    Attributes:
        positions: (N, 3) float32, mm, object frame.
        normals: (N, 3) float32 unit vertex normals, object frame.
        uvs: (N, 2) float32 texture coordinates (v = 0 at the image's bottom row).
        colors: (N, 4) uint8 RGBA per-vertex colour (white when the mesh has none).
        indices: (F, 3) uint32 triangle indices, or None for an unindexed triangle list.
        image: (H, W, 4) uint8 RGBA texture, rows top first, or None.
        base_color: (4,) float32 RGBA factor in [0, 1] that multiplies texture and vertex colour.
    """

    positions: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    colors: np.ndarray
    indices: np.ndarray | None
    image: np.ndarray | None
    base_color: np.ndarray


def mesh_arrays(
    mesh: trimesh.Trimesh, default_color: tuple[int, int, int] = DEFAULT_MESH_COLOR
) -> MeshArrays:
    """Extract vertex data from a trimesh (mm): texture-mapped (TextureVisuals with UVs and a
    PIL image, or a material base colour without image), vertex-coloured or face-coloured
    (ColorVisuals), or plain (`default_color`). Normals are the mesh's vertex normals."""
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(
            f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}; for a trimesh.Scene use "
            "scene.to_mesh() or trimesh.load(path, force='mesh')"
        )
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise ValueError("mesh has no faces")
    positions = np.asarray(mesh.vertices, dtype=np.float32)
    if not np.all(np.isfinite(positions)):
        raise ValueError("mesh vertices must be finite")
    normals = _vertex_normals(mesh)
    faces = np.asarray(mesh.faces, dtype=np.uint32)
    n = len(positions)
    uvs = np.zeros((n, 2), dtype=np.float32)
    colors = np.full((n, 4), 255, dtype=np.uint8)
    image: np.ndarray | None = None
    base = np.ones(4, dtype=np.float32)
    visual: Any = mesh.visual
    kind = None if visual is None else visual.kind

    if kind == "texture":
        material = getattr(visual, "material", None)
        img = _material_image(material)
        uv = getattr(visual, "uv", None)
        if img is not None and uv is not None and len(uv) == n:
            uvs = np.asarray(uv, dtype=np.float32)
            image = np.asarray(img.convert("RGBA"), dtype=np.uint8)
            factor = getattr(material, "baseColorFactor", None)  # glTF: factor x texture
            if factor is not None:
                base = np.asarray(factor, dtype=np.float32) / 255.0
        elif material is not None and getattr(material, "main_color", None) is not None:
            base = np.asarray(material.main_color, dtype=np.float32) / 255.0
        else:
            base[:3] = np.asarray(default_color, dtype=np.float32) / 255.0
    elif kind == "vertex":
        colors = np.asarray(visual.vertex_colors, dtype=np.uint8)
    elif kind == "face":
        # per-face colours: one vertex per face corner so colours do not blend across faces
        face_colors = np.asarray(visual.face_colors, dtype=np.uint8)
        flat = faces.reshape(-1)
        return MeshArrays(
            positions=np.ascontiguousarray(positions[flat]),
            normals=np.ascontiguousarray(normals[flat]),
            uvs=np.zeros((len(flat), 2), dtype=np.float32),
            colors=np.ascontiguousarray(np.repeat(face_colors, 3, axis=0)),
            indices=None,
            image=None,
            base_color=base,
        )
    else:
        base[:3] = np.asarray(default_color, dtype=np.float32) / 255.0
    return MeshArrays(
        positions=np.ascontiguousarray(positions),
        normals=np.ascontiguousarray(normals),
        uvs=np.ascontiguousarray(uvs),
        colors=np.ascontiguousarray(colors[:, :4]),
        indices=np.ascontiguousarray(faces),
        image=image,
        base_color=base,
    )


def _vertex_normals(mesh: trimesh.Trimesh) -> np.ndarray:
    """(N, 3) float32 unit vertex normals; a vanishing one (unreferenced vertex, cancelling
    faces) is replaced by an adjacent face's normal, or +z, so shading never sees a zero."""
    normals = np.asarray(mesh.vertex_normals, dtype=np.float64).copy()
    bad = np.linalg.norm(normals, axis=1) < 1e-6
    if np.any(bad):
        face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        corner = np.full(len(normals), -1, dtype=np.int64)
        corner[np.asarray(mesh.faces).reshape(-1)] = np.repeat(np.arange(len(mesh.faces)), 3)
        fix = np.where(bad)[0]
        has_face = corner[fix] >= 0
        normals[fix[has_face]] = face_normals[corner[fix[has_face]]]
        normals[fix[~has_face]] = (0.0, 0.0, 1.0)
    return normals.astype(np.float32)


def _material_image(material: Any) -> Image.Image | None:
    """The colour texture of a trimesh SimpleMaterial (`image`) or PBRMaterial
    (`baseColorTexture`), as a PIL image, or None."""
    if material is None:
        return None
    img = getattr(material, "image", None)
    if img is None:
        img = getattr(material, "baseColorTexture", None)
    if img is None:
        return None
    if not isinstance(img, Image.Image):
        img = Image.fromarray(np.asarray(img))
    return img


@dataclass
class _GpuMesh:
    buffers: dict[str, Any]
    index_buffer: Any | None
    texture: Any | None  # None: untextured, drawn by a program without a texture fetch
    base_color: bytes
    material: Material
    cull_back_faces: bool
    corners: np.ndarray  # (8, 3) float64 corners of the object-frame bounding box, mm
    vaos: dict[_Variant, Any] = field(default_factory=dict)

    def release(self) -> None:
        for vao in self.vaos.values():
            vao.release()
        for buf in self.buffers.values():
            buf.release()
        if self.index_buffer is not None:
            self.index_buffer.release()
        if self.texture is not None:
            self.texture.release()


class _Targets:
    """Attachments of one framebuffer size (created on first use) and the framebuffer of each
    `_Variant` that draws into them."""

    # attachment name -> (components, dtype): colour RGBA8, camera z R32F, instance id R32F
    # (exact below 2**24), normals RGBA32F (RGB32F need not be colour-renderable; RGBA16F
    # would need numpy's slow float16 conversion)
    FORMATS: dict[str, tuple[int, str]] = {
        "color": (4, "f1"),
        "z": (1, "f4"),
        "instance": (1, "f4"),
        "normal": (4, "f4"),
    }

    def __init__(self, ctx: Any, width: int, height: int) -> None:
        self.ctx = ctx
        self.size = (width, height)
        self.depth = ctx.depth_renderbuffer(self.size)
        self.textures: dict[str, Any] = {}
        self._fbos: dict[tuple[bool, bool, bool], Any] = {}
        # reused CPU buffers for glReadPixels: fresh multi-MB allocations each render cost
        # more in page faults than the read itself
        self._staging: dict[str, np.ndarray] = {}

    def framebuffer(self, variant: _Variant) -> Any:
        fbo = self._fbos.get(variant.passes)
        if fbo is None:
            attachments = []
            for name, _ in variant.outputs:
                if name not in self.textures:
                    comps, dtype = self.FORMATS[name]
                    self.textures[name] = self.ctx.texture(self.size, comps, dtype=dtype)
                attachments.append(self.textures[name])
            fbo = self.ctx.framebuffer(color_attachments=attachments, depth_attachment=self.depth)
            self._fbos[variant.passes] = fbo
        return fbo

    def read(self, fbo: Any, variant: _Variant, name: str, width: int, rows: int) -> np.ndarray:
        """The bottom-left `width` x `rows` pixels of attachment `name`, in GL row order
        (bottom row first), as a view of a reused staging buffer: (rows, width, C) for colour /
        normals or (rows, width) for z / instance; valid until the next read."""
        comps, dtype = self.FORMATS[name]
        view = self._stage(name, {"f1": np.uint8, "f4": np.float32}[dtype], width, rows, comps)
        fbo.read_into(
            view,
            viewport=(0, 0, width, rows),
            components=comps,
            attachment=variant.attachment(name),
            dtype=dtype,
            alignment=1,
        )
        return view

    def read_rgb(self, fbo: Any, variant: _Variant, name: str, width: int, rows: int) -> np.ndarray:
        """Like `read` for an RGBA attachment, without alpha: (rows, width, 3), also staged."""
        rgba = self.read(fbo, variant, name, width, rows)
        view = self._stage(name + "_rgb", rgba.dtype.type, width, rows, 3)
        cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB, dst=view)
        return view

    def _stage(self, key: str, dtype: type, width: int, rows: int, comps: int) -> np.ndarray:
        """A C-contiguous (rows, width[, comps]) view of the reused flat buffer `key`."""
        stage = self._staging.get(key)
        if stage is None:
            stage = np.empty(self.size[0] * self.size[1] * comps, dtype=dtype)
            self._staging[key] = stage
        shape = (rows, width, comps) if comps > 1 else (rows, width)
        return stage[: rows * width * comps].reshape(shape)

    def release(self) -> None:
        self._staging.clear()
        for fbo in self._fbos.values():
            fbo.release()
        for tex in self.textures.values():
            tex.release()
        self.depth.release()


@dataclass(frozen=True)
class _Tile:
    """One render of a batch: its items (validated) and its camera's GL projection."""

    items: Sequence[RenderItem]
    clip_from_cv: np.ndarray  # (4, 4) float64
    T_cam_from_obj: np.ndarray  # (M, 4, 4) float64, one per item
    dets: np.ndarray  # (M,) determinant of each rotation block (< 0: mirroring pose)


class ModernGLRenderer:
    """Offscreen renderer implementing `toolsight.render.base.Renderer` with moderngl + EGL.

    Not thread-safe: use one renderer per thread. Each public call makes the renderer's context
    current and restores the previous one, so several renderers can live in one process.

    Args:
        near, far: clip planes in mm (camera z); surfaces outside [near, far] are not drawn.
        device_index: EGL device to open (GPU index on multi-GPU NVIDIA nodes).
        max_cached_sizes: framebuffer sizes kept allocated (least recently used is freed).
        max_batch_pixels: most pixels drawn into one framebuffer by `render_many` per pass.
        default_color: RGB uint8 colour of meshes without texture or colours.
        crop_to_objects: draw and read back only the window around the objects' projected
            bounding boxes when it is under half the image (same result, float rounding
            aside; much cheaper for small objects in large images).
    """

    def __init__(
        self,
        *,
        near: float = 10.0,
        far: float = 10000.0,
        device_index: int = 0,
        max_cached_sizes: int = 4,
        max_batch_pixels: int = 1 << 22,
        default_color: tuple[int, int, int] = DEFAULT_MESH_COLOR,
        crop_to_objects: bool = True,
    ) -> None:
        if not (np.isfinite(near) and np.isfinite(far) and 0 < near < far):
            raise ValueError(f"need 0 < near < far (mm), got near={near}, far={far}")
        if max_cached_sizes < 1:
            raise ValueError(f"max_cached_sizes must be >= 1, got {max_cached_sizes}")
        if max_batch_pixels < 1:
            raise ValueError(f"max_batch_pixels must be >= 1, got {max_batch_pixels}")
        if len(default_color) != 3 or not all(0 <= int(c) <= 255 for c in default_color):
            raise ValueError(f"default_color must be 3 ints in [0, 255], got {default_color}")
        self.near = float(near)
        self.far = float(far)
        self.default_color = (int(default_color[0]), int(default_color[1]), int(default_color[2]))
        self._max_cached_sizes = int(max_cached_sizes)
        self._max_batch_pixels = int(max_batch_pixels)
        self.crop_to_objects = bool(crop_to_objects)
        try:
            create: Any = moderngl.create_standalone_context  # its stub types **kwargs as dicts
            self._ctx = create(backend="egl", require=330, device_index=int(device_index))
        except Exception as err:  # glcontext raises plain Exceptions for missing libraries
            raise RendererUnavailableError(
                f"could not create a headless OpenGL 3.3 context with EGL "
                f"(device_index={device_index}): {err}. {_APT_HINT}"
            ) from err
        self._released = False
        with self._ctx:
            self._ctx.enable(moderngl.DEPTH_TEST)
            self._ctx.disable(moderngl.CULL_FACE)
            self._max_size = int(self._ctx.info["GL_MAX_TEXTURE_SIZE"])
            self._programs: dict[_Variant, tuple[Any, dict[str, Any]]] = {}
            for rgb in (True, False):  # the common variants; the others compile on first use
                self._program(_Variant(rgb=rgb, ids=False, normals=False))
        self._meshes: dict[str, _GpuMesh] = {}
        self._targets: OrderedDict[tuple[int, int], _Targets] = OrderedDict()

    # -- public API ---------------------------------------------------------------------------

    @property
    def gl_info(self) -> dict[str, Any]:
        """GL vendor / renderer / version strings of the context."""
        self._check_alive()
        return {k: self._ctx.info[k] for k in ("GL_VENDOR", "GL_RENDERER", "GL_VERSION")}

    def add_mesh(
        self,
        key: str,
        mesh: trimesh.Trimesh,
        material: Material | None = None,
        *,
        cull_back_faces: bool | None = None,
    ) -> None:
        """Upload `mesh` (mm, object frame) under `key`, replacing a mesh of the same key.

        Texture-mapped, vertex- or face-coloured and plain meshes are supported; shading uses
        the mesh's vertex normals (call `mesh.unmerge_vertices()` first for flat shading).
        `material` overrides the light's specular strength / shininess for this mesh.
        `cull_back_faces`: skip triangles facing away from the camera, which halves the
        per-triangle cost and changes nothing seen from outside a closed mesh; None (default)
        turns it on for closed, consistently wound meshes (`mesh.is_volume`). A camera inside
        such a mesh then sees nothing of it.
        """
        self._check_alive()
        if not isinstance(key, str) or not key:
            raise ValueError(f"key must be a non-empty string, got {key!r}")
        if material is not None and not isinstance(material, Material):
            raise ValueError(f"material must be a Material or None, got {type(material).__name__}")
        arrays = mesh_arrays(mesh, self.default_color)
        cull = bool(mesh.is_volume) if cull_back_faces is None else bool(cull_back_faces)
        with self._ctx:
            buffers = {
                name: self._ctx.buffer(getattr(arrays, attr).tobytes())
                for name, _, attr in _ATTRIBUTES
            }
            index_buffer = (
                self._ctx.buffer(arrays.indices.tobytes()) if arrays.indices is not None else None
            )
            texture = None
            if arrays.image is not None:
                h, w = arrays.image.shape[:2]
                # PIL rows run top first, GL texture rows bottom first (uv v = 0 at the bottom)
                texture = self._ctx.texture((w, h), 4, data=flip_gl_image(arrays.image).tobytes())
                texture.build_mipmaps()
                texture.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            if key in self._meshes:
                self._meshes.pop(key).release()
            self._meshes[key] = _GpuMesh(
                buffers=buffers,
                index_buffer=index_buffer,
                texture=texture,
                base_color=np.asarray(arrays.base_color, dtype=np.float32).tobytes(),
                material=material or Material(),
                cull_back_faces=cull,
                corners=_box_corners(arrays.positions),
            )

    def has_mesh(self, key: str) -> bool:
        return key in self._meshes

    def remove_mesh(self, key: str) -> None:
        """Free the GPU data of `key` (no-op when it is not registered)."""
        self._check_alive()
        gm = self._meshes.pop(key, None)
        if gm is not None:
            with self._ctx:
                gm.release()

    def render(
        self,
        items: Sequence[RenderItem],
        camera: Camera,
        *,
        rgb: bool = True,
        normals: bool = False,
        light: Light | None = None,
        background: tuple[int, int, int] = (0, 0, 0),
    ) -> RenderOutput:
        """Render `items` (poses `T_cam_from_obj`, mm) seen by `camera` (its K and size; its
        extrinsics are not used) into (H, W) passes; see `RenderOutput` for shapes and dtypes.

        `camera` must be distortion-free (render with `camera.undistorted()` and compare with
        undistorted images). `rgb=False` skips shading and colour readback (cheaper);
        `normals=True` adds camera-frame normals. `background` is the RGB uint8 clear colour.
        """
        return self.render_many(
            [items], [camera], rgb=rgb, normals=normals, light=light, background=background
        )[0]

    def render_many(
        self,
        items_per_render: Sequence[Sequence[RenderItem]],
        cameras: Camera | Sequence[Camera],
        *,
        rgb: bool = True,
        normals: bool = False,
        light: Light | None = None,
        background: tuple[int, int, int] = (0, 0, 0),
    ) -> list[RenderOutput]:
        """Render many scenes at once, e.g. 252 pose hypotheses in 160x160 crops.

        `cameras` is one camera for all renders or one per render. Renders of the same image
        size are drawn into one tall framebuffer and read back together, which removes most of
        the per-render overhead; with `crop_to_objects`, a render whose objects cover under
        half its image draws just their window instead. Returns one `RenderOutput` per entry
        of `items_per_render`; batched ones hold C-contiguous views into one (N, H, W[, C])
        block per size.
        """
        self._check_alive()
        n = len(items_per_render)
        if isinstance(cameras, Camera):
            cams: Sequence[Camera] = [cameras] * n
        else:
            cams = list(cameras)
            if len(cams) != n:
                raise ValueError(
                    f"cameras must be one Camera or one per render ({n}), got {len(cams)}"
                )
        light = light if light is not None else Light()
        light_to = _light_towards(light)
        bg = _background(background)
        groups: dict[tuple[int, int], list[int]] = {}
        tiles: dict[int, _Tile] = {}
        outputs: list[RenderOutput | None] = [None] * n
        for i, (items, cam) in enumerate(zip(items_per_render, cams, strict=True)):
            tile = self._tile(items, cam)  # validates
            window = self._object_window(items, cam) if self.crop_to_objects else None
            if window is not None:
                outputs[i] = self._render_window(
                    items, cam, window, rgb, normals, light, light_to, bg, background
                )
            else:
                tiles[i] = tile
                groups.setdefault((cam.width, cam.height), []).append(i)
        with self._ctx:
            for (w, h), idx in groups.items():
                most = max(1, min(self._max_size // h, self._max_batch_pixels // (w * h)))
                n_passes = -(-len(idx) // most)
                per_pass = -(-len(idx) // n_passes)  # balanced passes
                # framebuffers hold a power-of-two number of tiles, so that batches of varying
                # size reuse a few cached framebuffers
                capacity = min(most, 1 << (per_pass - 1).bit_length())
                for start in range(0, len(idx), per_pass):
                    chunk = idx[start : start + per_pass]
                    outs = self._render_tiles(
                        [tiles[i] for i in chunk],
                        w,
                        h,
                        (w, capacity * h),
                        rgb,
                        normals,
                        light,
                        light_to,
                        bg,
                    )
                    for i, out in zip(chunk, outs, strict=True):
                        outputs[i] = out
        return [o for o in outputs if o is not None]

    def _render_window(
        self,
        items: Sequence[RenderItem],
        camera: Camera,
        window: tuple[int, int, int, int],
        rgb: bool,
        normals: bool,
        light: Light,
        light_to: np.ndarray,
        bg: tuple[float, float, float],
        background: tuple[int, int, int],
    ) -> RenderOutput:
        """Draw only `window` (left, top, width, height) of the image, the objects' projected
        bounding box (a crop render equals that window of the full render, see the tests),
        and paste it into background images of the camera's size."""
        left, top, w, h = window
        H, W = camera.height, camera.width
        out = RenderOutput(
            depth=np.zeros((H, W), np.float32),
            mask=np.zeros((H, W), bool),
            instance=np.zeros((H, W), np.int32),
            rgb=_filled_image(H, W, _background_u8(background)) if rgb else None,
            normals=np.zeros((H, W, 3), np.float32) if normals else None,
        )
        if w == 0 or h == 0:  # nothing in front of the camera projects into the image
            return out
        tile = self._tile(items, camera.crop(left, top, w, h))
        with self._ctx:
            part = self._render_tiles([tile], w, h, (W, H), rgb, normals, light, light_to, bg)[0]
        win = np.s_[top : top + h, left : left + w]
        for name in ("depth", "mask", "instance", "rgb", "normals"):
            full = getattr(out, name)
            if full is not None:
                full[win] = getattr(part, name)
        return out

    def release(self) -> None:
        """Free all GPU resources and the context; the renderer is unusable afterwards."""
        if self._released:
            return
        with self._ctx:
            for gm in self._meshes.values():
                gm.release()
            for tgt in self._targets.values():
                tgt.release()
            for prog, _ in self._programs.values():
                prog.release()
        self._meshes.clear()
        self._targets.clear()
        self._ctx.release()
        self._released = True

    def __enter__(self) -> ModernGLRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    # -- internals ----------------------------------------------------------------------------

    def _check_alive(self) -> None:
        if self._released:
            raise RuntimeError("this ModernGLRenderer was released")

    def _program(self, variant: _Variant) -> tuple[Any, dict[str, Any]]:
        """Compiled program of `variant` and its active uniforms (built on first use)."""
        entry = self._programs.get(variant)
        if entry is None:
            head = variant.defines()
            prog = self._ctx.program(
                vertex_shader=head + _VERTEX_SHADER,
                fragment_shader=head + variant.fragment_outputs() + _FRAGMENT_SHADER,
            )
            uniforms = {n: prog[n] for n in _UNIFORMS if prog.get(n, None) is not None}
            entry = (prog, uniforms)
            self._programs[variant] = entry
        return entry

    def _vao(self, gm: _GpuMesh, variant: _Variant) -> Any:
        vao = gm.vaos.get(variant)
        if vao is None:
            prog = self._program(variant)[0]
            content = [
                (gm.buffers[name], fmt, name)
                for name, fmt, _ in _ATTRIBUTES
                if prog.get(name, None) is not None
            ]
            vao = self._ctx.vertex_array(
                prog, content, index_buffer=gm.index_buffer, index_element_size=4
            )
            gm.vaos[variant] = vao
        return vao

    def _tile(self, items: Sequence[RenderItem], camera: Camera) -> _Tile:
        if not isinstance(camera, Camera):
            raise ValueError(f"camera must be a Camera, got {type(camera).__name__}")
        if camera.has_distortion:
            raise ValueError(
                "camera has lens distortion, which a rasteriser cannot draw: render with "
                "camera.undistorted() and compare with camera.undistort_image(...)"
            )
        if camera.height > self._max_size or camera.width > self._max_size:
            raise ValueError(
                f"image size {camera.width}x{camera.height} exceeds the GL limit {self._max_size}"
            )
        for item in items:
            if not isinstance(item, RenderItem):
                raise ValueError(f"items must be RenderItems, got {type(item).__name__}")
            if item.mesh_key not in self._meshes:
                raise ValueError(
                    f"unknown mesh_key {item.mesh_key!r}; registered: {sorted(self._meshes)}"
                )
            if not 1 <= int(item.instance_id) <= MAX_INSTANCE_ID:
                raise ValueError(
                    f"instance_id must be in [1, {MAX_INSTANCE_ID}], got {item.instance_id}"
                )
        Ts = (
            np.stack([_as_T(item.T_cam_from_obj) for item in items])
            if items
            else np.zeros((0, 4, 4))
        )
        dets = np.linalg.det(Ts[:, :3, :3]) if items else np.zeros(0)
        if np.any(np.abs(dets) < 1e-12):
            raise ValueError("T_cam_from_obj has a singular rotation block")
        P = gl_projection_from_K(camera.K, camera.width, camera.height, self.near, self.far)
        return _Tile(items=items, clip_from_cv=P @ T_gl_from_cv, T_cam_from_obj=Ts, dets=dets)

    def _object_window(
        self, items: Sequence[RenderItem], camera: Camera
    ) -> tuple[int, int, int, int] | None:
        """Pixel window (left, top, width, height) holding the projected bounding boxes of all
        `items`, with a 1 px margin and clipped to the image, or None when cropping does not
        pay (the window covers most of the image, a box reaches behind the near plane, or the
        arguments are invalid, which the full path then reports)."""
        if not items or not isinstance(camera, Camera) or camera.has_distortion:
            return None
        boxes = []
        for item in items:
            gm = self._meshes.get(item.mesh_key) if isinstance(item, RenderItem) else None
            T = np.asarray(item.T_cam_from_obj, dtype=np.float64) if gm is not None else None
            if gm is None or T is None or T.shape != (4, 4) or not np.all(np.isfinite(T)):
                return None
            boxes.append(gm.corners @ T[:3, :3].T + T[:3, 3])
        X = np.concatenate(boxes)
        if np.any(X[:, 2] <= self.near):
            return None
        # the projection of a box in front of the camera lies in the hull of its corners'
        uv = camera.project_cam(X)
        left = max(int(np.floor(uv[:, 0].min())) - 1, 0)
        top = max(int(np.floor(uv[:, 1].min())) - 1, 0)
        right = min(int(np.ceil(uv[:, 0].max())) + 1, camera.width - 1)
        bottom = min(int(np.ceil(uv[:, 1].max())) + 1, camera.height - 1)
        w, h = max(right - left + 1, 0), max(bottom - top + 1, 0)
        if w * h > _CROP_MAX_FRACTION * camera.width * camera.height:
            return None
        return (left, top, w, h) if w and h else (0, 0, 0, 0)

    def _targets_for(self, width: int, height: int) -> _Targets:
        key = (width, height)
        tgt = self._targets.get(key)
        if tgt is None:
            while len(self._targets) >= self._max_cached_sizes:
                _, old = self._targets.popitem(last=False)
                old.release()
            tgt = _Targets(self._ctx, width, height)
            self._targets[key] = tgt
        else:
            self._targets.move_to_end(key)
        return tgt

    def _render_tiles(
        self,
        tiles: Sequence[_Tile],
        w: int,
        h: int,
        target: tuple[int, int],
        rgb: bool,
        normals: bool,
        light: Light,
        light_to: np.ndarray,
        bg: tuple[float, float, float],
    ) -> list[RenderOutput]:
        """Draw w x h tiles stacked vertically (tile i is the i-th band of h rows after the
        flip) into the bottom-left corner of the cached framebuffer of size `target` and read
        each requested pass back once. Context must be current."""
        tile_ids = [{int(item.instance_id) for item in tile.items} for tile in tiles]
        variant = _Variant(rgb=rgb, ids=any(len(ids) > 1 for ids in tile_ids), normals=normals)
        tgt = self._targets_for(*target)
        fbo = tgt.framebuffer(variant)
        fbo.use()
        # the bottom n tiles of the framebuffer
        _clear(fbo, len(variant.outputs), (0, 0, w, len(tiles) * h), rgb, bg)
        self._draw_tiles(fbo, tiles, variant, w, h, light, light_to)
        return _read_tiles(tgt, fbo, variant, tile_ids, w, h)

    def _draw_tiles(
        self,
        fbo: Any,
        tiles: Sequence[_Tile],
        variant: _Variant,
        w: int,
        h: int,
        light: Light,
        light_to: np.ndarray,
    ) -> None:
        """Draw every tile's items into its band of `fbo`; leaves the winding and culling
        state as it found it (ccw, no culling)."""
        rgb, normals, n = variant.rgb, variant.normals, len(tiles)
        # per-program uniforms; the light is set on a program when the call first uses it
        programs: dict[_Variant, dict[str, Any]] = {}

        def uniforms_of(v: _Variant) -> dict[str, Any]:
            u = programs.get(v)
            if u is None:
                u = self._program(v)[1]
                if rgb:
                    _set_uniform(u, "u_light_to", light_to.tobytes())
                    _set_uniform(u, "u_ambient", float(light.ambient))
                    _set_uniform(u, "u_diffuse", float(light.diffuse))
                programs[v] = u
            return u

        textured_variant = replace(variant, textured=True)
        front_ccw = True
        culling = False
        for t, tile in enumerate(tiles):
            if not tile.items:
                continue
            fbo.viewport = (0, (n - 1 - t) * h, w, h)
            clip_b, cam_b, nrm_b = _tile_matrices(tile, rgb or normals)
            for j, item in enumerate(tile.items):
                gm = self._meshes[item.mesh_key]
                v = textured_variant if rgb and gm.texture is not None else variant
                u = uniforms_of(v)
                ccw = bool(tile.dets[j] > 0)  # a mirroring pose flips the winding
                if ccw != front_ccw:
                    self._ctx.front_face = "ccw" if ccw else "cw"
                    front_ccw = ccw
                if gm.cull_back_faces != culling:
                    culling = gm.cull_back_faces
                    (self._ctx.enable if culling else self._ctx.disable)(moderngl.CULL_FACE)
                u["u_clip_from_obj"].write(clip_b[j].tobytes())
                _set_uniform(u, "u_cam_from_obj", cam_b[j].tobytes())
                if variant.ids:
                    _set_uniform(u, "u_instance", float(item.instance_id))
                if nrm_b is not None:
                    _set_uniform(u, "u_normal_cam_from_obj", nrm_b[j].tobytes())
                if rgb:
                    _set_material(u, gm, light)
                self._vao(gm, v).render(moderngl.TRIANGLES)
        if not front_ccw:
            self._ctx.front_face = "ccw"
        if culling:
            self._ctx.disable(moderngl.CULL_FACE)


def _tile_matrices(
    tile: _Tile, with_normals: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Per item of `tile`, (n, 4, 4) float32 clip-from-object and camera-from-object matrices
    and (n, 3, 3) normal matrices (None unless `with_normals`), laid out for upload."""
    Ts = tile.T_cam_from_obj
    # GL matrices are column-major: upload transposes
    clip_b = np.ascontiguousarray(
        np.matmul(tile.clip_from_cv, Ts).transpose(0, 2, 1), dtype=np.float32
    )
    cam_b = np.ascontiguousarray(Ts.transpose(0, 2, 1), dtype=np.float32)
    nrm_b = None
    if with_normals:
        # normal matrix inv(R)^T, column-major = inv(R) row-major
        nrm_b = np.ascontiguousarray(np.linalg.inv(Ts[:, :3, :3]), dtype=np.float32)
    return clip_b, cam_b, nrm_b


def _clear(
    fbo: Any,
    n_att: int,
    used: tuple[int, int, int, int],
    rgb: bool,
    bg: tuple[float, float, float],
) -> None:
    """Clear the `used` viewport of `fbo` (n_att colour attachments): colour to the
    background, the other passes to 0, depth to 1."""
    if rgb and any(bg):
        fbo.color_mask = [(True,) * 4] + [(False,) * 4] * (n_att - 1)
        fbo.depth_mask = False
        fbo.clear(bg[0], bg[1], bg[2], 1.0, viewport=used)
        fbo.color_mask = [(False,) * 4] + [(True,) * 4] * (n_att - 1)
        fbo.depth_mask = True
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=used)
        fbo.color_mask = [(True,) * 4] * n_att
    else:
        fbo.clear(0.0, 0.0, 0.0, 1.0 if rgb else 0.0, depth=1.0, viewport=used)


def _set_material(u: dict[str, Any], gm: _GpuMesh, light: Light) -> None:
    """Shading uniforms of one mesh (its material overrides the light's specular terms) and
    its texture on unit 0."""
    m = gm.material
    spec = light.specular if m.specular is None else m.specular
    shin = light.shininess if m.shininess is None else m.shininess
    _set_uniform(u, "u_specular", float(spec))
    _set_uniform(u, "u_shininess", float(shin))
    _set_uniform(u, "u_base_color", gm.base_color)
    if gm.texture is not None:
        gm.texture.use(0)


def _read_tiles(
    tgt: _Targets,
    fbo: Any,
    variant: _Variant,
    tile_ids: Sequence[set[int]],
    w: int,
    h: int,
) -> list[RenderOutput]:
    """Read the passes of `variant` for the n = len(tile_ids) stacked w x h tiles back once
    and split them into one `RenderOutput` per tile (instance ids of single-id tiles come
    from the mask)."""
    n = len(tile_ids)
    height = n * h
    depth = flip_gl_image(tgt.read(fbo, variant, "z", w, height)).reshape(n, h, w)
    mask = depth > 0
    if variant.ids:
        instance = tgt.read(fbo, variant, "instance", w, height).astype(np.int32)
        instance = flip_gl_image(instance).reshape(n, h, w)
    else:
        single = np.array([next(iter(ids), 0) for ids in tile_ids], dtype=np.int32)
        instance = mask * single[:, None, None]
    rgb_img = None
    if variant.rgb:
        rgb_img = flip_gl_image(tgt.read_rgb(fbo, variant, "color", w, height))
        rgb_img = rgb_img.reshape(n, h, w, 3)
    nrm_img = None
    if variant.normals:
        nrm_img = flip_gl_image(tgt.read_rgb(fbo, variant, "normal", w, height))
        nrm_img = nrm_img.reshape(n, h, w, 3)
    return [
        RenderOutput(
            depth=depth[t],
            mask=mask[t],
            instance=instance[t],
            rgb=None if rgb_img is None else rgb_img[t],
            normals=None if nrm_img is None else nrm_img[t],
        )
        for t in range(n)
    ]


def _box_corners(points: np.ndarray) -> np.ndarray:
    """(8, 3) float64 corners of the axis-aligned bounding box of points (N, 3)."""
    lo, hi = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
    return np.array(
        [
            [(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
            for i in (0, 1)
            for j in (0, 1)
            for k in (0, 1)
        ]
    )


def _set_uniform(uniforms: dict[str, Any], name: str, value: float | bytes) -> None:
    """Set a uniform if the compiled program kept it (unused ones are optimised away)."""
    uniform = uniforms.get(name)
    if uniform is None:
        return
    if isinstance(value, bytes):
        uniform.write(value)
    else:
        uniform.value = value


def _as_T(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_cam_from_obj must have shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("T_cam_from_obj must be finite")
    return T


def _light_towards(light: Light) -> np.ndarray:
    """(3,) float32 unit vector from a surface towards the light, OpenCV camera frame."""
    if not isinstance(light, Light):
        raise ValueError(f"light must be a Light or None, got {type(light).__name__}")
    d = tuple(float(c) for c in light.direction_cam)
    norm = math.sqrt(sum(c * c for c in d)) if len(d) == 3 else 0.0
    if not (math.isfinite(norm) and norm > 1e-12):
        raise ValueError(f"Light.direction_cam must be a finite non-zero 3-vector, got {d}")
    for name in ("ambient", "diffuse", "specular"):
        value = float(getattr(light, name))
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"Light.{name} must be finite and >= 0, got {value}")
    if not (math.isfinite(light.shininess) and light.shininess > 0):
        raise ValueError(f"Light.shininess must be > 0, got {light.shininess}")
    return np.array([-c / norm for c in d], dtype=np.float32)


def _filled_image(height: int, width: int, color: tuple[int, int, int]) -> np.ndarray:
    """(height, width, 3) uint8 image of one colour (row copies: np.full of a 3-vector is
    an order of magnitude slower)."""
    if not any(color):
        return np.zeros((height, width, 3), np.uint8)
    out = np.empty((height, width * 3), np.uint8)
    out[:] = np.tile(np.asarray(color, np.uint8), width)
    return out.reshape(height, width, 3)


def _background_u8(background: tuple[int, int, int]) -> tuple[int, int, int]:
    bg = tuple(background)
    if len(bg) != 3 or not all(0 <= int(c) <= 255 for c in bg):
        raise ValueError(f"background must be 3 ints in [0, 255], got {background}")
    return (int(bg[0]), int(bg[1]), int(bg[2]))


def _background(background: tuple[int, int, int]) -> tuple[float, float, float]:
    bg = tuple(background)
    if len(bg) != 3 or not all(0 <= int(c) <= 255 for c in bg):
        raise ValueError(f"background must be 3 ints in [0, 255], got {background}")
    return (int(bg[0]) / 255.0, int(bg[1]) / 255.0, int(bg[2]) / 255.0)
