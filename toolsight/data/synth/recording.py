"""One recording of the synthetic benchmark: which objects are where, frame by frame.

`build_recording` samples a scene (drape, room, poles, registered instruments, distractors,
gloved hands, light), uploads its meshes to the renderer and returns a `Recording`;
`advance` moves it by one frame. Rendering and writing live in `toolsight.data.synth`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from toolsight.data.synth import scene as sc
from toolsight.geometry.se3 import make_T, rotation_exp, transform_points
from toolsight.instruments.bundled import STEEL_GRIP_RGB
from toolsight.instruments.instrument import PART_NAMES, Instrument
from toolsight.render.base import Light, Renderer
from toolsight.render.material import Material

if TYPE_CHECKING:
    from toolsight.data.synth.config import SynthConfig

#: Grip colours shared by all instruments in hard mode (RGB uint8): black, the models' neutral
#: grey, grey-blue, muted blue. Drawn per recording and instrument: colour does not identify one.
HARD_GRIP_PALETTE: tuple[tuple[int, int, int], ...] = (
    (38, 38, 42),
    STEEL_GRIP_RGB,
    (92, 104, 120),
    (58, 78, 118),
)

#: Instance ids of registered instrument k of a recording: 1 + 4k + part (part < 3); every
#: other object gets an id >= `FIRST_OTHER_ID`.
IDS_PER_INSTRUMENT = 4
FIRST_OTHER_ID = 10_000

_METAL_PARTS = [i for i, n in enumerate(PART_NAMES) if n in ("steel", "satin")]

# Blinn-Phong specular overrides per mesh.
M_STEEL = Material(specular=0.6, shininess=64.0)
M_STEEL_HARD = Material(specular=1.1, shininess=110.0)
M_GRIP = Material(specular=0.12, shininess=12.0)
M_MATTE = Material(specular=0.02, shininess=4.0)
M_GLOVE = Material(specular=0.22, shininess=18.0)
M_PLASTIC = Material(specular=0.35, shininess=40.0)
M_DARK_POLE = Material(specular=0.3, shininess=30.0)
_PART_MATERIAL = {"grip": M_GRIP, "dark": M_PLASTIC}


def resolve_names(
    items: Sequence[object], designs: Sequence[str], first_obj_id: int, kinds: str, known: str
) -> list[str]:
    """The instrument names that `SynthConfig.instruments` items denote, in `designs` order:
    each item a name of `designs` or its obj_id (`first_obj_id` + position). ValueError naming
    the item when it is of another type (`kinds`: what is expected), unknown (`known`: what
    is known, appended to the message) or listed twice, or when there are none."""
    names: list[str] = []
    for s in items:
        if isinstance(s, bool) or not isinstance(s, str | int | np.integer):
            raise ValueError(f"instruments: expected {kinds}, got {s!r}")
        if isinstance(s, str):
            name = s if s in designs else None
        else:
            k = int(s) - first_obj_id
            name = designs[k] if 0 <= k < len(designs) else None
        if name is None:
            raise ValueError(f"instruments: unknown instrument {s!r}{known}")
        if name in names:
            raise ValueError(f"instruments: {s!r} is listed twice")
        names.append(name)
    if not names:
        raise ValueError("instruments: need at least one instrument (or None for all)")
    names.sort(key=list(designs).index)
    return names


def rng_stream(seed: int, *key: int) -> np.random.Generator:
    """Generator of one independent stream: `SeedSequence(seed, spawn_key=key)`."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))


#: First element of the spawn key of each random stream (then recording, frame, camera).
STREAM_RIG, STREAM_SCENE, STREAM_MOTION, STREAM_SENSOR, STREAM_TIME = range(5)


# --- instruments ---------------------------------------------------------------------------------


def _crop_texture(mesh: trimesh.Trimesh, pad_px: int = 4) -> trimesh.Trimesh:
    """A textured submesh with its texture cropped to the texels its UVs reach (plus
    `pad_px`) and UVs remapped; other meshes are returned unchanged. Keeps each part's GPU
    texture small when an atlas is shared by several parts."""
    visual = mesh.visual
    image = getattr(getattr(visual, "material", None), "image", None)
    if not isinstance(visual, trimesh.visual.TextureVisuals) or not isinstance(image, Image.Image):
        return mesh
    uv = np.asarray(visual.uv, dtype=np.float64)
    if uv.size == 0 or uv.min() < 0.0 or uv.max() > 1.0:  # wrapping UVs: keep the whole image
        return mesh
    W, H = image.size
    col = uv[:, 0] * W
    row = (1.0 - uv[:, 1]) * H
    x0 = max(int(np.floor(col.min())) - pad_px, 0)
    x1 = min(int(np.ceil(col.max())) + pad_px, W)
    y0 = max(int(np.floor(row.min())) - pad_px, 0)
    y1 = min(int(np.ceil(row.max())) + pad_px, H)
    if (x1 - x0) * (y1 - y0) >= 0.8 * W * H:
        return mesh
    new_uv = np.stack([(col - x0) / (x1 - x0), 1.0 - (row - y0) / (y1 - y0)], axis=1)
    material = trimesh.visual.material.SimpleMaterial(image=image.crop((x0, y0, x1, y1)))
    out = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=False)
    out.visual = trimesh.visual.TextureVisuals(uv=new_uv, material=material)
    return out


def split_parts(inst: Instrument) -> list[tuple[trimesh.Trimesh, str]]:
    """`render_mesh` split into "metal" / "grip" / "dark" submeshes (empty ones dropped); the
    whole mesh as "metal" when the instrument has no part labels."""
    mesh = inst.render_mesh
    labels = inst.render_face_parts
    if labels is None:
        return [(mesh, "metal")]
    groups = {
        "metal": np.isin(labels, _METAL_PARTS),
        "grip": labels == PART_NAMES.index("grip"),
        "dark": labels == PART_NAMES.index("dark"),
    }
    out: list[tuple[trimesh.Trimesh, str]] = []
    for kind, sel in groups.items():
        idx = np.flatnonzero(sel)
        if idx.size == 0:
            continue
        if idx.size == len(labels):
            out.append((mesh, kind))
            continue
        sub = mesh.submesh([idx], append=True, repair=False)
        assert isinstance(sub, trimesh.Trimesh)
        out.append((_crop_texture(sub), kind))
    return out


def grip_tinted(mesh: trimesh.Trimesh, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
    """Copy of a steel-style grip submesh with grip colour `STEEL_GRIP_RGB` changed to `rgb`:
    its texture is scaled per channel (the submesh samples only grip texels), knurl kept."""
    visual = mesh.visual
    image = getattr(getattr(visual, "material", None), "image", None)
    gain = np.asarray(rgb, np.float32) / np.maximum(np.asarray(STEEL_GRIP_RGB, np.float32), 1.0)
    out = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=False)
    if isinstance(visual, trimesh.visual.TextureVisuals) and isinstance(image, Image.Image):
        arr = np.asarray(image.convert("RGB"), dtype=np.float32) * gain
        tinted = Image.fromarray(np.clip(np.rint(arr), 0, 255).astype(np.uint8))
        material = trimesh.visual.material.SimpleMaterial(image=tinted)
        out.visual = trimesh.visual.TextureVisuals(uv=np.array(visual.uv), material=material)
    else:
        colors = np.tile(np.array([*rgb, 255], np.uint8), (len(out.vertices), 1))
        out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=colors)
    return out


class InstrumentAsset:
    """An instrument for the renderer, built (when given as a factory), measured and uploaded
    on first use.

    Attributes:
        inst: the instrument.
        shape: placement geometry of its render mesh.
        parts: [(mesh_key, kind)], kind "metal" | "grip" | "dark".
        grip_mesh: its grip submesh (hard mode re-tints it per recording), or None.
    """

    def __init__(
        self,
        renderer: Renderer,
        inst: Instrument | Callable[[], Instrument],
        prefix: str,
        hard: bool,
    ) -> None:
        self._inst = inst
        self._renderer = renderer
        self._prefix = prefix
        self._hard = hard
        self._parts: list[tuple[str, str]] | None = None
        self._shape: sc.RestShape | None = None
        self.grip_mesh: trimesh.Trimesh | None = None

    @property
    def inst(self) -> Instrument:
        if not isinstance(self._inst, Instrument):
            self._inst = self._inst()
        return self._inst

    @property
    def shape(self) -> sc.RestShape:
        if self._shape is None:
            self._shape = sc.rest_shape(self.inst.render_mesh)
        return self._shape

    @property
    def parts(self) -> list[tuple[str, str]]:
        if self._parts is None:
            self.grip_mesh = None
            self._parts = []
            for mesh, kind in split_parts(self.inst):
                key = f"{self._prefix}/{self.inst.obj_id}/{kind}"
                if kind == "metal":
                    mat = M_STEEL_HARD if self._hard else M_STEEL
                else:
                    mat = _PART_MATERIAL[kind]
                self._renderer.add_mesh(key, mesh, material=mat)
                self._parts.append((key, kind))
                if kind == "grip":
                    self.grip_mesh = mesh
        return self._parts


def upload_instrument(
    renderer: Renderer, inst: Instrument | Callable[[], Instrument], prefix: str, hard: bool
) -> InstrumentAsset:
    """`inst` (or a factory building it) for `renderer`: its parts are uploaded under
    `prefix/obj_id/kind` with per-part materials when first used."""
    return InstrumentAsset(renderer, inst, prefix, hard)


# --- scene state ---------------------------------------------------------------------------------


@dataclass
class Body:
    """A rigid object: render parts [(mesh_key, instance_id, is_metal)] and its pose (mm)."""

    parts: list[tuple[str, int, bool]]
    T_world_from_obj: np.ndarray


@dataclass
class Track:
    """A registered instrument in a recording; `glove` is the hand holding it, if any."""

    asset: InstrumentAsset
    body: Body
    lying: bool
    glove: Body | None = None
    T_obj_from_glove: np.ndarray | None = None

    @property
    def instance_ids(self) -> list[int]:
        return [iid for _, iid, _ in self.body.parts]


@dataclass
class Recording:
    """One recording's scene at the current frame.

    Attributes:
        static: objects that do not move (drape, room, poles, distractors).
        tracks: registered instruments.
        free_gloves: hands not holding an instrument.
        light_dir_world: (3,) direction the light travels, world frame.
        light: intensities (its direction is set per camera from `light_dir_world`).
        drape: the drape's height field.
        background: RGB clear colour.
        keys: renderer mesh keys owned by this recording (removed when it is done).
    """

    static: list[Body]
    tracks: list[Track]
    free_gloves: list[Body]
    light_dir_world: np.ndarray
    light: Light
    drape: sc.DrapeSurface
    background: tuple[int, int, int] = (170, 172, 170)
    keys: list[str] = field(default_factory=list)

    def bodies(self) -> list[Body]:
        """Everything to render this frame."""
        out = self.static + [t.body for t in self.tracks] + self.free_gloves
        return out + [t.glove for t in self.tracks if t.glove is not None]

    def light_for(self, T_cam_from_world: np.ndarray) -> Light:
        """The recording's light expressed in one camera's frame."""
        d = np.asarray(T_cam_from_world)[:3, :3] @ self.light_dir_world
        lt = self.light
        return Light(
            direction_cam=(float(d[0]), float(d[1]), float(d[2])),
            ambient=lt.ambient,
            diffuse=lt.diffuse,
            specular=lt.specular,
            shininess=lt.shininess,
        )


def _desaturated(mesh: trimesh.Trimesh, amount: float = 0.85) -> trimesh.Trimesh:
    """Vertex-coloured mesh with its colours desaturated by `amount` (hard-mode distractors)."""
    c = np.asarray(mesh.visual.vertex_colors, dtype=np.float64)  # type: ignore[union-attr]
    g = c[:, :3].mean(axis=1, keepdims=True)
    c[:, :3] = g + (c[:, :3] - g) * (1.0 - amount)
    mesh.visual = trimesh.visual.ColorVisuals(
        mesh, vertex_colors=np.clip(np.rint(c), 0, 255).astype(np.uint8)
    )
    return mesh


def _T(R: np.ndarray, x: float, y: float, z: float) -> np.ndarray:
    return make_T(R, np.array([x, y, z], dtype=np.float64))


class _Builder:
    """Samples one recording; every draw comes from `rng` in a fixed order."""

    def __init__(
        self, rec: int, cfg: SynthConfig, renderer: Renderer, rng: np.random.Generator
    ) -> None:
        self.cfg = cfg
        self.renderer = renderer
        self.rng = rng
        self.prefix = f"rec{rec}"
        self.keys: list[str] = []
        self.next_id = FIRST_OTHER_ID
        self.occupied: list[tuple[cKDTree, float]] = []  # (points, clearance radius) mm
        self.instrument_xy: list[np.ndarray] = []  # (N, 2) world xy of registered instruments
        self.drape = sc.sample_drape_surface(rng, cfg.fold_mm)

    def new_id(self) -> int:
        self.next_id += 1
        return self.next_id - 1

    def upload(self, name: str, mesh: trimesh.Trimesh, material: Material) -> str:
        key = f"{self.prefix}/{name}"
        self.renderer.add_mesh(key, mesh, material=material)
        self.keys.append(key)
        return key

    def is_free(self, points: np.ndarray, margin_mm: float = 5.0) -> bool:
        for tree, radius in self.occupied:
            d, _ = tree.query(points, k=1, distance_upper_bound=margin_mm + radius)
            if np.any(np.isfinite(d)):
                return False
        return True

    def occupy(self, points: np.ndarray, radius: float = 0.0) -> None:
        self.occupied.append((cKDTree(points), radius))

    # --- static scenery ---

    def scenery(self) -> list[Body]:
        rng, cfg = self.rng, self.cfg
        base_rgb = np.asarray(sc.DRAPE_COLORS[int(rng.integers(len(sc.DRAPE_COLORS)))], float)
        c = np.clip(base_rgb + rng.uniform(-10.0, 10.0, 3), 0, 255).astype(int)
        drape_rgb = (int(c[0]), int(c[1]), int(c[2]))
        w = int(cfg.drape_texture_px)
        tex = sc.cloth_texture(rng, drape_rgb, w, int(w * 0.7), stains=int(rng.integers(0, 3)))
        return [
            Body(
                [
                    (
                        self.upload("drape", sc.drape_mesh(self.drape, tex), M_MATTE),
                        self.new_id(),
                        False,
                    )
                ],
                np.eye(4),
            ),
            Body(
                [(self.upload("room", sc.room_mesh(rng), M_MATTE), self.new_id(), False)], np.eye(4)
            ),
            Body(
                [(self.upload("base", sc.table_base_mesh(), M_PLASTIC), self.new_id(), False)],
                np.eye(4),
            ),
        ]

    def poles(self) -> list[Body]:
        """Tripod-leg-like poles: beside the table (normal) or on the drape near the site
        (hard, steel)."""
        rng, cfg = self.rng, self.cfg
        lo, hi = cfg.hard_poles if cfg.hard else cfg.poles
        out = []
        for p in range(int(rng.integers(lo, hi + 1))):
            diam = rng.uniform(20.0, 35.0)
            if cfg.hard:
                r, a = rng.uniform(250.0, 450.0), rng.uniform(0.0, 2 * np.pi)
                base = np.array([r * np.cos(a), r * np.sin(a), 0.0])
                base[2] = float(self.drape.height(base[None, :2])[0]) - 5.0
                length = rng.uniform(500.0, 1000.0)
                rgb, mat, metal, tilt_max = sc.STEEL_RGB, M_STEEL_HARD, True, 10.0
            else:
                side = float(rng.choice([-1.0, 1.0]))
                if rng.random() < 0.7:  # along the long table sides
                    base = np.array([rng.uniform(-700, 700), side * rng.uniform(560, 720), 0.0])
                else:  # at the table ends
                    base = np.array([side * rng.uniform(960, 1100), rng.uniform(-450, 450), 0.0])
                base[2] = -sc.TABLE_HEIGHT_MM
                length = sc.TABLE_HEIGHT_MM + rng.uniform(300.0, 1100.0)
                steel = bool(rng.random() < 0.4)
                dark = bool(rng.random() < 0.5)
                rgb = sc.STEEL_RGB if steel else ((40, 40, 43) if dark else (90, 92, 96))
                mat, metal = (M_STEEL, True) if steel else (M_DARK_POLE, False)
                tilt_max = 20.0
            tilt_axis = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 0.0]) / np.sqrt(2.0)
            R = rotation_exp(tilt_axis * np.radians(tilt_max))
            key = self.upload(f"pole{p}", sc.pole_mesh(diam, length, rgb), mat)
            out.append(Body([(key, self.new_id(), metal)], make_T(R, base)))
            self.occupy(np.linspace(0.0, length, 80)[:, None] * R[:, 2][None, :] + base, diam / 2)
        return out

    # --- placement ---

    def place_lying(
        self,
        shape: sc.RestShape,
        rotation: Callable[[float], np.ndarray],
        half_xy: tuple[float, float],
        tries: int = 40,
    ) -> np.ndarray | None:
        """A free pose resting on the drape within +-half_xy of the origin, or None."""
        rng = self.rng
        for _ in range(tries):
            R = rotation(rng.uniform(0.0, 2 * np.pi))
            x, y = rng.uniform(-half_xy[0], half_xy[0]), rng.uniform(-half_xy[1], half_xy[1])
            z = sc.settle_height(shape, R, np.array([x, y]), self.drape)
            T = _T(R, x, y, z)
            pts = transform_points(T, shape.points)
            if self.is_free(pts):
                self.occupy(pts)
                return T
        return None

    def lying(self, shape: sc.RestShape) -> Callable[[float], np.ndarray]:
        """yaw -> R_world_from_obj resting on a random facet of `shape`."""

        def rotation(yaw: float) -> np.ndarray:
            return sc.lying_rotation(shape, self.rng, yaw)

        return rotation

    def place_air(self, shape: sc.RestShape, half_xy: tuple[float, float]) -> np.ndarray:
        """A held pose 30-200 mm (`air_height_mm`) above the drape, tilted; the last try is
        kept when every try collides."""
        rng, cfg = self.rng, self.cfg
        T = np.eye(4)
        pts = shape.points
        for _ in range(40):
            R = sc.air_rotation(shape, rng, rng.uniform(0.0, 2 * np.pi), cfg.air_pitch_deg)
            x, y = rng.uniform(-half_xy[0], half_xy[0]), rng.uniform(-half_xy[1], half_xy[1])
            z = sc.settle_height(
                shape, R, np.array([x, y]), self.drape, rng.uniform(*cfg.air_height_mm)
            )
            T = _T(R, x, y, z)
            pts = transform_points(T, shape.points)
            if self.is_free(pts):
                break
        self.occupy(pts)
        return T

    def instrument_parts(
        self, asset: InstrumentAsset, first_id: int | None
    ) -> list[tuple[str, int, bool]]:
        """Render parts (key, instance id, is_metal); in hard mode the grip is re-tinted from
        `HARD_GRIP_PALETTE`."""
        out = []
        for j, (key, kind) in enumerate(asset.parts):
            if kind == "grip" and self.cfg.hard and asset.grip_mesh is not None:
                rgb = HARD_GRIP_PALETTE[int(self.rng.integers(len(HARD_GRIP_PALETTE)))]
                key = self.upload(
                    f"grip{asset.inst.obj_id}", grip_tinted(asset.grip_mesh, rgb), M_GRIP
                )
            iid = self.new_id() if first_id is None else first_id + j
            out.append((key, iid, kind == "metal"))
        return out

    # --- content ---

    def instruments(self, registered: list[InstrumentAsset]) -> list[Track]:
        rng, cfg = self.rng, self.cfg
        half = (float(cfg.site_radius_mm[0]), float(cfg.site_radius_mm[1]))
        lo, hi = cfg.instruments_per_frame
        n = min(int(rng.integers(lo, hi + 1)), len(registered))
        chosen = sorted(int(i) for i in rng.choice(len(registered), size=n, replace=False))
        tracks = []
        for k, ai in enumerate(chosen):
            asset = registered[ai]
            shape = asset.shape
            parts = self.instrument_parts(asset, 1 + IDS_PER_INSTRUMENT * k)
            lying = bool(rng.random() >= cfg.air_prob)
            T = None
            if lying:
                T = self.place_lying(shape, self.lying(shape), half)
            if T is None:
                lying = False
                T = self.place_air(shape, half)
            track = Track(asset, Body(parts, T), lying)
            self.instrument_xy.append(transform_points(T, shape.points)[:, :2])
            if not lying and rng.random() < cfg.hold_prob:
                self.attach_glove(track, f"hglove{k}")
            tracks.append(track)
        return tracks

    def attach_glove(self, track: Track, name: str) -> None:
        """A gloved hand holding a held instrument: palm beyond its upper end, fingers along
        the handle (covering roughly its back 20-40 %), the hand rolled to one side."""
        rng = self.rng
        rgb = sc.GLOVE_COLORS[int(rng.integers(len(sc.GLOVE_COLORS)))]
        key = self.upload(name, sc.glove_mesh(rgb, rng), M_GLOVE)
        shape = track.asset.shape
        T_wo = track.body.T_world_from_obj
        a = shape.long_axis  # the +a end is the lower one (air_rotation)
        up = T_wo[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        z_g = up - (up @ a) * a
        z_g /= np.linalg.norm(z_g)
        z_g = rotation_exp(a * np.radians(rng.uniform(-55.0, 55.0))) @ z_g
        y_g = np.cross(z_g, a)
        origin = -a * (shape.half_length_mm + rng.uniform(45.0, 75.0)) + z_g * (
            shape.half_thickness_mm + rng.uniform(6.0, 12.0)
        )
        track.T_obj_from_glove = make_T(np.stack([a, y_g, z_g], 1), origin)
        track.glove = Body([(key, self.new_id(), False)], T_wo @ track.T_obj_from_glove)

    def distractors(self, others: list[InstrumentAsset]) -> list[Body]:
        """Unregistered objects on the drape: other bundled instruments (each at most once),
        gauze, sponges, tubes, clamps."""
        rng, cfg = self.rng, self.cfg
        pool = list(others)
        area = (450.0, 320.0)
        out = []
        lo, hi = cfg.distractors
        for d in range(int(rng.integers(lo, hi + 1))):
            kinds = ["instrument", "gauze", "sponge", "tube", "clamp"]
            p = [0.3, 0.2, 0.15, 0.15, 0.2] if pool else [0.0, 0.3, 0.2, 0.2, 0.3]
            kind = kinds[int(rng.choice(len(kinds), p=p))]
            if kind == "instrument":
                asset = pool.pop(int(rng.integers(len(pool))))
                T = self.place_lying(asset.shape, self.lying(asset.shape), area)
                if T is not None:
                    out.append(Body(self.instrument_parts(asset, None), T))
                continue
            if kind == "gauze":
                mesh, mat, metal = sc.gauze_mesh(rng), M_MATTE, False
            elif kind == "sponge":
                mesh, mat, metal = sc.sponge_mesh(rng), M_MATTE, False
            elif kind == "tube":
                mesh, mat, metal = sc.tube_mesh(rng), M_PLASTIC, False
            else:
                mesh, mat, metal = sc.clamp_mesh(rng), M_STEEL_HARD if cfg.hard else M_STEEL, True
            if cfg.hard and not metal:
                mesh = _desaturated(mesh)
            T = self.place_lying(sc.rest_shape(mesh), sc.rotation_z, area)
            if T is not None:
                out.append(Body([(self.upload(f"dis{d}", mesh, mat), self.new_id(), metal)], T))
        return out

    def free_gloves(self) -> list[Body]:
        """Hands above the site, reaching in from the surgeon's side (-y) or a table end."""
        rng, cfg = self.rng, self.cfg
        lo, hi = cfg.occluders
        half = 1.2 * np.asarray(cfg.site_radius_mm, dtype=np.float64)
        out = []
        for g in range(int(rng.integers(lo, hi + 1))):
            rgb = sc.GLOVE_COLORS[int(rng.integers(len(sc.GLOVE_COLORS)))]
            key = self.upload(f"glove{g}", sc.glove_mesh(rgb, rng), M_GLOVE)
            yaw = np.pi / 2 + rng.uniform(-0.9, 0.9)  # fingers towards +y, forearm towards -y
            if rng.random() < 0.25:
                yaw += float(rng.choice([-1.0, 1.0])) * np.pi / 2
            pitch = np.radians(rng.uniform(5.0, 30.0))
            R = sc.rotation_z(yaw) @ rotation_exp(np.array([0.0, pitch, 0.0]))
            # the palm keeps `glove_clearance_mm` (xy) from every instrument: hands occlude
            # parts of instruments, not whole ones
            trees = [cKDTree(p) for p in self.instrument_xy]
            for _ in range(30):
                xy = rng.uniform(-half, half)
                if all(t.query(xy)[0] >= cfg.glove_clearance_mm for t in trees):
                    break
            z = float(self.drape.height(xy[None])[0]) + rng.uniform(45.0, 170.0)
            out.append(Body([(key, self.new_id(), False)], _T(R, xy[0], xy[1], z)))
        return out

    def light(self) -> tuple[np.ndarray, Light]:
        """One directional light from above (elevation 45-88 degrees)."""
        rng = self.rng
        el = np.radians(rng.uniform(45.0, 88.0))
        az = rng.uniform(0.0, 2 * np.pi)
        d_world = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        if self.cfg.hard:
            amb, dif = rng.uniform(0.2, 0.45), rng.uniform(0.6, 1.0)
        else:
            amb, dif = rng.uniform(0.32, 0.5), rng.uniform(0.5, 0.8)
        return d_world, Light(ambient=amb, diffuse=dif, specular=0.2, shininess=32.0)


def build_recording(
    rec: int,
    cfg: SynthConfig,
    renderer: Renderer,
    registered: list[InstrumentAsset],
    others: list[InstrumentAsset],
) -> Recording:
    """Sample recording `rec` from its own random stream and upload its meshes.

    Args:
        rec: recording index.
        cfg: the dataset config.
        renderer: receives the recording's meshes (keys `rec{rec}/...`, listed in `keys`).
        registered: instruments that may appear as ground truth (1-3 of them are used).
        others: bundled instruments that are not registered (distractors).
    """
    b = _Builder(rec, cfg, renderer, rng_stream(cfg.seed, STREAM_SCENE, rec))
    static = b.scenery() + b.poles()
    tracks = b.instruments(registered)
    static += b.distractors(others)
    free = b.free_gloves()
    d_world, light = b.light()
    return Recording(static, tracks, free, d_world, light, b.drape, keys=b.keys)


def advance(scene: Recording, rng: np.random.Generator, cfg: SynthConfig) -> None:
    """Move instruments (and their hands) and free hands by one frame of small motion:
    lying instruments slide and turn on the drape, held ones drift and rotate, staying at
    least 20 mm above it."""
    for tr in scene.tracks:
        if tr.lying:
            slide_lying(tr, scene.drape, rng, cfg)
        else:
            drift_held(tr, scene.drape, rng, cfg)
        carry_glove(tr)
    move_free_gloves(scene, rng, cfg)


def slide_lying(
    tr: Track, drape: sc.DrapeSurface, rng: np.random.Generator, cfg: SynthConfig
) -> None:
    """One frame of motion of a lying instrument: it slides by `motion_mm` and turns about z
    by `motion_deg`, resting on `drape`."""
    T = tr.body.T_world_from_obj
    xy = T[:2, 3] + rng.normal(0.0, cfg.motion_mm, 2)
    R = sc.rotation_z(np.radians(rng.normal(0.0, cfg.motion_deg))) @ T[:3, :3]
    z = sc.settle_height(tr.asset.shape, R, xy, drape)
    tr.body.T_world_from_obj = _T(R, xy[0], xy[1], z)


def drift_held(
    tr: Track, drape: sc.DrapeSurface, rng: np.random.Generator, cfg: SynthConfig
) -> None:
    """One frame of motion of a held instrument: it drifts by `motion_mm` and rotates by
    `motion_deg`, staying at least 20 mm above `drape`."""
    T = tr.body.T_world_from_obj
    xy = T[:2, 3] + rng.normal(0.0, cfg.motion_mm, 2)
    R = rotation_exp(rng.normal(0.0, np.radians(cfg.motion_deg), 3)) @ T[:3, :3]
    z_min = sc.settle_height(tr.asset.shape, R, xy, drape, 20.0)
    z = max(float(T[2, 3]) + rng.normal(0.0, cfg.motion_mm), z_min)
    tr.body.T_world_from_obj = _T(R, xy[0], xy[1], z)


def carry_glove(tr: Track) -> None:
    """Move the hand holding `tr` (if any) with the instrument."""
    if tr.glove is not None and tr.T_obj_from_glove is not None:
        tr.glove.T_world_from_obj = tr.body.T_world_from_obj @ tr.T_obj_from_glove


def move_free_gloves(scene: Recording, rng: np.random.Generator, cfg: SynthConfig) -> None:
    """One frame of motion of the free hands: rotation and shift at twice the instruments'
    motion scale (`motion_deg`, `motion_mm`)."""
    for g in scene.free_gloves:
        T = g.T_world_from_obj
        R = rotation_exp(rng.normal(0.0, np.radians(2.0 * cfg.motion_deg), 3)) @ T[:3, :3]
        g.T_world_from_obj = make_T(R, T[:3, 3] + rng.normal(0.0, 2.0 * cfg.motion_mm, 3))
