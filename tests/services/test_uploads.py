"""CAD uploads (issue 6, item 2): size limit (413), face-count limit, corrupt or non-mesh files,
zip path traversal / links / bombs (422), implausible extents for the declared units (422 with a
unit hint), ids that cannot leave the model store. Nothing of a refused upload is left in the
store. In-process gateway on a real redis-server."""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

if TYPE_CHECKING:
    from tests.services.conftest import GatewaySettings

MAX_BYTES = 4 * 1024 * 1024
MAX_FACES = 500


@dataclass
class Gateway:
    client: TestClient
    store_dir: Path

    def entries(self) -> list[str]:
        """Everything in the instruments dir (also hidden temp dirs)."""
        return sorted(p.name for p in (self.store_dir / "instruments").iterdir())

    def register(
        self, filename: str, data: bytes, units: str = "mm", **meta: Any
    ) -> tuple[int, dict[str, Any]]:
        r = self.client.post(
            "/v1/instruments",
            files={"mesh": (filename, data)},
            data={"metadata": json.dumps({"name": "t", "units": units, **meta})},
        )
        return r.status_code, r.json()


@pytest.fixture
def gateway(gateway_settings: GatewaySettings) -> Iterator[Gateway]:
    from services.gateway.app import create_app

    s = gateway_settings(max_mesh_bytes=MAX_BYTES, max_mesh_faces=MAX_FACES)
    with TestClient(create_app(s)) as c:
        yield Gateway(c, s.model_store)


def _box(size: float = 120.0) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(size, size / 5, size / 10))


def _obj(mesh: trimesh.Trimesh) -> bytes:
    return str(mesh.export(file_type="obj")).encode()


def _ply(mesh: trimesh.Trimesh) -> bytes:
    return bytes(mesh.export(file_type="ply"))


def _zip(members: dict[str, bytes], links: dict[str, str] | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
        for name, target in (links or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (0o120777 << 16) | 0x20  # a symlink
            z.writestr(info, target)
    return buf.getvalue()


def _nan_obj() -> bytes:
    return b"v 0 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\n"


def _low_entropy(n: int) -> bytes:
    """`n` bytes that deflate about 4x (2 bits of entropy per byte): no bomb, just big."""
    return np.random.default_rng(1).integers(0, 4, n, dtype=np.uint8).tobytes()


def _point_cloud_ply() -> bytes:
    pts = np.random.default_rng(0).uniform(0, 100, (50, 3))
    return bytes(trimesh.PointCloud(pts).export(file_type="ply"))


CASES: list[tuple[str, str, bytes, dict[str, Any], int, str, str]] = [
    # name, filename, data, extra metadata, status, field, message fragment
    (
        "over the byte limit",
        "big.obj",
        b"v 0 0 0\n" * (MAX_BYTES // 8 + 4096),
        {},
        413,
        "mesh",
        "limit",
    ),
    (
        "too many faces",
        "ico.obj",
        _obj(trimesh.creation.icosphere(3, 60.0)),
        {},
        422,
        "mesh",
        "faces",
    ),
    ("text, not a mesh", "tool.obj", b"this is not a mesh at all", {}, 422, "mesh", "no triangle"),
    ("binary junk ply", "tool.ply", b"\x00\x01garbage" * 100, {}, 422, "mesh", ""),
    ("binary junk glb", "tool.glb", b"glTF\x02\x00\x00\x00junk" * 10, {}, 422, "mesh", ""),
    ("binary junk stl", "tool.stl", b"\xff" * 50, {}, 422, "mesh", ""),
    ("point cloud", "pts.ply", _point_cloud_ply(), {}, 422, "mesh", "no triangle"),
    ("NaN vertices", "nan.obj", _nan_obj(), {}, 422, "mesh", "non-finite"),
    ("unsupported extension", "tool.exe", b"MZ", {}, 422, "mesh", "unsupported"),
    ("empty file", "tool.obj", b"", {}, 422, "mesh", "empty"),
    ("not a zip", "tool.zip", b"PK\x03\x04 broken", {}, 422, "mesh", "zip"),
    (
        "zip without a mesh",
        "t.zip",
        _zip({"readme.txt": b"hi"}),
        {},
        422,
        "mesh",
        "exactly one mesh",
    ),
    (
        "zip traversal",
        "t.zip",
        _zip({"../../evil.obj": _obj(_box())}),
        {},
        422,
        "mesh",
        "unsafe path",
    ),
    (
        "zip absolute path",
        "t.zip",
        _zip({"/etc/evil.obj": _obj(_box())}),
        {},
        422,
        "mesh",
        "unsafe",
    ),
    ("zip drive path", "t.zip", _zip({"C:/evil.obj": _obj(_box())}), {}, 422, "mesh", "unsafe"),
    (
        "zip symlink",
        "t.zip",
        _zip({"a.obj": _obj(_box())}, links={"tex.png": "/etc/passwd"}),
        {},
        422,
        "mesh",
        "unsafe",
    ),
    (
        "zip bomb",
        "t.zip",
        _zip({"a.obj": _obj(_box()), "pad.bin": b"\0" * (3 * 1024 * 1024)}),
        {},
        422,
        "mesh",
        "zip bomb",
    ),
    (
        "zip unpacks past the limit",
        "t.zip",
        _zip({"a.obj": _obj(_box()), "pad.bin": _low_entropy(MAX_BYTES + 1024)}),
        {},
        422,
        "mesh",
        "unpacks to more than",
    ),
    (
        "zip over the byte limit",
        "t.zip",
        _zip({"a.obj": _obj(_box()), "pad.bin": np.random.default_rng(0).bytes(MAX_BYTES)}),
        {},
        413,
        "mesh",
        "limit",
    ),
    ("body over the limit", "t.obj", b"\0" * (MAX_BYTES + 2 * 1024 * 1024), {}, 413, "body", ""),
    (
        "zip mesh_file escapes",
        "t.zip",
        _zip({"a.obj": _obj(_box())}),
        {"mesh_file": "../a.obj"},
        422,
        "mesh_file",
        "not a mesh in the zip",
    ),
    ("tiny for mm", "t.obj", _obj(_box(0.12)), {}, 422, "metadata.units", "units='m'"),
    ("huge for m", "t.ply", _ply(_box(120.0)), {"units": "m"}, 422, "metadata.units", "units='mm'"),
    (
        "a bit big for cm",
        "t.obj",
        _obj(_box(120.0)),
        {"units": "cm"},
        422,
        "metadata.units",
        "'mm'",
    ),
    ("bad metadata json", "t.obj", _obj(_box()), {"units": "furlong"}, 422, "metadata.units", ""),
]


@pytest.mark.parametrize(
    ("name", "filename", "data", "meta", "status", "field", "fragment"),
    CASES,
    ids=[c[0] for c in CASES],
)
def test_bad_upload_is_refused_and_leaves_nothing(
    gateway: Gateway,
    name: str,
    filename: str,
    data: bytes,
    meta: dict[str, Any],
    status: int,
    field: str,
    fragment: str,
) -> None:
    units = meta.pop("units", "mm") if "units" in meta else "mm"
    code, body = gateway.register(filename, data, units=units, **meta)
    assert code == status, (name, body)
    assert body["detail"]["field"] == field, (name, body)
    assert fragment in body["detail"]["message"], (name, body)
    assert gateway.entries() == [], name
    assert gateway.client.get("/v1/instruments").json() == []


def test_good_uploads_are_accepted_with_safe_ids_and_paths(gateway: Gateway) -> None:
    code, body = gateway.register("../../../outside.obj", _obj(_box()))
    assert code == 202, body
    iid = body["id"]
    assert iid.startswith("ins_") and len(iid) == 20
    # the client's file name cannot place the file outside the instrument's dir
    (stored,) = list((gateway.store_dir / "instruments" / iid / "mesh").iterdir())
    assert stored.name == "outside.obj"
    assert not (gateway.store_dir.parent / "outside.obj").exists()
    code, body = gateway.register("t.zip", _zip({"m/a.obj": _obj(_box()), "m/a.mtl": b""}))
    assert code == 202, body
    code, body = gateway.register("tiny.obj", _obj(_box(0.12)), check_extents=False)
    assert code == 202, body
    assert len(gateway.client.get("/v1/instruments").json()) == 3
    for bad in ("..%2F..%2Fetc", "ins_..%2F..", "ins_0123456789abcdeg", "%2Fetc%2Fpasswd"):
        assert gateway.client.get(f"/v1/instruments/{bad}").status_code == 404, bad
        assert gateway.client.delete(f"/v1/instruments/{bad}").status_code == 404, bad
    assert gateway.client.delete(f"/v1/instruments/{iid}").status_code == 204
    assert len(gateway.client.get("/v1/instruments").json()) == 2
