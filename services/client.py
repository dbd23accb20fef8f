"""The BOP-dataset helper over the light client `toolsight.client` (httpx), used by the services
demo, the benchmarks and the tests: it sends a dataset's stored image files as they are and
returns the API's JSON; `toolsight.client.Client` does the HTTP (bounded retries honouring
`Retry-After`, an idempotency key per estimate call). For numpy images and cameras use
`toolsight.client.Client` directly.

    client = GatewayClient("http://127.0.0.1:8000")
    ids = client.register_dataset_instruments(dataset)        # BOP models/ -> POST /v1/instruments
    client.wait_instruments_ready(ids)
    result = client.estimate_sample(dataset, sample)          # one frame set -> POST /v1/estimate
    result = client.estimate_sample(dataset, sample, track_id="cam-rig-1")  # tracking mode
    job = client.submit_estimate(*estimate_parts(dataset, sample))  # POST /v1/jobs/estimate
    result = client.wait_job(job["job_id"])                     # GET /v1/jobs/{id} until done
    png = client.overlay_png(job["job_id"], cam_id=0)           # the gateway's overlay of cam 0
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

import httpx
import numpy as np

from toolsight.client import ApiError, Client, InstrumentFailedError
from toolsight.client.calls import Call, check, estimate_call, register_call
from toolsight.client.sync import new_idempotency_key
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.bop_types import MultiViewSample
from toolsight.instruments.model_info import ModelInfo

if TYPE_CHECKING:
    from typing_extensions import Unpack

#: The gateway answered with an error status (`status`, `detail`): the light client's error.
GatewayError = ApiError

_METADATA_KEYS = {
    "name",
    "units",
    "obj_id",
    "center",
    "symmetries_discrete",
    "symmetries_continuous",
    "mesh_file",
    "check_extents",
}


@dataclass
class EstimateCall:
    """One `/v1/estimate` round trip: the parsed result and its payload sizes (bytes)."""

    result: dict[str, Any]
    request_bytes: int
    response_bytes: int
    seconds: float


def instrument_metadata(obj_id: int, name: str, info: ModelInfo) -> dict[str, Any]:
    """`InstrumentMetadata` of a BOP dataset model: mm, frame kept as stored (no re-centring,
    so poses stay comparable with the dataset's and the in-process pipeline's)."""
    return {
        "name": name,
        "units": "mm",
        "obj_id": int(obj_id),
        "center": False,
        "symmetries_discrete": [
            [float(v) for v in np.asarray(T, dtype=np.float64).reshape(-1)]
            for T in info.symmetries_discrete
        ],
        "symmetries_continuous": [
            {"axis": [float(v) for v in s.axis], "offset": [float(v) for v in s.offset]}
            for s in info.symmetries_continuous
        ],
    }


class SampleRequestOptions(TypedDict, total=False):
    """The keyword options of `estimate_parts` (and `GatewayClient.estimate_sample`)."""

    use_depth: bool
    options: Mapping[str, Any] | None
    job_id: str | None
    track_id: str | None


def estimate_parts(
    dataset: BopMultiViewDataset,
    sample: MultiViewSample,
    *,
    use_depth: bool = True,
    options: Mapping[str, Any] | None = None,
    job_id: str | None = None,
    track_id: str | None = None,
) -> tuple[dict[str, Any], list[tuple[str, tuple[str, bytes, str]]]]:
    """(EstimateRequest JSON, multipart file parts) for one multi-view sample of a BOP dataset;
    `track_id`: tracking mode (consecutive samples of a recording with the same id).

    The image files are sent as stored (PNG/JPEG bytes, depth as the 16-bit PNG with the
    dataset's `depth_scale`), so the gateway decodes exactly the arrays the in-process reader does.
    """
    views: list[dict[str, Any]] = []
    files: list[tuple[str, tuple[str, bytes, str]]] = []
    for cam_id in sample.cam_ids:
        scene_id, im_id = sample.images[cam_id]
        info = dataset.image_info(scene_id, im_id)
        cam = info.camera
        rgb_path = dataset.rgb_path(scene_id, im_id)
        if rgb_path is None:
            raise FileNotFoundError(f"scene {scene_id} image {im_id}: no RGB file")
        view: dict[str, Any] = {
            "cam_id": int(cam_id),
            "K": np.asarray(cam.K, dtype=np.float64).tolist(),
            "T_cam_from_world": np.asarray(cam.T_cam_from_world, dtype=np.float64).tolist(),
            "depth_scale": float(info.depth_scale),
            "timestamp_us": int(info.time_us or 0),
        }
        if np.asarray(cam.dist).size:
            view["dist"] = [float(v) for v in np.asarray(cam.dist).reshape(-1)]
        mime = "image/png" if rgb_path.suffix.lower() == ".png" else "image/jpeg"
        files.append((f"rgb_{cam_id}", (rgb_path.name, rgb_path.read_bytes(), mime)))
        depth_path = dataset.depth_path(scene_id, im_id) if use_depth else None
        if depth_path is not None:
            depth_part = (depth_path.name, depth_path.read_bytes(), "image/png")
            files.append((f"depth_{cam_id}", depth_part))
        views.append(view)
    request: dict[str, Any] = {"views": views, "options": dict(options or {})}
    request["options"].setdefault("use_depth", use_depth)
    if job_id is not None:
        request["job_id"] = job_id
    if track_id is not None:
        request["track_id"] = track_id
    return request, files


class GatewayClient(AbstractContextManager["GatewayClient"]):
    """Calls of the public API with BOP-dataset inputs and JSON answers; every error status
    raises `GatewayError` (`toolsight.client.ApiError`) with the answer. A context manager
    (`with GatewayClient(...) as client:`) that closes it on exit."""

    def __init__(
        self,
        base_url: str,
        timeout_s: float = 300.0,
        api_key: str | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        """`api_key` (default `$TOOLSIGHT_API_KEY`): sent as `Authorization: Bearer <key>` when
        the gateway has API keys configured (`TOOLSIGHT_API_KEYS`)."""
        key = api_key if api_key is not None else os.environ.get("TOOLSIGHT_API_KEY", "")
        self.api = Client(base_url, api_key=key or None, timeout_s=timeout_s, transport=transport)
        self.base_url = self.api.url
        self.http = self.api.http

    def close(self) -> None:
        self.api.close()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _json(self, call: Call) -> Any:
        return check(self.api.send(call), call.what)

    # -- instruments ------------------------------------------------------------------------
    def register_dataset_instruments(
        self, dataset: BopMultiViewDataset, names: Mapping[int, str] | None = None
    ) -> dict[int, str]:
        """Register every model of a BOP dataset; returns obj_id -> instrument id."""
        ids: dict[int, str] = {}
        for obj_id, info in sorted(dataset.models_info().items()):
            name = (names or {}).get(obj_id, f"obj_{obj_id:06d}")
            meta = instrument_metadata(obj_id, name, info)
            ids[obj_id] = self.register_instrument(dataset.model_path(obj_id), meta)["id"]
        return ids

    def register_instrument(self, mesh: Path, metadata: Mapping[str, Any]) -> dict[str, Any]:
        """POST /v1/instruments -> `InstrumentAccepted`; `metadata` as `InstrumentMetadata`.
        A mesh with sibling files sharing its stem (BOP: `obj_000001.ply` + its texture
        `obj_000001.png`) is sent as a zip of them all, so the texture travels with it."""
        unknown = sorted(set(metadata) - _METADATA_KEYS)
        if unknown:
            raise ValueError(f"metadata: unknown fields {unknown}; known: {sorted(_METADATA_KEYS)}")
        call = register_call(
            mesh,
            str(metadata["name"]),
            str(metadata["units"]),
            obj_id=metadata.get("obj_id"),
            center=bool(metadata.get("center", True)),
            symmetries_discrete=[
                np.reshape(S, (4, 4)) for S in metadata.get("symmetries_discrete", [])
            ],
            symmetries_continuous=list(metadata.get("symmetries_continuous", [])),
            mesh_file=metadata.get("mesh_file"),
            check_extents=bool(metadata.get("check_extents", True)),
        )
        out: dict[str, Any] = self._json(call)
        return out

    def instruments(self) -> list[dict[str, Any]]:
        """Every registered instrument (all pages), as JSON."""
        return [i.raw for i in self.api.instruments()]

    def instrument(self, instrument_id: str) -> dict[str, Any]:
        return self.api.instrument(instrument_id).raw

    def delete_instrument(self, instrument_id: str) -> None:
        self.api.delete_instrument(instrument_id)

    def wait_instruments_ready(
        self, ids: Iterable[str], timeout_s: float = 600.0, poll_s: float = 0.5
    ) -> list[dict[str, Any]]:
        """Poll until every instrument is `ready`; `GatewayError` when one fails, TimeoutError
        naming the ones still pending after timeout_s."""
        try:
            ready = self.api.wait_ready(list(ids), timeout_s=timeout_s, poll_s=poll_s)
        except InstrumentFailedError as e:
            info = self.instrument(e.instrument_id)
            raise GatewayError(
                f"instrument {e.instrument_id} ({info.get('name')})", 500, info
            ) from e
        return [i.raw for i in ready]

    # -- estimate ---------------------------------------------------------------------------
    def estimate(
        self, request: Mapping[str, Any], files: Sequence[tuple[str, tuple[str, bytes, str]]]
    ) -> EstimateCall:
        """POST /v1/estimate (synchronous) with an `EstimateRequest` and its image parts."""
        raw = self.api.send_estimate(request, list(files))
        return EstimateCall(raw.json, raw.request_bytes, raw.response_bytes, raw.seconds)

    def submit_estimate(
        self,
        request: Mapping[str, Any],
        files: Sequence[tuple[str, tuple[str, bytes, str]]],
        idempotency_key: str | None = None,
    ) -> dict[str, Any]:
        """POST /v1/jobs/estimate (asynchronous) -> `JobAccepted` {job_id, status, status_url}."""
        key = idempotency_key or new_idempotency_key()
        out: dict[str, Any] = self._json(estimate_call(request, list(files), key, sync=False))
        return out

    def job(self, job_id: str) -> dict[str, Any]:
        """GET /v1/jobs/{job_id} -> `JobStatus` (with `result` once `done`)."""
        return self.api.job(job_id)

    def wait_job(
        self, job_id: str, timeout_s: float = 300.0, poll_s: float = 0.5
    ) -> dict[str, Any]:
        """Poll GET /v1/jobs/{job_id} until `done` -> its `EstimateResult`; `GatewayError` when
        the job ends `failed`/`cancelled`/`expired`, TimeoutError after timeout_s."""
        return self.api.wait_job(job_id, timeout_s=timeout_s, poll_s=poll_s).raw

    def overlay_png(self, job_id: str, cam_id: int, coarse: bool = False) -> bytes:
        """GET /v1/jobs/{job_id}/views/{cam_id}/overlay.png -> PNG bytes of that camera's overlay
        of a done job (`coarse`: also the coarse pose outline)."""
        return self.api.overlay_png(job_id, cam_id, coarse=coarse)

    def estimate_sample(
        self,
        dataset: BopMultiViewDataset,
        sample: MultiViewSample,
        **request_options: Unpack[SampleRequestOptions],
    ) -> EstimateCall:
        """POST /v1/estimate of one sample (`request_options`: those of `estimate_parts`;
        `track_id`: tracking mode)."""
        return self.estimate(*estimate_parts(dataset, sample, **request_options))


def pose_matrix(pose: Mapping[str, Any] | None) -> np.ndarray:
    """(4, 4) float64 of a response `Pose` (NaN-filled when the answer has no pose)."""
    if pose is None:
        return np.full((4, 4), np.nan)
    return np.asarray(pose["matrix"], dtype=np.float64)
