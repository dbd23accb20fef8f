"""Public request/response models of the gateway's `/v1` API.

Request encoding (practical for curl and Python):

* `POST /v1/instruments`: multipart/form-data with a file part `mesh` (.obj/.ply/.stl/.glb/
  .gltf, or a .zip holding the mesh + its textures/.mtl/.bin) and a text part `metadata`
  holding `InstrumentMetadata` as JSON.
* `POST /v1/estimate` and `POST /v1/jobs/estimate`: multipart/form-data with a text part
  `request` holding `EstimateRequest` as JSON, plus one file part per image. A view's `rgb`
  (and optional `depth`) field names its part; the defaults are `rgb_<cam_id>` and
  `depth_<cam_id>`. RGB: PNG or JPEG (8-bit; grey is replicated). Depth: single-channel
  16-bit PNG, mm = value * `depth_scale`, 0 = missing.

    curl -F request=@request.json -F rgb_0=@cam0.png -F depth_0=@cam0_depth.png ... \\
         http://127.0.0.1:8000/v1/estimate

Transforms are named by their frames (`T_cam_from_world`: x_cam = T @ x_world), mm, OpenCV
cameras. BOP's `cam_R_w2c` (9 values row-major, or 3x3) + `cam_t_w2c` (mm) are accepted instead.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from services.common.model_store import MAX_OBJ_ID
from services.common.stage_api import Backends, PoseOptions
from services.common.tracks import TRACK_ID_PATTERN
from services.gateway.rig_schemas import RigCalibrationInfo, RigCreate, RigCreated, RigInfo
from services.gateway.schema_base import MAX_CAM_ID, MAX_DIST_COEFF
from services.gateway.schema_base import InputModel as _Input
from services.gateway.schema_base import OutputModel as _Model

_POSE = PoseOptions()

#: largest depth_scale, mm per depth unit (1000: depth stored in metres).
MAX_DEPTH_SCALE = 1000.0


# --- instruments -------------------------------------------------------------------------------


class ContinuousSymmetryIn(_Input):
    axis: list[float] = Field(min_length=3, max_length=3)
    offset: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0], min_length=3, max_length=3)


class InstrumentMetadata(_Input):
    """The `metadata` part of `POST /v1/instruments`."""

    name: str = Field(min_length=1, max_length=128, description="no control characters")
    units: Literal["mm", "cm", "m"] = Field(description="length unit of the mesh file")
    symmetries_discrete: list[list[float]] = Field(
        default_factory=list,
        description="(4, 4) transforms as 16 values row-major, object frame (mm, after centring)",
    )
    symmetries_continuous: list[ContinuousSymmetryIn] = Field(default_factory=list)
    obj_id: int | None = Field(
        None,
        ge=1,
        le=MAX_OBJ_ID,
        description=f"BOP object id to use, 1..{MAX_OBJ_ID} (default: the next free one)",
    )
    center: bool = Field(True, description="BOP-centre the mesh (bbox centre at the origin)")
    mesh_file: str | None = Field(
        None, max_length=255, description="the mesh inside a zip, when it holds several"
    )
    check_extents: bool = Field(
        True,
        description="refuse (422, with a unit hint) a mesh whose largest extent is outside "
        "20-600 mm in the declared units; false registers it anyway",
    )

    @field_validator("name", "mesh_file")
    @classmethod
    def _printable(cls, v: str | None) -> str | None:
        from services.gateway.validation import control_characters

        bad = control_characters(v) if v is not None else []
        if bad:
            raise ValueError(f"must not contain control characters ({', '.join(bad[:5])})")
        return v


class InstrumentAccepted(_Model):
    id: str
    obj_id: int
    status: str
    job_id: str
    status_url: str


class InstrumentInfo(_Model):
    model_config = ConfigDict(extra="ignore")

    id: str
    name: str
    units: str
    obj_id: int
    center: bool
    status: Literal["pending", "rendering", "ready", "failed"]
    progress: float = Field(description="0..1")
    error: str | None = None
    warnings: list[str] = Field(default_factory=list)
    models_info: dict[str, Any] | None = Field(None, description="BOP models_info entry (mm)")
    mesh_hash: str | None = None
    source_offset_mm: list[float] | None = Field(
        None, description="x_obj = x_file * units_to_mm + source_offset_mm"
    )
    templates: dict[str, Any] | None = None
    created_at: float
    updated_at: float


# --- estimate ----------------------------------------------------------------------------------


class ViewInput(_Input):
    """One calibrated view of the frame set."""

    cam_id: int = Field(ge=0, le=MAX_CAM_ID)
    rgb: str | None = Field(
        None, max_length=128, description="name of the RGB file part (default rgb_<cam_id>)"
    )
    depth: str | None = Field(
        None,
        max_length=128,
        description="name of the 16-bit depth PNG part (default depth_<cam_id> if sent)",
    )
    depth_scale: float = Field(
        1.0, gt=0, le=MAX_DEPTH_SCALE, description="mm per depth unit (at most 1000)"
    )
    width: int | None = Field(
        None, ge=1, le=65535, description="declared image width, px (checked)"
    )
    height: int | None = Field(
        None, ge=1, le=65535, description="declared image height, px (checked)"
    )
    K: list[float] | list[list[float]] | None = Field(
        None, description="3x3 intrinsics (or 9 values); required unless the request has a rig_id"
    )
    dist: list[Annotated[float, Field(ge=-MAX_DIST_COEFF, le=MAX_DIST_COEFF)]] | None = Field(
        None, max_length=14, description="OpenCV distortion (4/5/8/12/14), |value| <= 1e4"
    )
    T_cam_from_world: list[list[float]] | list[float] | None = Field(
        None, description="4x4 (or 16 values) extrinsics, mm"
    )
    cam_R_w2c: list[float] | list[list[float]] | None = Field(None, description="BOP rotation")
    cam_t_w2c: list[float] | None = Field(None, description="BOP translation, mm")
    timestamp_us: int = Field(0, ge=0, le=2**63 - 1)


class EstimateOptions(_Input):
    instrument_ids: list[Annotated[str, Field(max_length=64)]] | None = Field(
        None,
        max_length=256,
        description="instruments to look for (default: every ready instrument)",
    )
    views: list[Annotated[int, Field(ge=0, le=MAX_CAM_ID)]] | None = Field(
        None, max_length=64, description="cam_ids to use (default: all)"
    )
    # the defaults are the pose stages' (`PoseOptions`, from `PipelineConfig`)
    refine: bool = Field(_POSE.refine, description="contour refinement on/off")
    use_depth: bool = Field(_POSE.use_depth, description="use depth where sent")
    backends: Backends = Field(default_factory=Backends)
    max_instances_per_class: int | None = Field(_POSE.max_instances_per_class, ge=1, le=1000)
    min_instance_score: float = _POSE.min_instance_score


class EstimateRequest(_Input):
    """The `request` part of `POST /v1/estimate`."""

    views: list[ViewInput] = Field(
        min_length=1, description="the calibrated views (at most TOOLSIGHT_MAX_VIEWS, else 413)"
    )
    options: EstimateOptions = Field(default_factory=EstimateOptions)
    job_id: str | None = Field(
        None,
        max_length=128,
        description="idempotency key: a retry with the same id (and the same request) returns "
        "the same job; the same id with another request is refused (409). Ids starting with "
        "`register-` are reserved",
    )
    timeout_s: float | None = Field(None, gt=0, description="synchronous deadline (capped)")
    deadline_s: float | None = Field(
        None,
        gt=0,
        description="drop the job (status expired) unless it finishes within this many seconds "
        "of submission (default and cap: TOOLSIGHT_JOB_DEADLINE_S)",
    )
    track_id: str | None = Field(
        None,
        pattern=TRACK_ID_PATTERN,
        description="tracking mode: frame sets of one track id (sent one after the other) are "
        "refined from the previous frame set's poses where the tracker keeps them, with full "
        "detection for the instruments it loses or does not track yet; the state expires "
        "TOOLSIGHT_TRACK_TTL_S after the last frame set (then the next one starts afresh). "
        "Needs options.max_instances_per_class 1",
    )
    rig_id: str | None = Field(
        None,
        max_length=64,
        description="a registered rig (`POST /v1/rigs`): the views' cameras come from it, with "
        "its current corrections, and this frame set updates them; the views then carry no "
        "camera fields (K, dist, width, height, extrinsics)",
    )


class Pose(_Model):
    """A rigid transform, mm."""

    R: list[list[float]] = Field(description="3x3 rotation")
    t_mm: list[float] = Field(description="translation, mm")
    quaternion_xyzw: list[float] = Field(
        description="the rotation as a unit quaternion (x, y, z, w), canonical: w >= 0"
    )
    matrix: list[list[float]] = Field(description="4x4 homogeneous matrix")


def pose_model(T: np.ndarray) -> Pose | None:
    """The public form of a (4, 4) transform; None when it is not finite (no pose)."""
    from toolsight.geometry.conventions import quaternion_xyzw_from_R

    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return None
    q = quaternion_xyzw_from_R(T[:3, :3])
    return Pose(
        R=T[:3, :3].tolist(),
        t_mm=T[:3, 3].tolist(),
        quaternion_xyzw=[float(v) for v in q],
        matrix=T.tolist(),
    )


class RLE(_Model):
    size: list[int] = Field(description="[H, W]")
    counts: str = Field(description="COCO compressed RLE (column-major)")


class InstanceView(_Model):
    cam_id: int
    T_cam_from_obj: Pose | None
    bbox_xywh: list[int] | None = Field(None, description="bbox of `mask_rle`, pixels")
    mask_rle: RLE | None = Field(
        None,
        description="modal mask of the instance in this view: for an `ok` pose its rendered "
        "visible part (the other `ok` poses occlude; none in views showing fewer pixels of it "
        "than the pipeline's min_mask_px), else the detection's masklet",
    )
    detection_score: float | None = Field(
        None, description="score of this view's 2D detection (its BOP22 COCO score)"
    )
    contour_residual_px: float | None = None


class InstanceResult(_Model):
    instance_id: int = Field(description="index of the instance within this result")
    instrument_id: str
    obj_id: int
    name: str
    detection_score: float = Field(
        description="multi-view association score (path tracked: the tracker's confidence, no "
        "detection ran)"
    )
    score: float | None = Field(description="pose score (coverage x matched after refinement)")
    status: Literal["ok", "not_converged", "rejected"] = Field(
        description="path full: the verified status (ok, or rejected with the reason in "
        "`message`); path tracked: the tracker's"
    )
    message: str = ""
    T_world_from_obj: Pose | None
    views: list[InstanceView]
    diagnostics: dict[str, Any] = Field(default_factory=dict)
    timings_s: dict[str, float] = Field(default_factory=dict)
    path: Literal["full", "tracked"] = Field(
        "full",
        description="full: detection + coarse pose + refinement; tracked: refined from the "
        "previous frame set's pose (tracking mode, no detection: no masks or boxes)",
    )
    confidence: float | None = Field(
        None,
        description="probability in [0, 1] that the pose is right: path full = the image "
        "verification's calibrated confidence (`toolsight.pose.acceptance`; figures in "
        "`diagnostics.verification`, lowered by the contour residuals: "
        "`diagnostics.verification.image_confidence` is the image verification's alone); "
        "path tracked = mask coverage x matched contour fraction of the tracked refinement",
    )
    expected_error_mm: float | None = Field(
        None,
        description="path full: expected position error from the contour residuals (residual "
        "x depth / focal length, RMS over the views, `toolsight.pose.residual_error`), mm; "
        "None when not refined or on the tracked path",
    )


class InstrumentAnswer(_Model):
    """One requested instrument's answer for the frame set (`toolsight.pose.acceptance`)."""

    instrument_id: str
    obj_id: int
    name: str
    status: Literal["ok", "rejected", "absent"] = Field(
        description="ok: posed and verified; rejected: candidates were posed, none verified; "
        "absent: the detection found no candidate of it"
    )
    instance_id: int | None = Field(
        description="index into `instances` of the ok pose (rejected: of the most confident "
        "rejected one); null when absent"
    )
    confidence: float = Field(
        description="the chosen pose's confidence in [0, 1] (tracking mode, path tracked: the "
        "tracker's); 0 when absent"
    )
    reason: str = Field("", description="why it is not ok (empty when it is)")


class LostInstrument(_Model):
    """A tracked or requested instrument without a pose in this frame set (tracking mode)."""

    instrument_id: str
    obj_id: int
    name: str
    message: str = Field(description="why: the tracker's reason, then the full path's")


class TrackingInfo(_Model):
    """Tracking mode's summary of one frame set."""

    track_id: str
    state: Literal["continued", "started", "restarted"] = Field(
        description="continued: the stored state was used; started: none was stored (new "
        "track id, or expired); restarted: it belonged to other instruments or cameras"
    )
    message: str = ""
    paths: dict[str, int] = Field(description="instances per path (tracked, full) and lost")
    lost: list[LostInstrument] = Field(default_factory=list)
    tracks: int = Field(description="tracks stored for the next frame set")
    frames: int = Field(description="frame sets of this track id so far (this one included)")


class InstrumentProvenance(_Model):
    instrument_id: str
    obj_id: int
    mesh_hash: str | None = Field(description="hash of the loaded mesh (toolsight.instruments)")
    templates_key: str | None = Field(None, description="template cache key of its templates")
    registered_at: float | None = None


class Provenance(_Model):
    """What produced a result, so a pose can be traced to exactly that."""

    software_version: str = Field(description="toolsight version")
    config_hash: str = Field(description="sha256 of `config` (canonical JSON)")
    config: dict[str, Any] = Field(
        description="backends, pipeline/detection configs and template settings used"
    )
    instruments: list[InstrumentProvenance]
    model_files: dict[str, str] = Field(
        default_factory=dict, description="ONNX file (relative to the models dir) -> sha256"
    )
    libraries: dict[str, str | None] = Field(
        default_factory=dict,
        description="versions of python, numpy, scipy, opencv, onnxruntime, moderngl, trimesh "
        "and toolsight in the pipeline worker process that assembled the result (null: not "
        "installed; `toolsight.versions.library_versions`); the stage services run the same "
        "image unless deployed otherwise",
    )
    gl_renderer: str | None = Field(
        None,
        description="OpenGL renderer of the pipeline worker process that assembled the result: "
        "'<GL_RENDERER>; OpenGL <GL_VERSION>; vendor <GL_VENDOR>' of a headless EGL context on "
        "its device 0, or 'unavailable: <reason>'. The coarse_pose and refinement services do "
        "the rendering and may run on other hardware (e.g. GPU nodes)",
    )


class LeftOutInstrument(_Model):
    instrument_id: str
    name: str
    reason: str = Field(description="why it was not looked for, e.g. 'registration building'")


class EstimateResult(_Model):
    v: Literal[1] = 1
    job_id: str
    status: Literal["done"] = "done"
    instances: list[InstanceResult]
    answers: list[InstrumentAnswer] = Field(
        default_factory=list,
        description="one per requested instrument, in the request's order: the instruments "
        "with status ok are the ones in view (their pose is `instances[instance_id]`)",
    )
    left_out: list[LeftOutInstrument] = Field(
        default_factory=list,
        description="registered instruments that were not looked for because they are not "
        "ready (only when the request named no instrument_ids: then every ready one is used)",
    )
    timings_s: dict[str, float] = Field(description="per stage wall time, s")
    diagnostics: dict[str, Any] = Field(default_factory=dict)
    provenance: Provenance | None = None
    tracking: TrackingInfo | None = Field(None, description="with a request track_id")
    calibration: RigCalibrationInfo | None = Field(
        None, description="with a request rig_id: the rig's corrections after this frame set"
    )


class JobAccepted(_Model):
    job_id: str
    status: str
    status_url: str


class JobStatus(_Model):
    job_id: str
    status: Literal["queued", "running", "done", "failed", "cancelled", "expired"]
    created_at: float
    updated_at: float
    attempts: int
    error: str | None = None
    error_code: int | None = Field(None, description="HTTP status of the failure")
    result: EstimateResult | None = None


class ErrorDetail(BaseModel):
    """What went wrong: `field` names the offending field or part (e.g. `views[2].K`,
    `rgb_3`, `metadata.units`, `authorization`, `queue`); job failures carry `job_id` and
    `status` instead."""

    model_config = ConfigDict(extra="allow")

    field: str | None = None
    message: str | None = None
    job_id: str | None = None
    status: str | None = None


class ErrorResponse(BaseModel):
    """The body of every 4xx/5xx of the gateway (FastAPI's own request validation errors
    carry a list)."""

    detail: ErrorDetail | list[dict[str, Any]] | str


#: Error statuses every gateway route may answer (documented in the OpenAPI).
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in (
        (400, "malformed request"),
        (401, "no or unknown API key"),
        (403, "the API key lacks the scope"),
        (404, "unknown instrument, job or rig"),
        (409, "instrument not ready / obj_id taken / job cancelled"),
        (410, "the frame set expired"),
        (413, "over a configured limit (views, pixels, bytes)"),
        (415, "not multipart/form-data"),
        (422, "invalid input; `detail.field` names it"),
        (429, "queue full; retry after Retry-After seconds"),
        (502, "a stage failed"),
        (503, "Redis, a stage or the workers unavailable; retry after Retry-After seconds"),
        (504, "deadline passed"),
    )
}


#: The public request/response models (api_schemas/ writes a JSON Schema of each).
PUBLIC_MODELS: tuple[type[BaseModel], ...] = (
    InstrumentMetadata,
    InstrumentAccepted,
    InstrumentInfo,
    EstimateRequest,
    EstimateResult,
    JobAccepted,
    JobStatus,
    RigCreate,
    RigCreated,
    RigInfo,
)
