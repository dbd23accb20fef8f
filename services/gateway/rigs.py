"""The rig resource of the gateway: `POST /v1/rigs`, `GET /v1/rigs`, `GET /v1/rigs/{rig_id}`,
`DELETE /v1/rigs/{rig_id}`, `POST /v1/rigs/{rig_id}/reset`; the views of an estimate with a
`rig_id` (cameras from the rig, with its current corrections); and the calibration check's
flagged cameras as a Prometheus metric (read from the model store at scrape time, so every
gateway replica reports the same)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
from fastapi import APIRouter, Request, Response
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from pydantic import ValidationError

from services.common.app import context
from services.common.rig_calibration import calibration_info, corrected_cameras
from services.common.rig_store import RIG_ID, RigStore, UnknownRigError
from services.gateway.frames import RequestError, _extrinsics, _intrinsics
from services.gateway.pagination import PageLimit, RigCursor, rigs_page, with_link
from services.gateway.rig_schemas import (
    RigCalibrationInfo,
    RigCamera,
    RigCreate,
    RigCreated,
    RigInfo,
)
from services.gateway.schemas import EstimateRequest, ViewInput
from services.gateway.validation import field_error

#: the camera fields of a view that a rig supplies
CAMERA_FIELDS = ("K", "dist", "width", "height", "T_cam_from_world", "cam_R_w2c", "cam_t_w2c")


def _store(request: Request) -> RigStore:
    return RigStore(context(request).settings.model_store)


def _checked_cameras(cameras: list[RigCamera], where: str) -> list[dict[str, Any]]:
    """Validated cameras as stored: K 3x3, dist, size, T 4x4 (a rotation, last row 0 0 0 1)."""
    if not cameras:
        raise field_error(422, where, "a rig needs at least one camera")
    ids = [c.cam_id for c in cameras]
    if len(set(ids)) != len(ids):
        raise field_error(422, where, f"cam_id values must be unique, got {ids}")
    out = []
    for i, c in enumerate(cameras):
        at = f"{where}[{i}]"
        v = ViewInput(cam_id=c.cam_id, K=c.K, dist=c.dist, T_cam_from_world=c.T_cam_from_world)
        try:
            K = _intrinsics(v, at)
            T = _extrinsics(v, at)
        except RequestError as e:
            raise field_error(422, e.field, str(e).split(": ", 1)[-1]) from None
        dist = np.asarray(c.dist or [], np.float64)
        if dist.size not in (0, 4, 5, 8, 12, 14):
            raise field_error(
                422, f"{at}.dist", f"needs 0, 4, 5, 8, 12 or 14 numbers, got {dist.size}"
            )
        out.append(
            {
                "cam_id": c.cam_id,
                "width": c.width,
                "height": c.height,
                "K": K.tolist(),
                "dist": dist.tolist(),
                "T_cam_from_world": T.tolist(),
            }
        )
    return out


def _cameras_of(body: RigCreate) -> list[dict[str, Any]]:
    if (body.cameras is None) == (body.rig_file is None):
        raise field_error(
            422, "cameras", "give cameras or rig_file (a rig.json), exactly one of them"
        )
    if body.cameras is not None:
        return _checked_cameras(body.cameras, "cameras")
    from toolsight.rig.rig_file import RigError, camera_to_dict, rig_from_dict

    try:
        rig = rig_from_dict(body.rig_file, "rig_file")
    except (RigError, ValueError, TypeError, KeyError) as e:
        raise field_error(422, "rig_file", str(e)[:300]) from None
    try:
        cams = [
            RigCamera.model_validate({k: v for k, v in camera_to_dict(c, cam).items()})
            for c, cam in rig.cameras.items()
        ]
    except ValidationError as e:
        err = e.errors(include_url=False)[0]
        loc = ".".join(str(x) for x in err["loc"])
        raise field_error(422, f"rig_file.cameras.{loc}", str(err["msg"])) from None
    return _checked_cameras(cams, "rig_file.cameras")


def _info(rec: dict[str, Any]) -> RigInfo:
    return RigInfo(
        id=rec["id"],
        name=rec["name"],
        cameras=rec["cameras"],
        calibration=RigCalibrationInfo.model_validate(calibration_info(rec)),
        created_at=rec["created_at"],
        updated_at=rec["updated_at"],
    )


def _get(store: RigStore, rig_id: str, field: str = "rig_id") -> dict[str, Any]:
    try:
        return store.get(rig_id)
    except UnknownRigError as e:
        raise field_error(404, field, str(e)[:200]) from None


def rig_request(store: RigStore, req: EstimateRequest) -> EstimateRequest:
    """`req` with its views' cameras taken from rig `req.rig_id` (corrected by its current
    corrections); unchanged without a rig_id.

    Raises:
        HTTPException: 422 naming the field: a view with camera fields too (`views[i].K`, ...),
            a cam_id the rig lacks (`views[i].cam_id`); 404 unknown rig (`rig_id`). Image sizes
            different from the rig's are refused by `frameset_from_request` (`views[i].width`).
    """
    if req.rig_id is None:
        return req
    for i, v in enumerate(req.views):
        given = [f for f in CAMERA_FIELDS if getattr(v, f) is not None]
        if given:
            raise field_error(
                422,
                f"views[{i}].{given[0]}",
                "give rig_id or the views' cameras, not both (the rig supplies K, dist, size "
                "and extrinsics)",
            )
    rec = _get(store, req.rig_id)
    cams = corrected_cameras(rec)
    views = []
    for i, v in enumerate(req.views):
        cam = cams.get(v.cam_id)
        if cam is None:
            raise field_error(
                422,
                f"views[{i}].cam_id",
                f"rig {req.rig_id} has no camera {v.cam_id} (it has {sorted(cams)})",
            )
        views.append(
            v.model_copy(
                update={
                    "K": cam.K.tolist(),
                    "dist": cam.dist.tolist() or None,
                    "width": cam.width,
                    "height": cam.height,
                    "T_cam_from_world": cam.T_cam_from_world.tolist(),
                }
            )
        )
    return req.model_copy(update={"views": views})


class FlaggedCameras(Collector):
    """`toolsight_rig_camera_flagged{rig_id, cam_id}`: 1 when the last frame set's calibration
    check flagged the camera, else 0; `toolsight_rig_camera_correction_deg` / `_mm`."""

    def __init__(self, store: RigStore) -> None:
        self.store = store

    def collect(self) -> Iterator[GaugeMetricFamily]:
        flagged = GaugeMetricFamily(
            "toolsight_rig_camera_flagged",
            "1 when the rig's last frame set's calibration check flagged the camera",
            labels=["rig_id", "cam_id"],
        )
        deg = GaugeMetricFamily(
            "toolsight_rig_camera_correction_deg",
            "rotation of the camera's current extrinsic correction, deg",
            labels=["rig_id", "cam_id"],
        )
        mm = GaugeMetricFamily(
            "toolsight_rig_camera_correction_mm",
            "translation of the camera's current extrinsic correction, mm",
            labels=["rig_id", "cam_id"],
        )
        for rec in self.store.list_all():
            try:
                info = calibration_info(rec)
            except (KeyError, TypeError, ValueError):
                continue
            for c in info["cameras"]:
                labels = [str(rec["id"]), str(c["cam_id"])]
                flagged.add_metric(labels, 1.0 if c["flagged"] else 0.0)
                deg.add_metric(labels, float(c["correction_deg"]))
                mm.add_metric(labels, float(c["correction_mm"]))
        yield flagged
        yield deg
        yield mm


def create_router() -> APIRouter:
    router = APIRouter(tags=["rigs"])

    @router.post(
        "/v1/rigs",
        status_code=201,
        response_model=RigCreated,
        summary="register a rig: its calibrated cameras, or a rig.json of `toolsight rig import`",
    )
    def create_rig(body: RigCreate, request: Request, response: Response) -> RigCreated:
        cams = _cameras_of(body)
        rec = _store(request).create(body.name, cams)
        response.headers["Location"] = f"/v1/rigs/{rec['id']}"
        return RigCreated(id=rec["id"], status_url=f"/v1/rigs/{rec['id']}", cameras=len(cams))

    @router.get(
        "/v1/rigs",
        response_model=list[RigInfo],
        summary="registered rigs by id, a page at a time (Link: rel=next)",
    )
    def list_rigs(
        request: Request,
        response: Response,
        limit: PageLimit = 100,
        cursor: RigCursor = None,
    ) -> list[RigInfo]:
        if cursor is not None and not RIG_ID.match(cursor):
            raise field_error(422, "cursor", "not a cursor of this list (use the Link header's)")
        page = rigs_page(_store(request).list_all(), limit, cursor, request.url.path)
        return [_info(r) for r in with_link(response, page)]

    @router.get("/v1/rigs/{rig_id}", response_model=RigInfo)
    def get_rig(rig_id: str, request: Request) -> RigInfo:
        return _info(_get(_store(request), rig_id))

    @router.delete("/v1/rigs/{rig_id}", status_code=204)
    def delete_rig(rig_id: str, request: Request) -> Response:
        try:
            _store(request).delete(rig_id)
        except UnknownRigError as e:
            raise field_error(404, "rig_id", str(e)[:200]) from None
        return Response(status_code=204)

    @router.post(
        "/v1/rigs/{rig_id}/reset",
        response_model=RigInfo,
        summary="forget the rig's corrections and calibration targets (the cameras stay)",
    )
    def reset_rig(rig_id: str, request: Request) -> RigInfo:
        try:
            return _info(_store(request).reset(rig_id))
        except UnknownRigError as e:
            raise field_error(404, "rig_id", str(e)[:200]) from None

    return router
