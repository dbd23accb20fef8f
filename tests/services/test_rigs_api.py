"""The rig resource (`/v1/rigs`) and `/v1/estimate` with a `rig_id`.

In-process gateway (TestClient, real redis-server, no worker): register / list (pages) / get /
reset / delete; a rig.json of `toolsight rig import`; bad rigs and bad estimate requests with a
rig_id are 4xx naming the field; a valid one queues a job whose cameras are the rig's.

Real stack (every service a uvicorn process, workers): a rig of the dataset's cameras; two
estimates with the rig_id report `calibration`, solved after each frame set (no drift); the
corrections are in the model store (a fresh gateway on the same store, after the stack stopped,
reports them) and reset works.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.client import GatewayClient, estimate_parts
from services.common.settings import Settings
from tests.services.conftest import InProcessGateway, in_process_gateway, png
from toolsight.rig.rig_file import Rig, rig_to_dict

if TYPE_CHECKING:
    from tests.conftest import TwoToolSequence
    from tests.services.conftest import GatewaySettings, RedisServer, RunStack

W, H = 64, 48
K = [[50.0, 0.0, W / 2], [0.0, 50.0, H / 2], [0.0, 0.0, 1.0]]


def _camera(cam_id: int, **kw: Any) -> dict[str, Any]:
    T = np.eye(4)
    T[0, 3] = 100.0 * cam_id
    return {"cam_id": cam_id, "K": K, "width": W, "height": H, "T_cam_from_world": T.tolist(), **kw}


@pytest.fixture
def gateway(gateway_settings: GatewaySettings) -> Iterator[InProcessGateway]:
    with in_process_gateway(gateway_settings()) as gw:
        yield gw


def _create(gw: InProcessGateway, body: dict[str, Any]) -> Any:
    return gw.client.post("/v1/rigs", json=body)


def test_rig_crud_pages_reset_and_metric(gateway: InProcessGateway) -> None:
    c = gateway.client
    ids = []
    for k in range(3):
        r = _create(gateway, {"name": f"or-{k}", "cameras": [_camera(0), _camera(1)]})
        assert r.status_code == 201, r.text
        assert r.headers["location"] == f"/v1/rigs/{r.json()['id']}"
        assert r.json()["cameras"] == 2
        ids.append(r.json()["id"])
    got = c.get(f"/v1/rigs/{ids[0]}").json()
    assert got["name"] == "or-0" and [x["cam_id"] for x in got["cameras"]] == [0, 1]
    assert got["cameras"][1]["T_cam_from_world"][0][3] == 100.0
    cal = got["calibration"]
    assert cal["revision"] == 0 and cal["frame_sets"] == 0 and cal["flagged"] == []
    assert [x["status"] for x in cal["cameras"]] == ["initial", "initial"]
    assert all(x["correction_deg"] == 0 and x["correction_mm"] == 0 for x in cal["cameras"])
    # pages: Link rel=next until the last
    r = c.get("/v1/rigs", params={"limit": 2})
    assert [x["id"] for x in r.json()] == sorted(ids)[:2]
    link = r.headers["link"]
    assert 'rel="next"' in link
    r2 = c.get(link.split(">")[0].lstrip("<"))
    assert [x["id"] for x in r2.json()] == sorted(ids)[2:] and "link" not in r2.headers
    assert c.get("/v1/rigs", params={"cursor": "x"}).json()["detail"]["field"] == "cursor"
    # reset
    r = c.post(f"/v1/rigs/{ids[0]}/reset")
    assert r.status_code == 200 and r.json()["calibration"]["revision"] == 1
    # metric of the calibration check
    metrics = c.get("/metrics").text
    assert f'toolsight_rig_camera_flagged{{cam_id="1",rig_id="{ids[0]}"}} 0.0' in metrics
    # delete
    assert c.delete(f"/v1/rigs/{ids[0]}").status_code == 204
    for call in (c.get, c.delete):
        r = call(f"/v1/rigs/{ids[0]}")
        assert r.status_code == 404 and r.json()["detail"]["field"] == "rig_id"
    assert c.post(f"/v1/rigs/{ids[0]}/reset").status_code == 404
    assert c.get("/v1/rigs/..%2F..%2Fetc").status_code == 404
    assert len(c.get("/v1/rigs").json()) == 2


def test_rig_from_a_rig_file(gateway: InProcessGateway) -> None:
    from toolsight.geometry.camera import Camera

    cams = {c: Camera(np.asarray(K), W, H, np.eye(4)) for c in (3, 5)}
    doc = json.loads(json.dumps(rig_to_dict(Rig(cams))))
    r = _create(gateway, {"rig_file": doc})
    assert r.status_code == 201, r.text
    got = gateway.client.get(f"/v1/rigs/{r.json()['id']}").json()
    assert [x["cam_id"] for x in got["cameras"]] == [3, 5]


BAD_RIGS: list[tuple[str, dict[str, Any], str]] = [
    ("neither", {"name": "x"}, "cameras"),
    ("both", {"cameras": [_camera(0)], "rig_file": {"cameras": []}}, "cameras"),
    ("empty", {"cameras": []}, "cameras"),
    ("duplicate cam_id", {"cameras": [_camera(0), _camera(0)]}, "cameras"),
    ("bad K", {"cameras": [_camera(0, K=[[0, 0, 1], [0, 5, 1], [0, 0, 1]])]}, "cameras[0].K"),
    (
        "not a rotation",
        {"cameras": [_camera(0, T_cam_from_world=(2 * np.eye(4)).tolist())]},
        "cameras[0].T_cam_from_world",
    ),
    ("dist 3", {"cameras": [_camera(0, dist=[0.1, 0, 0])]}, "cameras[0].dist"),
    ("no width", {"cameras": [{k: v for k, v in _camera(0).items() if k != "width"}]}, "width"),
    ("NaN in K", {"cameras": [_camera(0, K=[[float("nan")] * 3] * 3)]}, "K"),
    ("bad rig file", {"rig_file": {"format": "nope"}}, "rig_file"),
    ("name control chars", {"name": "a\x00", "cameras": [_camera(0)]}, "name"),
]


@pytest.mark.parametrize(("name", "body", "field"), BAD_RIGS, ids=[b[0] for b in BAD_RIGS])
def test_bad_rig_is_a_422_naming_the_field(
    gateway: InProcessGateway, name: str, body: dict[str, Any], field: str
) -> None:
    r = gateway.client.post(
        "/v1/rigs",
        content=json.dumps(body, allow_nan=True),
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422, (name, r.text)
    detail = r.json()["detail"]
    text = json.dumps(detail)
    assert field in text, (name, detail)
    assert gateway.client.get("/v1/rigs").json() == []


def _estimate_parts(
    gw: InProcessGateway, rig_id: str | None
) -> tuple[dict[str, Any], dict[str, Any]]:
    views = [{"cam_id": 0}, {"cam_id": 1}]
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    files = {f"rgb_{c}": (f"{c}.png", png(rgb)) for c in (0, 1)}
    req: dict[str, Any] = {"views": views, "options": {"instrument_ids": [gw.ready_id]}}
    if rig_id is not None:
        req["rig_id"] = rig_id
    return req, files


def test_estimate_with_a_rig_id(gateway: InProcessGateway) -> None:
    c = gateway.client
    rig_id = _create(gateway, {"cameras": [_camera(0), _camera(1), _camera(2)]}).json()["id"]

    def post(req: dict[str, Any], files: dict[str, Any]) -> Any:
        return c.post("/v1/jobs/estimate", data={"request": json.dumps(req)}, files=files)

    cases: list[tuple[str, Callable[[dict[str, Any], dict[str, Any]], None], int, str]] = [
        ("neither", lambda r, f: r.pop("rig_id"), 422, "views[0].K"),
        ("both", lambda r, f: r["views"][1].update(K=K), 422, "views[1].K"),
        (
            "both, extrinsics",
            lambda r, f: r["views"][0].update(cam_t_w2c=[0, 0, 1]),
            422,
            "views[0].cam_t_w2c",
        ),
        ("unknown rig", lambda r, f: r.update(rig_id="rig_" + "0" * 16), 404, "rig_id"),
        ("malformed rig", lambda r, f: r.update(rig_id="../x"), 404, "rig_id"),
        ("cam not in rig", lambda r, f: r["views"][1].update(cam_id=7), 422, "views[1].cam_id"),
        (
            "size not the rig's",
            lambda r, f: f.update(rgb_1=("1.png", png(np.zeros((H, W + 2, 3), np.uint8)))),
            422,
            "views[1].width",
        ),
    ]
    for name, mutate, status, field in cases:
        req, files = _estimate_parts(gateway, rig_id)
        if name == "cam not in rig":
            files["rgb_7"] = files.pop("rgb_1")
        mutate(req, files)
        r = post(req, files)
        assert r.status_code == status, (name, r.text)
        assert r.json()["detail"]["field"] == field, (name, r.json())
        assert not gateway.redis.keys(f"{gateway.settings.namespace}:fs:*"), name
    # valid: queued with the rig's cameras (a subset of the rig's cameras is fine)
    req, files = _estimate_parts(gateway, rig_id)
    r = post(req, files)
    assert r.status_code == 202, r.text
    from services.common.queue import JobQueue
    from services.gateway import ESTIMATE_GROUP, ESTIMATE_STREAM

    q = JobQueue(gateway.redis, gateway.settings.namespace, ESTIMATE_STREAM, ESTIMATE_GROUP)
    rec = q.job(r.json()["job_id"])
    assert rec is not None and rec["request"]["rig_id"] == rig_id
    assert rec["request"]["cam_ids"] == [0, 1] and rec["request"]["cam_sizes"] == [[W, H]] * 2
    from services.common.frames import FrameStore

    fs = FrameStore(gateway.redis, gateway.settings.namespace, 60).get(
        rec["request"]["frameset_key"]
    )
    assert fs.views[1].camera.T_cam_from_world[0, 3] == 100.0  # the rig's extrinsics


# --- the real stack -------------------------------------------------------------------------


def test_rig_corrections_learn_persist_and_reset(
    redis_server: RedisServer,
    tmp_path_factory: pytest.TempPathFactory,
    run_stack: RunStack,
    two_tool_sequence: TwoToolSequence,
) -> None:
    env = {
        "TOOLSIGHT_RIG_MIN_FRAME_SETS": "1",  # a solve with every frame set
        "TOOLSIGHT_LOG_LEVEL": "WARNING",
    }
    out: Path = tmp_path_factory.mktemp("seq") / "ds"
    dataset = two_tool_sequence(out, frames=2, seed=23, clutter=False)
    samples = dataset.multiview_samples()
    cams = []
    for cam_id in samples[0].cam_ids:
        cam = dataset.camera(*samples[0].images[cam_id])
        T = cam.T_cam_from_world
        cams.append(
            {
                "cam_id": int(cam_id),
                "K": cam.K.tolist(),
                "width": cam.width,
                "height": cam.height,
                "dist": cam.dist.tolist(),
                "T_cam_from_world": T.tolist(),
            }
        )
    results = []
    with run_stack("rig", env) as live:
        live.wait_ready()
        with GatewayClient(live.gateway, timeout_s=180) as c:
            ids = c.register_dataset_instruments(dataset)
            c.wait_instruments_ready(ids.values(), timeout_s=240)
            r = c.http.post(f"{live.gateway}/v1/rigs", json={"name": "or", "cameras": cams})
            assert r.status_code == 201, r.text
            rig_id = r.json()["id"]
            for s in samples:
                req, files = estimate_parts(
                    dataset, s, options={"instrument_ids": sorted(ids.values())}
                )
                for v in req["views"]:
                    for k in ("K", "dist", "T_cam_from_world"):
                        v.pop(k, None)
                req["rig_id"] = rig_id
                results.append(c.estimate(req, files).result)
    ns, store = live.namespace, live.model_store
    assert all(any(a["status"] == "ok" for a in r["answers"]) for r in results), results
    cal = [r["calibration"] for r in results]
    assert [x["frame_sets"] for x in cal] == [1, 2]
    assert [x["revision"] for x in cal] == [1, 2]
    assert cal[1]["updated"] and cal[1]["solves"] == 2 and cal[1]["window"] == 2, cal[1]
    assert [x["cam_id"] for x in cal[1]["cameras"]] == [0, 1, 2, 3, 4]
    deg = {x["cam_id"]: x["correction_deg"] for x in cal[1]["cameras"]}
    mm = {x["cam_id"]: x["correction_mm"] for x in cal[1]["cameras"]}
    # the rig is written right: the solves keep it (no drift); recovering a wrong camera is
    # tests/services/test_rig_calibration.py (the same state, store and update)
    assert max(deg.values()) < 0.05 and max(mm.values()) < 0.5, (deg, mm)
    assert all(x["status"] == "corrected" for x in cal[1]["cameras"]), cal[1]
    assert all(x["residual_px"] is not None for x in cal[1]["cameras"])
    assert all(isinstance(x["flagged"], bool) for x in cal[1]["cameras"])
    assert results[1]["timings_s"]["calibration"] > 0

    # a fresh gateway on the same model store reports the stored corrections; reset works
    from services.gateway.app import create_app

    s = Settings(redis_url=redis_server.url, namespace=ns, model_store=store)
    with TestClient(create_app(s)) as client:
        got = client.get(f"/v1/rigs/{rig_id}").json()["calibration"]
        assert got["revision"] == 2 and got["frame_sets"] == 2
        assert {x["cam_id"]: x["correction_deg"] for x in got["cameras"]} == pytest.approx(deg)
        assert {x["cam_id"]: x["correction_mm"] for x in got["cameras"]} == pytest.approx(mm)
        reset = client.post(f"/v1/rigs/{rig_id}/reset").json()["calibration"]
        assert reset["frame_sets"] == 0 and reset["revision"] == 3
        assert all(x["correction_deg"] == 0 for x in reset["cameras"])
