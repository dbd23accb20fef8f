"""A small synchronous client of the gateway's `/v1` API (httpx), used by the services demo and the
benchmark; the request encoding is the one `services.gateway.schemas` documents.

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

import io
import json
import os
import time
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.bop_types import MultiViewSample
from toolsight.instruments.model_info import ModelInfo


class GatewayError(RuntimeError):
    """The gateway answered with an error status; `status` and `detail` are its answer."""

    def __init__(self, what: str, status: int, detail: Any) -> None:
        super().__init__(f"{what}: HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


@dataclass
class EstimateCall:
    """One `/v1/estimate` round trip: the parsed result and its payload sizes (bytes)."""

    result: dict[str, Any]
    request_bytes: int
    response_bytes: int
    seconds: float


def _check(resp: httpx.Response, what: str) -> Any:
    if resp.status_code >= 400:
        try:
            detail = resp.json().get("detail", resp.text)
        except ValueError:
            detail = resp.text
        raise GatewayError(what, resp.status_code, detail)
    return resp.json() if resp.content else None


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


class GatewayClient:
    """Calls of the public API; every error status raises `GatewayError` with the answer."""

    def __init__(
        self,
        base_url: str,
        timeout_s: float = 300.0,
        api_key: str | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        """`api_key` (default `$TOOLSIGHT_API_KEY`): sent as `Authorization: Bearer <key>` when
        the gateway has API keys configured (`TOOLSIGHT_API_KEYS`)."""
        self.base_url = base_url.rstrip("/")
        key = api_key if api_key is not None else os.environ.get("TOOLSIGHT_API_KEY", "")
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self.http = httpx.Client(
            base_url=self.base_url, timeout=timeout_s, headers=headers, transport=transport
        )

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> GatewayClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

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
        """POST /v1/instruments -> `InstrumentAccepted`. A mesh that has sibling files sharing
        its stem (BOP: `obj_000001.ply` + its texture `obj_000001.png`) is sent as a zip of them
        all, so the texture travels with it."""
        siblings = sorted(p for p in mesh.parent.glob(f"{mesh.stem}.*") if p.is_file())
        if len(siblings) > 1:
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w") as z:
                for f in siblings:
                    z.write(f, f.name)
            name, data = f"{mesh.stem}.zip", buf.getvalue()
            metadata = {**metadata, "mesh_file": mesh.name}
        else:
            name, data = mesh.name, mesh.read_bytes()
        files = {"mesh": (name, data, "application/octet-stream")}
        resp = self.http.post(
            "/v1/instruments", files=files, data={"metadata": json.dumps(dict(metadata))}
        )
        out: dict[str, Any] = _check(resp, f"POST /v1/instruments ({mesh.name})")
        return out

    def instruments(self) -> list[dict[str, Any]]:
        out = _check(self.http.get("/v1/instruments"), "GET /v1/instruments")
        return list(out["instruments"] if isinstance(out, dict) else out)

    def instrument(self, instrument_id: str) -> dict[str, Any]:
        out: dict[str, Any] = _check(
            self.http.get(f"/v1/instruments/{instrument_id}"), f"GET instrument {instrument_id}"
        )
        return out

    def delete_instrument(self, instrument_id: str) -> None:
        _check(
            self.http.delete(f"/v1/instruments/{instrument_id}"),
            f"DELETE instrument {instrument_id}",
        )

    def wait_instruments_ready(
        self, ids: Iterable[str], timeout_s: float = 600.0, poll_s: float = 0.5
    ) -> list[dict[str, Any]]:
        """Poll until every instrument is `ready`; `GatewayError` when one fails, TimeoutError
        naming the ones still pending after timeout_s."""
        pending = list(ids)
        done: dict[str, dict[str, Any]] = {}
        deadline = time.monotonic() + timeout_s
        while pending:
            still = []
            for iid in pending:
                info = self.instrument(iid)
                if info["status"] == "ready":
                    done[iid] = info
                elif info["status"] == "failed":
                    raise GatewayError(f"instrument {iid} ({info.get('name')})", 500, info)
                else:
                    still.append(iid)
            pending = still
            if pending:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"instruments not ready after {timeout_s:g} s: {pending}")
                time.sleep(poll_s)
        return list(done.values())

    # -- estimate ---------------------------------------------------------------------------
    def estimate(
        self, request: Mapping[str, Any], files: Sequence[tuple[str, tuple[str, bytes, str]]]
    ) -> EstimateCall:
        """POST /v1/estimate (synchronous) with an `EstimateRequest` and its image parts."""
        body = [("request", (None, json.dumps(dict(request)).encode(), "application/json"))]
        req = self.http.build_request("POST", "/v1/estimate", files=[*body, *files])
        t0 = time.perf_counter()
        resp = self.http.send(req)
        seconds = time.perf_counter() - t0
        result: dict[str, Any] = _check(resp, "POST /v1/estimate")
        size = int(req.headers.get("content-length", 0)) or len(req.read())
        return EstimateCall(result, size, len(resp.content), seconds)

    def submit_estimate(
        self,
        request: Mapping[str, Any],
        files: Sequence[tuple[str, tuple[str, bytes, str]]],
        idempotency_key: str | None = None,
    ) -> dict[str, Any]:
        """POST /v1/jobs/estimate (asynchronous) -> `JobAccepted` {job_id, status, status_url}."""
        body = [("request", (None, json.dumps(dict(request)).encode(), "application/json"))]
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else None
        resp = self.http.post("/v1/jobs/estimate", files=[*body, *files], headers=headers)
        out: dict[str, Any] = _check(resp, "POST /v1/jobs/estimate")
        return out

    def job(self, job_id: str) -> dict[str, Any]:
        """GET /v1/jobs/{job_id} -> `JobStatus` (with `result` once `done`)."""
        out: dict[str, Any] = _check(self.http.get(f"/v1/jobs/{job_id}"), f"GET job {job_id}")
        return out

    def wait_job(
        self, job_id: str, timeout_s: float = 300.0, poll_s: float = 0.5
    ) -> dict[str, Any]:
        """Poll GET /v1/jobs/{job_id} until `done` -> its `EstimateResult`; `GatewayError` when
        the job ends `failed`/`cancelled`/`expired`, TimeoutError after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            status = self.job(job_id)
            if status["status"] == "done":
                result: dict[str, Any] = status["result"]
                return result
            if status["status"] in ("failed", "cancelled", "expired"):
                code = int(status.get("error_code") or 500)
                raise GatewayError(f"job {job_id} {status['status']}", code, status.get("error"))
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {status['status']} after {timeout_s:g} s")
            time.sleep(poll_s)

    def overlay_png(self, job_id: str, cam_id: int, coarse: bool = False) -> bytes:
        """GET /v1/jobs/{job_id}/views/{cam_id}/overlay.png -> PNG bytes of that camera's overlay
        of a done job (`coarse`: also the coarse pose outline)."""
        params = {"coarse": "true"} if coarse else None
        resp = self.http.get(f"/v1/jobs/{job_id}/views/{cam_id}/overlay.png", params=params)
        if resp.status_code >= 400:
            _check(resp, f"GET overlay of job {job_id} camera {cam_id}")
        return resp.content

    def estimate_sample(
        self,
        dataset: BopMultiViewDataset,
        sample: MultiViewSample,
        *,
        use_depth: bool = True,
        options: Mapping[str, Any] | None = None,
        job_id: str | None = None,
        track_id: str | None = None,
    ) -> EstimateCall:
        """POST /v1/estimate of one sample (`track_id`: tracking mode, see `estimate_parts`)."""
        request, files = estimate_parts(
            dataset, sample, use_depth=use_depth, options=options, job_id=job_id, track_id=track_id
        )
        return self.estimate(request, files)


def pose_matrix(pose: Mapping[str, Any] | None) -> np.ndarray:
    """(4, 4) float64 of a response `Pose` (NaN-filled when the answer has no pose)."""
    if pose is None:
        return np.full((4, 4), np.nan)
    return np.asarray(pose["matrix"], dtype=np.float64)
