"""The `<!-- test: stack -->` examples of README.md and docs/*.md, run against one real stack
(private redis-server, every service as uvicorn, both workers) with API keys switched on, so
the documented auth headers are exercised too. Per file: its bash session, then its python
session, in one working directory; `http://127.0.0.1:8000` is replaced by the stack's gateway.
The block conventions are in tests/test_docs.py."""

from __future__ import annotations

import importlib.util
import secrets
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import httpx
import pytest

if TYPE_CHECKING:
    from tests.services.conftest import RunStack

ROOT = Path(__file__).resolve().parents[2]
DOC_URL = "http://127.0.0.1:8000"


def _docs_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "_toolsight_test_docs", ROOT / "tests/test_docs.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


DOCS = _docs_module()
STACK_FILES = sorted({b.path for b in DOCS.all_blocks() if b.mode == "stack"})


class DocStack:
    def __init__(self, gateway: str, key: str) -> None:
        self.gateway = gateway
        self.key = key


@pytest.fixture(scope="module")
def stack(run_stack: RunStack) -> Iterator[DocStack]:
    key = secrets.token_hex(16)
    env = {
        "TOOLSIGHT_API_KEYS": f"admin+estimate:{key}",
        # with keys, the stages refuse to start without one (issue 16)
        "TOOLSIGHT_INTERNAL_TOKEN": secrets.token_urlsafe(32),
    }
    with run_stack("docs", env) as live:
        live.wait_ready()
        yield DocStack(live.gateway, key)


def test_the_stack_requires_the_documented_key(stack: DocStack) -> None:
    """Auth is really on, so the examples pass only because they send the key as documented."""
    assert httpx.get(f"{stack.gateway}/v1/instruments").status_code == 401
    auth = {"Authorization": f"Bearer {stack.key}"}
    assert httpx.get(f"{stack.gateway}/v1/instruments", headers=auth).status_code == 200


@pytest.mark.parametrize("path", STACK_FILES, ids=lambda p: p.name)
def test_stack_examples(path: Path, stack: DocStack, tmp_path: Path) -> None:
    env = {"TOOLSIGHT_API_KEY": stack.key}
    ran = 0
    for lang in ("bash", "python"):
        code = DOCS.session(path, "stack", lang)
        if not code:
            continue
        assert DOC_URL in code, f"{path.name} {lang}: the examples should use {DOC_URL}"
        code = code.replace(DOC_URL, stack.gateway)
        proc = DOCS.run_session(lang, code, tmp_path, env, timeout=300)
        assert proc.returncode == 0, (
            f"{path.name} {lang} session failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
        )
        ran += 1
    assert ran
    if path.name == "api.md":
        _check_api_session_outputs(tmp_path)


def _check_api_session_outputs(work: Path) -> None:
    """What the curl session leaves behind: the scalpel found where the scene has it, the
    overlay PNG, the 422 naming `views[0].K`."""
    import json

    import numpy as np

    from toolsight.data.bop import BopMultiViewDataset
    from toolsight.geometry import inverse

    result = json.loads((work / "result.json").read_text())
    (inst,) = [i for i in result["instances"] if i["name"] == "scalpel"]
    assert inst["status"] != "rejected", inst
    (answer,) = result["answers"]  # one per requested instrument
    assert answer["instrument_id"] == inst["instrument_id"] and answer["status"] == "ok"
    assert result["instances"][answer["instance_id"]] == inst
    dataset = BopMultiViewDataset(work / "scene", "test")
    (sample,) = dataset.multiview_samples()
    scene_id, im_id = sample.images[0]
    (gt,) = [g for g in dataset.gt(scene_id, im_id) if g.obj_id == 3]
    T_world_gt = inverse(dataset.camera(scene_id, im_id).T_cam_from_world) @ gt.T_cam_from_obj
    t_est = np.asarray(inst["T_world_from_obj"]["t_mm"])
    assert np.linalg.norm(t_est - T_world_gt[:3, 3]) < 10.0, (t_est, T_world_gt[:3, 3])
    assert (work / "overlay_cam0.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    err = json.loads((work / "error.json").read_text())
    assert err["detail"]["field"] == "views[0].K"
