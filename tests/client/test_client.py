"""toolsight.client without a server: what it imports, the PNG it writes, the request it
sends (checked by the gateway's own request model), retries and idempotency keys, pagination,
typed results and input errors. The round trip against a live stack is in
tests/services/test_light_client.py."""

from __future__ import annotations

import asyncio
import inspect
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from toolsight.client import (
    ApiError,
    AsyncClient,
    Camera,
    Client,
    EstimateResult,
    RetryPolicy,
    png_bytes,
    rig_cameras,
)

HEAVY = ("cv2", "moderngl", "trimesh", "fastapi", "pydantic", "redis", "starlette", "services")


def test_importing_the_client_loads_no_heavy_module() -> None:
    code = (
        "import sys, toolsight.client; "
        f"print([m for m in {HEAVY!r} if m in sys.modules or any("
        "k.startswith(m + '.') for k in sys.modules)])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]", out


@pytest.mark.parametrize(
    "image",
    [
        np.random.default_rng(0).integers(0, 256, (7, 5, 3), dtype=np.uint8),
        np.random.default_rng(1).integers(0, 256, (4, 9), dtype=np.uint8),
        np.random.default_rng(2).integers(0, 65536, (6, 3), dtype=np.uint16),
    ],
    ids=["rgb", "grey", "depth16"],
)
def test_png_bytes_decode_to_the_same_array(image: np.ndarray) -> None:
    decoded = cv2.imdecode(np.frombuffer(png_bytes(image), np.uint8), cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:
        decoded = cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)  # OpenCV decodes BGR
    assert decoded.dtype == image.dtype
    np.testing.assert_array_equal(decoded, image)


def test_png_bytes_refuses_other_arrays() -> None:
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        png_bytes(np.zeros((4, 4, 3), np.float32))


K = np.array([[500.0, 0, 80], [0, 500, 60], [0, 0, 1]])


def _T(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def _result_json(job_id: str = "j1") -> dict[str, Any]:
    R = np.array([[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]])  # 180 deg about z
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [1, 2, 3]
    pose = {
        "R": R.tolist(),
        "t_mm": [1, 2, 3],
        "quaternion_xyzw": [0, 0, 1, 0],
        "matrix": T.tolist(),
    }
    return {
        "v": 1,
        "job_id": job_id,
        "status": "done",
        "instances": [
            {
                "instance_id": 0,
                "instrument_id": "a1",
                "obj_id": 1,
                "name": "awl",
                "detection_score": 0.9,
                "score": 0.8,
                "status": "ok",
                "message": "",
                "T_world_from_obj": pose,
                "confidence": 0.95,
                "views": [
                    {
                        "cam_id": 0,
                        "T_cam_from_obj": pose,
                        "bbox_xywh": [1, 2, 3, 4],
                        "mask_rle": None,
                        "detection_score": 0.7,
                        "contour_residual_px": 1.5,
                    }
                ],
            }
        ],
        "answers": [
            {
                "instrument_id": "a1",
                "obj_id": 1,
                "name": "awl",
                "status": "ok",
                "instance_id": 0,
                "confidence": 0.95,
                "reason": "",
            },
            {
                "instrument_id": "b2",
                "obj_id": 2,
                "name": "scalpel",
                "status": "absent",
                "instance_id": None,
                "confidence": 0.0,
                "reason": "not detected",
            },
        ],
        "timings_s": {"total": 1.0},
    }


def _multipart(request: httpx.Request) -> dict[str, bytes]:
    body = request.read()
    boundary = request.headers["content-type"].split("boundary=")[1].encode()
    parts = {}
    for part in body.split(b"--" + boundary)[1:-1]:
        head, _, data = part.partition(b"\r\n\r\n")
        name = head.split(b'name="')[1].split(b'"')[0].decode()
        parts[name] = data[: -len(b"\r\n")]
    return parts


def test_estimate_sends_a_valid_request_and_types_the_answer() -> None:
    from services.gateway.schemas import EstimateRequest

    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=_result_json())

    rgb = {c: np.full((120, 160, 3), 10 * c, np.uint8) for c in (0, 1)}
    depth = {0: np.full((120, 160), 812.25, np.float32)}
    cams = {
        0: Camera(K, _T(800)),
        1: {"K": K.tolist(), "T_cam_from_world": _T(900).tolist(), "dist": [0.1, 0, 0, 0, 0]},
    }
    client = Client("http://gw", api_key="k" * 16, transport=httpx.MockTransport(handler))
    result = client.estimate(rgb, depths=depth, cameras=cams, instrument_ids=["a1", "b2"])
    (req,) = seen
    assert req.url.path == "/v1/estimate"
    assert req.headers["authorization"] == "Bearer " + "k" * 16
    assert len(req.headers["idempotency-key"]) == 32
    parts = _multipart(req)
    parsed = EstimateRequest.model_validate(json.loads(parts["request"]))
    assert [v.cam_id for v in parsed.views] == [0, 1]
    assert parsed.options.instrument_ids == ["a1", "b2"]
    assert parsed.views[1].dist == [0.1, 0, 0, 0, 0] and parsed.views[0].dist is None
    assert (parsed.views[0].width, parsed.views[0].height) == (160, 120)
    np.testing.assert_array_equal(parsed.views[1].T_cam_from_world, _T(900))
    assert sorted(parts) == ["depth_0", "request", "rgb_0", "rgb_1"]
    d = cv2.imdecode(np.frombuffer(parts["depth_0"], np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(d * parsed.views[0].depth_scale, 812.25, atol=0.05)

    assert isinstance(result, EstimateResult) and result.job_id == "j1"
    assert [a.status for a in result.answers] == ["ok", "absent"]
    T = result.pose("awl")
    assert T is not None and T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_array_equal(T[:3, 3], [1, 2, 3])
    assert result.pose("scalpel") is None
    assert list(result.ok()) == ["a1"]
    view = result.instances[0].views[0]
    assert view.bbox_xywh == (1, 2, 3, 4) and view.T_cam_from_obj is not None
    # a second call gets its own idempotency key
    client.estimate(rgb, cameras=cams)
    assert seen[1].headers["idempotency-key"] != req.headers["idempotency-key"]
    assert json.loads(_multipart(seen[1])["request"])["options"]["use_depth"] is False


def test_retries_honour_retry_after_and_keep_the_idempotency_key() -> None:
    calls: list[httpx.Request] = []
    answers = [
        httpx.Response(429, json={"detail": {"field": "queue"}}, headers={"Retry-After": "2"}),
        httpx.Response(503, json={"detail": {"field": "worker"}}, headers={"Retry-After": "1"}),
        httpx.Response(200, json=_result_json()),
    ]

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        return answers[len(calls) - 1]

    waits: list[float] = []
    client = Client("http://gw", transport=httpx.MockTransport(handler), sleep=waits.append)
    result = client.estimate({0: np.zeros((4, 4, 3), np.uint8)}, cameras={0: Camera(K, _T(1))})
    assert result.job_id == "j1"
    assert waits == [2.0, 1.0]
    assert len({c.headers["idempotency-key"] for c in calls}) == 1


def test_retries_are_bounded_and_the_error_names_the_field() -> None:
    n = 0

    def handler(request: httpx.Request) -> httpx.Response:
        nonlocal n
        n += 1
        body = {"detail": {"field": "worker", "message": "no pipeline worker is running"}}
        return httpx.Response(503, json=body, headers={"Retry-After": "600"})

    waits: list[float] = []
    client = Client(
        "http://gw",
        transport=httpx.MockTransport(handler),
        retry=RetryPolicy(max_retries=2, max_wait_s=5.0),
        sleep=waits.append,
    )
    with pytest.raises(ApiError) as e:
        client.estimate({0: np.zeros((4, 4, 3), np.uint8)}, cameras={0: Camera(K, _T(1))})
    assert n == 3 and waits == [5.0, 5.0]  # Retry-After capped at max_wait_s
    assert e.value.status == 503 and e.value.field == "worker" and e.value.retry_after_s == 600


def test_registration_is_not_repeated_on_503(tmp_path: Path) -> None:
    mesh = tmp_path / "tool.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    n = 0

    def handler(request: httpx.Request) -> httpx.Response:
        nonlocal n
        n += 1
        return httpx.Response(503, json={"detail": "down"}, headers={"Retry-After": "0"})

    client = Client("http://gw", transport=httpx.MockTransport(handler), sleep=lambda s: None)
    with pytest.raises(ApiError, match="HTTP 503"):
        client.register(mesh, "tool", "mm")
    assert n == 1


def test_instruments_follow_the_next_links() -> None:
    def info(i: int) -> dict[str, Any]:
        return {
            "id": f"i{i}",
            "name": f"n{i}",
            "obj_id": i,
            "status": "ready",
            "progress": 1.0,
            "units": "mm",
            "center": True,
            "created_at": 0.0,
            "updated_at": 0.0,
        }

    def handler(request: httpx.Request) -> httpx.Response:
        cursor = int(request.url.params.get("cursor", 0))
        limit = int(request.url.params["limit"])
        page = [info(i) for i in range(cursor + 1, min(cursor + limit, 5) + 1)]
        headers = {}
        if page and page[-1]["obj_id"] < 5:
            headers["Link"] = (
                f'</v1/instruments?limit={limit}&cursor={page[-1]["obj_id"]}>; rel="next"'
            )
        return httpx.Response(200, json=page, headers=headers)

    client = Client("http://gw", transport=httpx.MockTransport(handler))
    assert [i.obj_id for i in client.instruments(page_size=2)] == [1, 2, 3, 4, 5]


def test_async_twin_retries_and_types_the_answer() -> None:
    calls: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        if len(calls) == 1:
            return httpx.Response(429, json={"detail": {}}, headers={"Retry-After": "3"})
        return httpx.Response(200, json=_result_json("async-1"))

    waits: list[float] = []

    async def sleep(s: float) -> None:
        waits.append(s)

    async def main() -> EstimateResult:
        async with AsyncClient(
            "http://gw", transport=httpx.MockTransport(handler), sleep=sleep
        ) as c:
            return await c.estimate(
                {0: np.zeros((4, 4, 3), np.uint8)}, cameras={0: Camera(K, _T(1))}
            )

    result = asyncio.run(main())
    assert result.job_id == "async-1" and waits == [3.0]
    assert calls[0].headers["idempotency-key"] == calls[1].headers["idempotency-key"]
    T = result.pose("a1")
    assert T is not None and T.shape == (4, 4)


def test_async_twin_polls_with_its_sleep_and_has_the_same_methods() -> None:
    statuses = iter(["rendering", "ready"])

    def handler(request: httpx.Request) -> httpx.Response:
        body = {"id": "i1", "name": "tool", "obj_id": 1, "status": next(statuses)}
        return httpx.Response(200, json=body)

    waits: list[float] = []

    async def sleep(s: float) -> None:
        waits.append(s)

    async def main() -> list[Any]:
        transport = httpx.MockTransport(handler)
        async with AsyncClient("http://gw", transport=transport, sleep=sleep) as c:
            return await c.wait_ready("i1", poll_s=0.25)

    (ready,) = asyncio.run(main())
    assert ready.status == "ready" and waits == [0.25]
    for name in ("send", "register", "wait_ready", "estimate", "submit_parts", "wait_job"):
        sync_method, async_method = getattr(Client, name), getattr(AsyncClient, name)
        assert inspect.signature(async_method) == inspect.signature(sync_method)
        assert async_method.__doc__ == sync_method.__doc__ and sync_method.__doc__
        assert inspect.iscoroutinefunction(async_method)
    bound = inspect.signature(Client("http://gw").wait_job)
    assert list(bound.parameters) == ["job_id", "timeout_s", "poll_s"]


def test_bad_input_names_the_argument(tmp_path: Path) -> None:
    client = Client("http://gw", transport=httpx.MockTransport(lambda r: httpx.Response(500)))
    cams = {0: Camera(K, _T(1))}
    with pytest.raises(ValueError, match=r"images\[0\] must be \(H, W, 3\) uint8"):
        client.estimate({0: np.zeros((4, 4, 3), np.float32)}, cameras=cams)
    with pytest.raises(ValueError, match=r"cameras: no camera for cam 1"):
        client.estimate({1: np.zeros((4, 4, 3), np.uint8)}, cameras=cams)
    with pytest.raises(ValueError, match="exactly one"):
        client.estimate({0: np.zeros((4, 4, 3), np.uint8)}, cameras=cams, rig={"cameras": []})
    with pytest.raises(ValueError, match=r"cameras\[0\].T_cam_from_world must be finite"):
        client.estimate({0: np.zeros((4, 4, 3), np.uint8)}, cameras={0: Camera(K, np.eye(3))})
    with pytest.raises(ValueError, match=r"depths\[0\] is \(2, 2\)"):
        client.estimate(
            {0: np.zeros((4, 4, 3), np.uint8)}, cameras=cams, depths={0: np.ones((2, 2), np.uint16)}
        )
    with pytest.raises(ValueError, match="units must be one of"):
        (tmp_path / "m.obj").write_text("v 0 0 0\n")
        client.register(tmp_path / "m.obj", "m", "inch")


def test_rig_file_gives_the_cameras(tmp_path: Path) -> None:
    rig = {
        "cameras": [
            {
                "cam_id": 3,
                "K": K.tolist(),
                "dist": [],
                "width": 160,
                "height": 120,
                "T_cam_from_world": _T(700).tolist(),
            },
        ]
    }
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(rig))
    cams = rig_cameras(path)
    assert list(cams) == [3] and cams[3].dist is None and cams[3].width == 160
    np.testing.assert_array_equal(cams[3].T_cam_from_world, _T(700))
    with pytest.raises(ValueError, match=r"is 4x4 px, its camera says 160x120"):
        Client("http://gw").estimate({3: np.zeros((4, 4, 3), np.uint8)}, rig=path)
    with pytest.raises(ValueError, match=r"cameras\[0\] needs a 'cam_id'"):
        rig_cameras({"cameras": [{"K": K.tolist()}]})


def test_a_rig_file_of_toolsight_rig_import_gives_its_cameras(tmp_path: Path) -> None:
    from toolsight.geometry.camera import Camera as CoreCamera
    from toolsight.rig.rig_file import Rig, write_rig

    T = _T(650.0)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    dist = np.array([0.1, -0.02, 0.001, 0.0, 0.003])
    rig = Rig(
        {2: CoreCamera(K, 160, 120, T, dist), 5: CoreCamera(K * [[2], [2], [1]], 320, 240)},
        {2: "left"},
    )
    path = write_rig(tmp_path / "rig.json", rig)
    cams = rig_cameras(path)
    assert sorted(cams) == [2, 5]
    np.testing.assert_array_equal(cams[2].T_cam_from_world, T)
    np.testing.assert_array_equal(cams[2].dist, dist)
    np.testing.assert_array_equal(cams[5].K, rig.cameras[5].K)
    assert (cams[5].width, cams[5].height) == (320, 240) and cams[5].dist is None


# -- the sans-I/O pieces both clients share (toolsight.client.calls, retry.Attempts) ----------


def test_attempts_retry_only_what_is_safe_to_repeat() -> None:
    from toolsight.client.retry import Attempts

    policy = RetryPolicy(max_retries=2, backoff_s=0.5)
    lost = httpx.ReadError("reset")
    never_sent = httpx.ConnectError("refused")
    busy = httpx.Response(503, headers={"Retry-After": "4"})
    # a registration (not idempotent): retried only when the request never left
    once = Attempts(policy, idempotent=False)
    assert once.after_error(lost) is None and once.after_answer(busy) is None
    assert once.after_error(never_sent) == 0.5
    # an estimate call (idempotency key): Retry-After honoured, then bounded by max_retries
    twice = Attempts(policy, idempotent=True)
    assert twice.after_answer(busy) == 4.0 and twice.after_error(lost) == 1.0
    assert twice.after_answer(busy) is None and twice.attempt == 2
    assert Attempts(policy, idempotent=True).after_answer(httpx.Response(500)) is None


def test_job_wait_ends_on_done_failed_or_its_deadline() -> None:
    from toolsight.client.calls import JobWait

    wait = JobWait("j1", timeout_s=60.0)
    assert wait.outcome({"status": "running"}) is None
    done = wait.outcome({"status": "done", "result": _result_json("j1")})
    assert isinstance(done, EstimateResult) and done.job_id == "j1"
    with pytest.raises(ApiError, match="job j1 cancelled: HTTP 409") as e:
        wait.outcome({"status": "cancelled", "error_code": 409, "error": "by the client"})
    assert e.value.status == 409
    with pytest.raises(TimeoutError, match="job j2 still queued after -1 s"):
        JobWait("j2", timeout_s=-1.0).outcome({"status": "queued"})


def test_ready_wait_keeps_the_order_and_names_a_failure() -> None:
    from toolsight.client import Instrument, InstrumentFailedError
    from toolsight.client.calls import ReadyWait

    def info(iid: str, status: str) -> Instrument:
        d = {"id": iid, "name": f"n-{iid}", "obj_id": 1, "status": status, "error": "bad mesh"}
        return Instrument.from_json(d)

    wait = ReadyWait(["b", "a"], timeout_s=60.0)
    wait.record("a", info("a", "ready"))
    wait.record("b", info("b", "rendering"))
    assert wait.pending() == ["b"] and wait.finished() is None
    wait.record("b", info("b", "ready"))
    assert [i.id for i in wait.finished() or []] == ["b", "a"]
    with pytest.raises(InstrumentFailedError, match=r"instrument c \(n-c\) failed"):
        ReadyWait("c", 60.0).record("c", info("c", "failed"))
    with pytest.raises(TimeoutError, match=r"\['d'\]"):
        ReadyWait("d", -1.0).finished()


def test_register_call_sends_only_the_options_given(tmp_path: Path) -> None:
    from toolsight.client.calls import register_call

    mesh = tmp_path / "tool.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    plain = register_call(mesh, "tool", "mm")
    assert plain.data is not None and json.loads(plain.data["metadata"]) == {
        "name": "tool",
        "units": "mm",
    }
    call = register_call(mesh, "tool", "cm", obj_id=7, center=False, symmetries_discrete=[_T(0)])
    meta = json.loads(call.data["metadata"]) if call.data else {}
    assert meta["obj_id"] == 7 and meta["center"] is False and "check_extents" not in meta
    assert meta["symmetries_discrete"] == [np.eye(4).reshape(16).tolist()]
    assert not call.idempotent and call.files is not None and call.files[0][1][0] == "tool.obj"
