"""toolsight.client against a live stack (private redis-server, every service as uvicorn, both
workers, API keys on): register a textured BOP model, wait until ready, estimate from numpy
arrays and cameras, and get what the dataset helper gets from the stored files; the async twin
submits and waits for a job; every quaternion of the answers is canonical (w >= 0)."""

from __future__ import annotations

import asyncio
import secrets
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.client import GatewayClient
from toolsight.client import AsyncClient, Camera, Client, EstimateResult
from toolsight.data.bop import BopMultiViewDataset
from toolsight.data.synth import SynthConfig, generate_dataset

if TYPE_CHECKING:
    from tests.services.conftest import RunStack


@dataclass
class Stack:
    gateway: str
    key: str
    dataset: BopMultiViewDataset


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, run_stack: RunStack) -> Iterator[Stack]:
    key = secrets.token_hex(16)
    env = {
        "TOOLSIGHT_API_KEYS": f"admin+estimate:{key}",
        "TOOLSIGHT_INTERNAL_TOKEN": secrets.token_hex(16),  # stages behind the worker only
        "TOOLSIGHT_LOG_LEVEL": "WARNING",
    }
    root = tmp_path_factory.mktemp("lc") / "ds"
    # 320x240: the verification judges no smaller image (toolsight.pose.verify)
    cfg = SynthConfig(recordings=1, frames=1, width=320, height=240, seed=3, instruments=("awl",))
    generate_dataset(root, cfg)
    with run_stack("lc", env) as live:
        live.wait_ready(timeout_s=300)  # the stages load their backends first
        yield Stack(live.gateway, key, BopMultiViewDataset(root, "test"))


def _frame(ds: BopMultiViewDataset) -> dict[str, Any]:
    """The sample as numpy arrays: RGB, raw 16-bit depth with its scale, the cameras."""
    (sample,) = ds.multiview_samples()
    images, depths, cameras = {}, {}, {}
    for cam_id in sample.cam_ids:
        scene_id, im_id = sample.images[cam_id]
        images[cam_id] = ds.load_rgb(scene_id, im_id)
        path = ds.depth_path(scene_id, im_id)
        assert path is not None
        depths[cam_id] = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        cam = ds.camera(scene_id, im_id)
        cameras[cam_id] = Camera(
            cam.K,
            cam.T_cam_from_world,
            dist=np.asarray(cam.dist) if np.asarray(cam.dist).size else None,
            depth_scale=ds.image_info(scene_id, im_id).depth_scale,
        )
    return {"images": images, "depths": depths, "cameras": cameras}


def _poses(result: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    for inst in result["instances"]:
        out.append(inst["T_world_from_obj"])
        out += [v["T_cam_from_obj"] for v in inst["views"]]
    return [p for p in out if p is not None]


@pytest.mark.slow
def test_estimate_round_trips_and_matches_the_dataset_helper(stack: Stack) -> None:
    ds = stack.dataset
    (obj_id,) = ds.models_info()
    with Client(stack.gateway, api_key=stack.key, timeout_s=300) as client:
        awl = client.register(ds.model_path(obj_id), "awl", "mm", obj_id=obj_id, center=False)
        assert awl.status in ("pending", "rendering", "ready")
        (ready,) = client.wait_ready([awl], timeout_s=300)
        assert ready.status == "ready" and ready.models_info is not None
        assert [i.id for i in client.instruments()] == [awl.id]
        result = client.estimate(**_frame(ds), instrument_ids=[awl.id])
    assert isinstance(result, EstimateResult)
    (answer,) = result.answers
    assert answer.instrument_id == awl.id and answer.status in ("ok", "rejected", "absent")
    assert result.instances, "the awl in view is a candidate"
    for inst in result.instances:  # a candidate stopped before refinement has no pose
        if inst.T_world_from_obj is not None:
            assert inst.T_world_from_obj.shape == (4, 4)
            np.testing.assert_allclose(inst.T_world_from_obj[3], [0, 0, 0, 1])
    # the stored files through the dataset helper: the same frame set, so the same answer
    (sample,) = ds.multiview_samples()
    with GatewayClient(stack.gateway, api_key=stack.key) as helper:
        reference = helper.estimate_sample(ds, sample, options={"instrument_ids": [awl.id]})
    ref = reference.result
    assert [a["status"] for a in ref["answers"]] == [a.status for a in result.answers]
    assert len(ref["instances"]) == len(result.instances)
    for inst, want in zip(result.instances, ref["instances"], strict=True):
        assert (inst.status, inst.message) == (want["status"], want["message"])
        if want["T_world_from_obj"] is None:
            assert inst.T_world_from_obj is None
            continue
        assert inst.T_world_from_obj is not None
        np.testing.assert_allclose(
            inst.T_world_from_obj, np.asarray(want["T_world_from_obj"]["matrix"]), atol=1e-6
        )
    poses = _poses(result.raw) + _poses(ref)
    assert poses, "no pose to check"
    for pose in poses:
        q = np.asarray(pose["quaternion_xyzw"])
        assert q[3] >= 0, q
        R = np.asarray(pose["matrix"])[:3, :3]
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-9)


def test_async_twin_submits_and_waits(stack: Stack) -> None:
    ds = stack.dataset

    async def main() -> tuple[EstimateResult, str]:
        async with AsyncClient(stack.gateway, api_key=stack.key, timeout_s=300) as c:
            instruments = await c.instruments()
            ready = await c.wait_ready([i.id for i in instruments], timeout_s=300)
            job = await c.submit(**_frame(ds), instrument_ids=[ready[0].id])
            return await c.wait_job(job.job_id, timeout_s=300), job.job_id

    result, job_id = asyncio.run(main())
    assert result.job_id == job_id and len(result.answers) == 1
    assert all(q[3] >= 0 for i in result.instances if (q := i.quaternion_xyzw) is not None)


def test_a_wrong_key_is_an_api_error_naming_authorization(stack: Stack, tmp_path: Path) -> None:
    from toolsight.client import ApiError

    with Client(stack.gateway, api_key="not-a-key-0123456789") as client:
        with pytest.raises(ApiError) as e:
            client.instruments()
    assert e.value.status == 401 and e.value.field == "authorization"
