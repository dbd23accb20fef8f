"""The gateway's overlays, previews, recent jobs, demo scene and web viewer, through real
processes (private redis-server, every service as uvicorn, both workers), and the viewer end to
end in headless Chromium (Debian `chromium` + `chromium-driver`, driven by selenium with the
system /usr/bin/chromedriver; never a browser download). The browser test saves a screenshot to
`test-artifacts/viewer.png` at the repository root."""

from __future__ import annotations

import json
import os
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import httpx
import numpy as np
import pytest

if TYPE_CHECKING:
    from tests.services.conftest import Processes, RedisServer, RunStack

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


@dataclass
class Stack:
    gateway: str
    procs: Processes
    namespace: str
    model_store: Path
    redis: RedisServer


@pytest.fixture(scope="module")
def stack(redis_server: RedisServer, run_stack: RunStack) -> Iterator[Stack]:
    with run_stack("viewer") as live:
        live.wait_ready()
        yield Stack(live.gateway, live.procs, live.namespace, live.model_store, redis_server)


def _run_demo(c: httpx.Client, timeout_s: float = 240.0) -> dict[str, Any]:
    """POST /v1/demo until it queues a job; that job's final status record."""
    deadline = time.monotonic() + timeout_s
    while True:
        r = c.post("/v1/demo")
        assert r.status_code == 202, r.text
        d = r.json()
        if d["status"] == "queued":
            break
        assert d["status"] == "registering" and len(d["instruments"]) == 2, d
        assert time.monotonic() < deadline, f"demo instruments not ready: {d}"
        time.sleep(0.5)
    job_id = d["job_id"]
    while True:
        job = c.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("done", "failed"):
            return dict(job)
        assert time.monotonic() < deadline, f"demo job not done: {job}"
        time.sleep(0.3)


def _png(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "not a PNG"
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def test_demo_overlays_previews_and_recent_jobs(stack: Stack) -> None:
    from services.common.frames import FrameStore

    c = httpx.Client(base_url=stack.gateway, timeout=120)
    job = _run_demo(c)
    assert job["status"] == "done", job
    result = job["result"]
    cams = result["diagnostics"]["cam_ids"]
    assert cams == [0, 1, 2, 3, 4]
    assert result["instances"], "the demo scene should give at least one pose"

    # the overlay of every view: a PNG of the frame's size, drawn over the frame
    rec = stack.redis.client().hget(f"{stack.namespace}:job:{job['job_id']}", "request")
    fs_key = json.loads(rec)["frameset_key"]
    frames = FrameStore(stack.redis.client(), stack.namespace, 600).get(fs_key)
    drawn = []
    for cam in cams:
        r = c.get(f"/v1/jobs/{job['job_id']}/views/{cam}/overlay.png")
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "image/png"
        img = _png(r.content)
        drawn.append(img)
        view = next(v for v in frames.views if v.cam_id == cam)
        assert img.shape == view.rgb.shape
        changed = np.any(img != view.rgb, axis=2)  # synthetic frames have no distortion
        # the drawn pixels: masklet tints, boxes, outlines, axes, labels of the instances seen
        seen = [
            i
            for i in result["instances"]
            if next(v for v in i["views"] if v["cam_id"] == cam)["mask_rle"] is not None
        ]
        if seen:
            assert changed.mean() > 0.002, f"camera {cam}: overlay draws nothing"
        assert changed.mean() < 0.5, f"camera {cam}: overlay hides the frame"
    from toolsight.viz import tile_images

    ARTIFACTS.mkdir(exist_ok=True)
    mosaic = cv2.cvtColor(tile_images(drawn), cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(ARTIFACTS / "overlays.png"), mosaic)

    # cached: the second answer is the same bytes; the coarse variant renders too
    again = c.get(f"/v1/jobs/{job['job_id']}/views/0/overlay.png").content
    assert again == c.get(f"/v1/jobs/{job['job_id']}/views/0/overlay.png").content
    has_coarse = any(
        (i["diagnostics"] or {}).get("T_world_from_obj_coarse") for i in result["instances"]
    )
    assert has_coarse, "the worker stores the coarse pose for the overlays"
    coarse = c.get(f"/v1/jobs/{job['job_id']}/views/0/overlay.png?coarse=true")
    assert coarse.status_code == 200

    # unknown view / job: 404 naming the field
    r = c.get(f"/v1/jobs/{job['job_id']}/views/9/overlay.png")
    assert r.status_code == 404 and r.json()["detail"]["field"] == "cam_id", r.text
    assert "[0, 1, 2, 3, 4]" in r.json()["detail"]["message"]
    r = c.get("/v1/jobs/nope/views/0/overlay.png")
    assert r.status_code == 404 and r.json()["detail"]["field"] == "job_id", r.text

    # template previews of the registered (ready) demo instruments
    instruments = c.get("/v1/instruments").json()
    assert len(instruments) == 2 and all(m["status"] == "ready" for m in instruments)
    for m in instruments:
        r = c.get(f"/v1/instruments/{m['id']}/preview.png")
        assert r.status_code == 200, r.text
        p = _png(r.content)
        assert p.ndim == 3 and p.shape[0] > 32 and p.std() > 5  # templates, not a blank
    assert c.get("/v1/instruments/ins_0000000000000000/preview.png").status_code == 404

    # recent jobs: the demo job, newest first
    jobs = c.get("/v1/jobs", params={"limit": 5}).json()
    assert jobs[0]["job_id"] == job["job_id"] and jobs[0]["status"] == "done"
    assert jobs[0]["cam_ids"] == cams

    # the viewer's files
    page = c.get("/viewer/")
    assert page.status_code == 200 and "run-demo" in page.text
    assert c.get("/viewer/viewer.js").status_code == 200
    assert c.get("/viewer/../app.py").status_code == 404
    assert c.get("/", follow_redirects=False).headers["location"] == "viewer/"
    assert c.get("/viewer", follow_redirects=True).url.path == "/viewer/"  # relative redirect


def test_overlay_of_a_job_whose_frames_expired_is_404(
    redis_server: RedisServer, namespace: str, tmp_path: Path
) -> None:
    from services.common.frames import FrameStore
    from services.common.model_store import ModelStore
    from services.gateway.overlays import OverlayRenderer, OverlayUnavailableError

    r = redis_server.client()
    ov = OverlayRenderer(
        r, namespace, FrameStore(r, namespace, 5), ModelStore(tmp_path), 60, frame_ttl_s=5
    )
    rec: dict[str, Any] = {
        "job_id": "j1",
        "status": "done",
        "request": {
            "frameset_key": uuid.uuid4().hex,  # never stored (= expired)
            "cam_ids": [0, 1],
            "instrument_ids": [],
            "obj_ids": [],
            "names": [],
        },
        "result": {"instances": []},
    }
    with pytest.raises(OverlayUnavailableError, match="expired.*5 s.*TOOLSIGHT_FRAME_TTL_S") as e:
        ov.png(rec, 0)
    assert e.value.status == 404
    with pytest.raises(OverlayUnavailableError, match="running") as e:
        ov.png({**rec, "status": "running"}, 0)
    assert e.value.status == 409
    with pytest.raises(OverlayUnavailableError, match="failed.*boom") as e:
        ov.png({**rec, "status": "failed", "error": "boom", "result": None}, 0)
    assert e.value.status == 404


def _chrome() -> Any:
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        pytest.skip("needs selenium (pip install -e '.[dev]')")
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        why = (
            f"needs Debian chromium + chromium-driver ({CHROMIUM}, {CHROMEDRIVER}); "
            "bash scripts/setup.sh installs them"
        )
        if os.environ.get("CI"):  # CI must run the browser test (setup.sh installs chromium)
            pytest.fail(why)
        pytest.skip(why)
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--disable-gpu",
        "--window-size=1400,2000",
        "--hide-scrollbars",
    ):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)


@pytest.mark.browser
def test_viewer_runs_the_demo_in_headless_chromium(
    stack: Stack, capsys: pytest.CaptureFixture[str]
) -> None:
    driver = _chrome()
    t0 = time.monotonic()
    try:
        driver.set_page_load_timeout(30)
        driver.get(stack.gateway + "/viewer/")
        assert driver.title == "toolsight viewer"
        driver.find_element("id", "run-demo").click()

        def state() -> dict[str, Any]:
            return dict(
                driver.execute_script(
                    "return {"
                    "loaded: [...document.querySelectorAll('#overlays img.overlay')]"
                    "  .filter(i => i.complete && i.naturalWidth > 0).length,"
                    "figures: document.querySelectorAll('#overlays figure').length,"
                    "errors: [...document.querySelectorAll('#overlays figure.overlay-error')]"
                    "  .map(f => f.textContent),"
                    "rows: document.querySelectorAll('#poses tbody tr').length,"
                    "previews: [...document.querySelectorAll('#instruments img.preview')]"
                    "  .filter(i => i.complete && i.naturalWidth > 0).length,"
                    "job: document.querySelector('#job-status').textContent,"
                    "demo: document.querySelector('#demo-status').textContent}"
                )
            )

        deadline = time.monotonic() + 240
        s = state()
        while not (s["figures"] and s["loaded"] == s["figures"] and s["previews"] == 2):
            assert not s["errors"], f"overlays failed in the page: {s}"
            assert time.monotonic() < deadline, f"overlays did not appear: {s}"
            time.sleep(0.25)
            s = state()
        assert s["figures"] == 5 and s["rows"] >= 1, s
        assert s["job"].startswith("done"), s
        first = driver.find_element("css selector", "#jobs li.job")
        assert "selected" in (first.get_attribute("class") or "")
        ARTIFACTS.mkdir(exist_ok=True)
        shot = ARTIFACTS / "viewer.png"
        assert driver.save_screenshot(str(shot)), "screenshot failed"
        assert shot.stat().st_size > 10_000
        with capsys.disabled():
            print(f"\n[viewer] screenshot: {shot} ({time.monotonic() - t0:.1f} s in the browser)")
    finally:
        driver.quit()


def test_viewer_files_are_served_by_name_only() -> None:
    from services.gateway.viewer import STATIC_DIR, STATIC_FILES

    assert sorted(p.name for p in STATIC_DIR.iterdir()) == sorted(STATIC_FILES)


def test_viewer_page_is_public_and_its_api_calls_need_keys(tmp_path: Path) -> None:
    """With API keys configured: the viewer's static files load without a key (like /docs),
    the data it shows needs one, and the demo (it registers instruments) needs `admin`."""
    from fastapi.testclient import TestClient
    from pydantic import SecretStr

    from services.common.settings import Settings
    from services.gateway.app import create_app

    est, adm = "e" * 20, "a" * 20
    settings = Settings(
        model_store=tmp_path,
        redis_url="redis://127.0.0.1:1/0",  # never reached: auth answers first
        api_keys=SecretStr(f"estimate:{est},admin+estimate:{adm}"),
    )
    with TestClient(create_app(settings)) as c:
        for path in ("/viewer/", "/viewer/viewer.js", "/viewer/viewer.css"):
            assert c.get(path).status_code == 200, path
        assert c.get("/", follow_redirects=False).status_code == 307
        assert c.get("/v1/jobs").status_code == 401
        assert c.get("/v1/jobs/x/views/0/overlay.png").status_code == 401
        assert c.get("/v1/instruments/ins_0000000000000000/preview.png").status_code == 401
        assert c.post("/v1/demo", headers={"X-API-Key": est}).status_code == 403
        r = c.get("/v1/instruments/ins_0000000000000000/preview.png", headers={"X-API-Key": est})
        assert r.status_code == 404 and r.json()["detail"]["field"] == "instrument_id"


@pytest.mark.browser
def test_viewer_upload_form_runs_a_frame_set(
    stack: Stack, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The upload form: request JSON + image files named by their parts -> a job with overlays."""
    from services.client import estimate_parts
    from services.gateway.demo_scene import DEMO_KEY
    from toolsight.data.bop import BopMultiViewDataset

    c = httpx.Client(base_url=stack.gateway, timeout=120)
    _run_demo(c)  # the demo scene on disk and its instruments ready (no-op after the tests above)
    dataset = BopMultiViewDataset(stack.model_store / "demo" / DEMO_KEY)
    sample = dataset.multiview_samples()[0]
    request, parts = estimate_parts(dataset, sample)
    request["views"] = [v for v in request["views"] if v["cam_id"] in (0, 2, 4)]
    paths = []
    for name, (filename, body, _) in parts:
        if int(name.split("_")[1]) in (0, 2, 4):
            p = tmp_path / f"{name}{Path(filename).suffix}"
            p.write_bytes(body)
            paths.append(str(p))
    driver = _chrome()
    try:
        driver.get(stack.gateway + "/viewer/")
        driver.find_element("css selector", "#upload summary").click()
        driver.execute_script(
            "document.querySelector('#request-json').value = arguments[0]", json.dumps(request)
        )
        driver.find_element("id", "frames").send_keys("\n".join(paths))
        driver.find_element("id", "upload-submit").click()
        deadline = time.monotonic() + 120
        while True:
            s = driver.execute_script(
                "return {loaded: [...document.querySelectorAll('#overlays img.overlay')]"
                "  .filter(i => i.complete && i.naturalWidth > 0).length,"
                "figures: document.querySelectorAll('#overlays figure').length,"
                "upload: document.querySelector('#upload-status').textContent,"
                "job: document.querySelector('#job-status').textContent}"
            )
            if s["figures"] == 3 and s["loaded"] == 3:
                break
            assert "HTTP" not in s["upload"], s
            assert time.monotonic() < deadline, f"upload job overlays did not appear: {s}"
            time.sleep(0.25)
        assert s["upload"].startswith("queued job"), s
        ARTIFACTS.mkdir(exist_ok=True)
        shot = ARTIFACTS / "viewer_upload.png"
        assert driver.save_screenshot(str(shot))
        with capsys.disabled():
            print(f"\n[viewer] screenshot: {shot}")
    finally:
        driver.quit()
