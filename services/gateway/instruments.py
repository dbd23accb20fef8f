"""The instrument resource of the gateway: `POST /v1/instruments` (multipart: `mesh` file +
`metadata` JSON) -> 202, the templates worker renders and caches the templates via the
registration stream; `GET /v1/instruments`, `GET /v1/instruments/{id}`,
`DELETE /v1/instruments/{id}`."""

from __future__ import annotations

from typing import Annotated

from fastapi import (
    Depends,
    FastAPI,
    File,
    Form,
    Request,
    Response,
    UploadFile,
)

from services.common.model_store import ModelStoreError, UnknownInstrumentError
from services.common.redact import redact_paths
from services.gateway.pagination import InstrumentCursor, PageLimit, instruments_page, with_link
from services.gateway.schemas import InstrumentAccepted, InstrumentInfo, InstrumentMetadata
from services.gateway.state import GatewayState, gateway_state
from services.gateway.uploads import mesh_validator
from services.gateway.validation import (
    InputError,
    check_printable,
    check_symmetries,
    field_error,
    parse_model_part,
    refuse_duplicate_parts,
)


async def _single_registration_parts(request: Request) -> None:
    await refuse_duplicate_parts(request, ("mesh", "metadata"))


def _metadata(metadata: str, mesh: UploadFile) -> InstrumentMetadata:
    """The registration's validated `metadata` part (and a printable mesh file name)."""
    meta_in = parse_model_part(InstrumentMetadata, metadata, "metadata")
    try:
        check_symmetries(meta_in.symmetries_discrete, meta_in.symmetries_continuous, "metadata")
        check_printable(mesh.filename or "", "mesh")
    except InputError as e:
        raise e.http() from None
    return meta_in


def _register(
    gw: GatewayState, meta_in: InstrumentMetadata, mesh: UploadFile
) -> InstrumentAccepted:
    """Store the mesh and its metadata (status pending) and queue its registration job."""
    data = mesh.file.read(gw.settings.max_mesh_bytes + 1)
    try:
        meta = gw.store.create(
            filename=mesh.filename or "",
            data=data,
            name=meta_in.name,
            units=meta_in.units,
            obj_id=meta_in.obj_id,
            center=meta_in.center,
            symmetries_discrete=meta_in.symmetries_discrete,
            symmetries_continuous=[s.model_dump() for s in meta_in.symmetries_continuous],
            mesh_file=meta_in.mesh_file,
            max_bytes=gw.settings.max_mesh_bytes,
            max_zip_ratio=gw.settings.max_zip_ratio,
            validate=mesh_validator(
                meta_in.units, gw.settings.max_mesh_faces, meta_in.check_extents
            ),
        )
    except ModelStoreError as e:
        status = 409 if e.field == "obj_id" else e.status
        message = redact_paths(str(e).split(": ", 1)[-1], gw.settings)
        raise field_error(status, e.field, message) from None
    job_id = f"register-{meta['id']}"
    gw.registrations.submit(job_id, "register", {"instrument_id": meta["id"]})
    return InstrumentAccepted(
        id=meta["id"],
        obj_id=meta["obj_id"],
        status=meta["status"],
        job_id=job_id,
        status_url=f"/v1/instruments/{meta['id']}",
    )


def add_routes(app: FastAPI) -> None:
    """The instrument routes, on the app itself (as its first routes)."""
    _add_registration(app)
    _add_lookups(app)


def _add_registration(app: FastAPI) -> None:
    @app.post(
        "/v1/instruments",
        status_code=202,
        response_model=InstrumentAccepted,
        tags=["instruments"],
        summary="register a mesh (OBJ/PLY/STL/GLB/GLTF or zip) + metadata JSON",
    )
    def register(
        request: Request,
        response: Response,
        _parts: Annotated[None, Depends(_single_registration_parts)],
        mesh: Annotated[
            UploadFile, File(description="the mesh file or a zip with mesh + textures")
        ],
        metadata: Annotated[str, Form(description="InstrumentMetadata as JSON")],
    ) -> InstrumentAccepted:
        gw = gateway_state(request)
        accepted = _register(gw, _metadata(metadata, mesh), mesh)
        response.headers["Location"] = accepted.status_url
        return accepted


def _add_lookups(app: FastAPI) -> None:
    @app.get(
        "/v1/instruments",
        response_model=list[InstrumentInfo],
        tags=["instruments"],
        summary="registered instruments by obj_id, a page at a time (Link: rel=next)",
    )
    def list_instruments(
        request: Request,
        response: Response,
        limit: PageLimit = 100,
        cursor: InstrumentCursor = None,
    ) -> list[InstrumentInfo]:
        gw = gateway_state(request)
        page = instruments_page(gw.store.list_all(), limit, cursor, request.url.path)
        return [InstrumentInfo.model_validate(m) for m in with_link(response, page)]

    @app.get("/v1/instruments/{instrument_id}", response_model=InstrumentInfo, tags=["instruments"])
    def get_instrument(instrument_id: str, request: Request) -> InstrumentInfo:
        gw = gateway_state(request)
        try:
            return InstrumentInfo.model_validate(gw.store.get(instrument_id))
        except UnknownInstrumentError as e:
            raise field_error(404, "instrument_id", str(e)) from None

    @app.delete("/v1/instruments/{instrument_id}", status_code=204, tags=["instruments"])
    def delete_instrument(instrument_id: str, request: Request) -> Response:
        gw = gateway_state(request)
        try:
            gw.store.delete(instrument_id)
        except UnknownInstrumentError as e:
            raise field_error(404, "instrument_id", str(e)) from None
        gw.registrations.forget(f"register-{instrument_id}")  # its record goes with it
        return Response(status_code=204)
