"""A light typed client of the toolsight gateway (`/v1` API): httpx and numpy only, so it
imports none of the core's heavy dependencies (OpenCV, moderngl, trimesh) nor the services'.

    from toolsight.client import Client

    with Client("http://127.0.0.1:8000", api_key=key) as client:
        scalpel = client.register("scalpel.ply", name="scalpel", units="mm")
        client.wait_ready([scalpel])
        result = client.estimate(images={0: rgb0, 1: rgb1}, depths={0: d0, 1: d1},
                                 rig="rig.json")          # or cameras={0: Camera(K, T), ...}
        T_world_from_obj = result.pose("scalpel")         # (4, 4) mm, or None when not ok

`AsyncClient` is the asyncio twin. Install with `pip install toolsight[client]`.
"""

from toolsight.client.aio import AsyncClient
from toolsight.client.encoding import Camera, png_bytes, rig_cameras
from toolsight.client.errors import ApiError, InstrumentFailedError
from toolsight.client.results import (
    Answer,
    EstimateResult,
    Instance,
    InstanceView,
    Instrument,
    Job,
    pose_T,
)
from toolsight.client.retry import RetryPolicy
from toolsight.client.sync import Client, RawAnswer

__all__ = [
    "Answer",
    "ApiError",
    "AsyncClient",
    "Camera",
    "Client",
    "EstimateResult",
    "Instance",
    "InstanceView",
    "Instrument",
    "InstrumentFailedError",
    "Job",
    "RawAnswer",
    "RetryPolicy",
    "pose_T",
    "png_bytes",
    "rig_cameras",
]
