"""Input validation of `POST /v1/estimate` (issue 6, item 1), table-driven: every malformed or
inconsistent input gets a 4xx whose `detail.field` names it, and nothing is written to Redis or
the model store. In-process gateway (TestClient) on a real redis-server; no worker runs, so a
valid request only queues (checked last, so the table cannot pass by refusing everything)."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import pytest

from services.common.model_store import ModelStore
from tests.services.conftest import InProcessGateway, box_obj, in_process_gateway, png

if TYPE_CHECKING:
    from tests.services.conftest import GatewaySettings

W, H = 64, 48
LIMITS = {"max_views": 3, "max_pixels_per_view": 100 * 100, "max_request_bytes": 200_000}

Files = dict[str, tuple[str, bytes]]


def _jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def _rgb(w: int = W, h: int = H, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


@dataclass
class Gateway(InProcessGateway):
    """The in-process gateway with its model store and a registration still pending."""

    store: ModelStore
    pending_id: str

    def store_entries(self) -> list[str]:
        return sorted(p.name for p in self.store.instruments_dir.iterdir())


@pytest.fixture
def gateway(gateway_settings: GatewaySettings) -> Iterator[Gateway]:
    pending: list[str] = []

    def add_pending(store: ModelStore) -> None:
        meta = store.create(filename="other.obj", data=box_obj(80.0), name="other", units="mm")
        pending.append(meta["id"])

    with in_process_gateway(gateway_settings(**LIMITS), add_pending) as gw:
        store = ModelStore(gw.settings.model_store)
        yield Gateway(gw.client, gw.settings, gw.ready_id, gw.redis, store, pending[0])


def _valid(gw: Gateway) -> tuple[dict[str, Any], Files]:
    K = [[50.0, 0.0, W / 2], [0.0, 50.0, H / 2], [0.0, 0.0, 1.0]]
    views = [
        {
            "cam_id": 0,
            "K": K,
            "T_cam_from_world": np.eye(4).tolist(),
            "width": W,
            "height": H,
            "depth_scale": 0.1,
        },
        {
            "cam_id": 1,
            "K": K,
            "cam_R_w2c": [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            "cam_t_w2c": [10.0, 0.0, 500.0],
        },
    ]
    depth = np.full((H, W), 5000, np.uint16)
    files = {
        "rgb_0": ("0.png", png(_rgb(seed=0))),
        "depth_0": ("0d.png", png(depth)),
        "rgb_1": ("1.jpg", _jpeg(_rgb(seed=1))),
    }
    req = {"views": views, "options": {"instrument_ids": [gw.ready_id]}}
    return req, files


Case = Callable[[dict[str, Any], Files, Gateway], None]


def _set(path: str, value: Any) -> Case:
    """Set `req[path]` (dotted, ints index lists)."""

    def f(req: dict[str, Any], files: Files, gw: Gateway) -> None:
        *head, last = path.split(".")
        node: Any = req
        for p in head:
            node = node[int(p)] if p.isdigit() else node[p]
        node[int(last) if last.isdigit() else last] = value

    return f


def _file(part: str, data: bytes | None) -> Case:
    def f(req: dict[str, Any], files: Files, gw: Gateway) -> None:
        if data is None:
            del files[part]
        else:
            files[part] = (part + ".bin", data)

    return f


def _instruments(which: str) -> Case:
    def f(req: dict[str, Any], files: Files, gw: Gateway) -> None:
        iid = {"pending": gw.pending_id, "unknown": "ins_0123456789abcdef"}.get(which, which)
        req["options"]["instrument_ids"] = [iid]

    return f


def _more_views(n: int) -> Case:
    def f(req: dict[str, Any], files: Files, gw: Gateway) -> None:
        for k in range(2, n):
            req["views"].append({**copy.deepcopy(req["views"][0]), "cam_id": k})
            files[f"rgb_{k}"] = files["rgb_0"]

    return f


def _png_bad_crc() -> bytes:
    data = bytearray(png(_rgb()))
    data[len(data) // 2] ^= 0xFF  # inside IDAT: its CRC no longer matches
    return bytes(data)


ROT_SCALED = [[1.0, 0, 0, 0], [0, 2.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1]]
REFLECTION = [[-1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1]]
NAN = float("nan")
INF = float("inf")
BIG = _rgb(128, 96)  # 12288 px > 100 x 100

CASES: list[tuple[str, Case, int, str]] = [
    # calibration entries vs images
    ("image missing for a view", _file("rgb_1", None), 422, "views[1].rgb"),
    ("image without a view", _file("rgb_7", png(_rgb())), 422, "files"),
    ("depth part named but not sent", _set("views.1.depth", "d1"), 422, "views[1].depth"),
    ("duplicate cam_id", _set("views.1.cam_id", 0), 422, "views"),
    # intrinsics
    ("K 2x3", _set("views.0.K", [[50, 0, 32], [0, 50, 24]]), 422, "views[0].K"),
    ("K 4x4 flat", _set("views.0.K", list(range(16))), 422, "views[0].K"),
    ("K zero focal", _set("views.0.K", [[0, 0, 32], [0, 50, 24], [0, 0, 1]]), 422, "views[0].K"),
    ("K negative fy", _set("views.1.K", [[50, 0, 32], [0, -5, 24], [0, 0, 1]]), 422, "views[1].K"),
    ("K bad last row", _set("views.0.K", [[50, 0, 32], [0, 50, 24], [0, 1, 1]]), 422, "views[0].K"),
    ("K not numbers", _set("views.0.K", "identity"), 422, "request.views.0.K"),
    # extrinsics
    ("T scaled rotation", _set("views.0.T_cam_from_world", ROT_SCALED), 422, "T_cam_from_world"),
    ("T reflection", _set("views.0.T_cam_from_world", REFLECTION), 422, "T_cam_from_world"),
    (
        "T last row",
        _set("views.0.T_cam_from_world", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [1, 0, 0, 1]]),
        422,
        "views[0].T_cam_from_world",
    ),
    (
        "R_w2c not a rotation",
        _set("views.1.cam_R_w2c", [1, 0, 0, 0, 1, 0, 0, 0, 3]),
        422,
        "cam_R_w2c",
    ),
    ("t_w2c 2 values", _set("views.1.cam_t_w2c", [1.0, 2.0]), 422, "views[1].cam_t_w2c"),
    ("T and R both", _set("views.0.cam_R_w2c", [1, 0, 0, 0, 1, 0, 0, 0, 1]), 422, "views[0]"),
    ("no extrinsics", _set("views.1.cam_R_w2c", None), 422, "views[1]"),
    ("dist 3 values", _set("views.0.dist", [0.1, 0.0, 0.0]), 422, "views[0].dist"),
    # NaN / Inf anywhere
    ("NaN in K", _set("views.0.K", [[NAN, 0, 32], [0, 50, 24], [0, 0, 1]]), 422, "views.0.K"),
    (
        "Inf in T",
        _set(
            "views.0.T_cam_from_world", [[1, 0, 0, INF], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
        ),
        422,
        "views.0.T_cam_from_world",
    ),
    ("NaN in R_w2c", _set("views.1.cam_R_w2c", [NAN] * 9), 422, "views.1.cam_R_w2c"),
    ("Inf in t_w2c", _set("views.1.cam_t_w2c", [0, 0, INF]), 422, "views.1.cam_t_w2c"),
    ("NaN in dist", _set("views.0.dist", [NAN, 0, 0, 0, 0]), 422, "views.0.dist"),
    ("Inf depth_scale", _set("views.0.depth_scale", INF), 422, "views.0.depth_scale"),
    ("NaN score", _set("options.min_instance_score", NAN), 422, "options.min_instance_score"),
    ("Inf timeout", _set("timeout_s", INF), 422, "request.timeout_s"),
    # declared vs actual image size
    ("width declared wrong", _set("views.0.width", W + 1), 422, "views[0].width"),
    ("height declared wrong", _set("views.0.height", H - 1), 422, "views[0].height"),
    # corrupt images
    ("rgb not an image", _file("rgb_0", b"GIF89a not a png"), 422, "rgb_0"),
    ("rgb empty", _file("rgb_0", b""), 422, "rgb_0"),
    ("png truncated", _file("rgb_0", png(_rgb())[:-200]), 422, "rgb_0"),
    ("png bad CRC", _file("rgb_0", _png_bad_crc()), 422, "rgb_0"),
    ("jpeg truncated", _file("rgb_1", _jpeg(_rgb())[:-300]), 422, "rgb_1"),
    # depth
    ("depth 8-bit", _file("depth_0", png(np.zeros((H, W), np.uint8))), 422, "depth_0"),
    ("depth 3-channel", _file("depth_0", png(np.zeros((H, W, 3), np.uint16))), 422, "depth_0"),
    ("depth wrong shape", _file("depth_0", png(np.zeros((H, W + 2), np.uint16))), 422, "depth_0"),
    ("depth as jpeg", _file("depth_0", _jpeg(_rgb())), 422, "depth_0"),
    # instruments
    ("unknown instrument", _instruments("unknown"), 404, "options.instrument_ids"),
    ("instrument not ready", _instruments("pending"), 409, "options.instrument_ids"),
    ("malformed instrument id", _instruments("../../etc/passwd"), 404, "options.instrument_ids"),
    ("no instruments", _set("options.instrument_ids", []), 422, "options.instrument_ids"),
    # empty frame set
    ("no views", _set("views", []), 422, "request.views"),
    ("options.views empty", _set("options.views", []), 422, "options.views"),
    ("options.views unknown cam", _set("options.views", [5]), 422, "options.views"),
    # limits (413)
    ("too many views", _more_views(4), 413, "request.views"),
    ("too many pixels", _file("rgb_1", _jpeg(BIG)), 413, "rgb_1"),
    ("too many bytes", _file("rgb_1", png(_rgb(300, 300))), 413, "body"),
    # request syntax
    ("bad job id", _set("job_id", "a b/c"), 422, "job_id"),
    ("unknown backend", _set("options.backends", {"coarse": "magic"}), 422, "backends.coarse"),
    ("unknown field", _set("views.0.focal", 5), 422, "request.views.0.focal"),
]


@pytest.mark.parametrize(("name", "mutate", "status", "field"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_refused_naming_the_field_and_nothing_is_written(
    gateway: Gateway, name: str, mutate: Case, status: int, field: str
) -> None:
    req, files = _valid(gateway)
    mutate(req, files, gateway)
    before = gateway.store_entries()
    for path in ("/v1/estimate", "/v1/jobs/estimate"):
        r = gateway.client.post(path, data={"request": json.dumps(req)}, files=files)
        assert r.status_code == status, (name, r.text)
        detail = r.json()["detail"]
        assert field in detail["field"], (name, detail)
        assert detail["message"], name
        assert gateway.keys() == [], (name, gateway.keys())
        assert gateway.store_entries() == before


def test_valid_request_is_queued(gateway: Gateway) -> None:
    """The table's base request is accepted (so the cases above fail only by their change)."""
    req, files = _valid(gateway)
    r = gateway.client.post("/v1/jobs/estimate", data={"request": json.dumps(req)}, files=files)
    assert r.status_code == 202, r.text
    keys = gateway.keys()
    assert any(k.endswith(b":stream:estimate") for k in keys), keys
    assert sum(b":fs:" in k for k in keys) == 1 + 2 * 2 - 1  # manifest, 2 rgb, 1 depth


def test_chunked_body_over_the_limit_is_413(gateway: Gateway) -> None:
    """Without Content-Length the body is counted while it streams in."""
    req, files = _valid(gateway)
    boundary = "xyzboundary"
    parts = [("request", None, json.dumps(req).encode())]
    parts += [(k, v[0], v[1]) for k, v in files.items()]
    parts.append(("rgb_9", "big.bin", b"\0" * 300_000))
    body = b""
    for name, filename, data in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        body += f"--{boundary}\r\nContent-Disposition: {disp}\r\n\r\n".encode() + data + b"\r\n"
    body += f"--{boundary}--\r\n".encode()

    def chunks() -> Iterator[bytes]:
        for i in range(0, len(body), 65536):
            yield body[i : i + 65536]

    r = gateway.client.post(
        "/v1/jobs/estimate",
        content=chunks(),
        headers={"content-type": f"multipart/form-data; boundary={boundary}"},
    )
    assert r.status_code == 413 and r.json()["detail"]["field"] == "body", r.text
    assert gateway.keys() == []
