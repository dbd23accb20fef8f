"""docker-compose.yml, deploy/Dockerfile and deploy/k8s/ match the code (Docker is not available:
the files are parsed and every service, module, port, env var and probe path is checked).

They are also validated offline against their schemas (the compose spec vendored by
check-jsonschema; the Kubernetes OpenAPI schemas shipped by kubernetes-validate, both in the dev
group), and the installs are reproducible: every image is pinned (no `:latest`, no floating base
image tag), the Dockerfile installs the locked set with `uv sync --locked`, and the Deployments an
HPA scales set no `spec.replicas`."""

from __future__ import annotations

import copy
import importlib
import importlib.util
import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
import tomllib

yaml = pytest.importorskip("yaml")

from services.common.settings import DEFAULT_PORTS, Settings  # noqa: E402
from services.launch import SERVICES, WORKERS  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "deploy" / "Dockerfile"
K8S = ROOT / "deploy" / "k8s"
K8S_BASE = K8S / "base"
K8S_GPU = K8S / "overlays" / "gpu"
MODEL_BACKED = {"proposals", "coarse_pose"}
VERSION = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
# Kubernetes releases to validate the manifests against (kubernetes-validate ships their schemas):
# the oldest one the manifests are meant for and the newest the locked package knows
K8S_VERSIONS = ("1.30.0", "1.37.0")
# a pinned image tag: a full version (7.4.2, 3.11.11), optionally with a suffix (-alpine, -gpu)
PINNED_TAG = re.compile(r"\d+\.\d+\.\d+(?:[-.][A-Za-z0-9.-]+)?")


def _dns(name: str) -> str:
    """Compose/k8s name of a service: DNS-1123, so `coarse_pose` -> `coarse-pose`."""
    return name.replace("_", "-")


def _settings_env_names() -> set[str]:
    prefix = str(Settings.model_config.get("env_prefix", ""))
    return {prefix + name.upper() for name in Settings.model_fields}


def _uvicorn_command(module: str, port: int) -> list[str]:
    return ["uvicorn", f"{module}:app", "--host", "0.0.0.0", "--port", str(port)]


def _routes(module: str) -> set[str]:
    app = importlib.import_module(module).app
    return {getattr(r, "path", "") for r in app.routes}


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


@pytest.fixture(scope="module")
def k8s() -> dict[tuple[str, str], dict[str, Any]]:
    """Every base manifest by (kind, name)."""
    docs: dict[tuple[str, str], dict[str, Any]] = {}
    for path in sorted(K8S_BASE.glob("*.yaml")):
        if path.name == "kustomization.yaml":
            continue
        for doc in yaml.safe_load_all(path.read_text()):
            if doc is None:
                continue
            key = (doc["kind"], doc["metadata"]["name"])
            assert key not in docs, f"{path.name}: duplicate {key}"
            docs[key] = doc
    return docs


# -- the code side ---------------------------------------------------------------------------


def test_launcher_registry_matches_settings_ports() -> None:
    assert {s.name for s in SERVICES} == set(DEFAULT_PORTS)
    for spec in SERVICES:
        assert DEFAULT_PORTS["gateway"] + spec.port_offset == DEFAULT_PORTS[spec.name]
        if spec.url_env is not None:
            assert spec.url_env in _settings_env_names(), spec.url_env


@pytest.mark.parametrize("spec", SERVICES, ids=lambda s: s.name)
def test_every_app_serves_the_probe_paths(spec: Any) -> None:
    routes = _routes(spec.module)
    missing = {"/healthz", "/readyz", "/metrics", "/openapi.json"} - routes
    assert not missing, f"{spec.module}: missing routes {sorted(missing)}"


def test_gateway_serves_the_public_api() -> None:
    routes = _routes("services.gateway.app")
    for path in ("/v1/estimate", "/v1/instruments", "/v1/jobs/estimate"):
        assert path in routes, f"gateway lacks {path}; has {sorted(routes)}"


@pytest.mark.parametrize("worker", WORKERS, ids=lambda w: w.name)
def test_worker_modules_exist(worker: Any) -> None:
    assert importlib.util.find_spec(worker.module) is not None, worker.module


# -- docker-compose.yml ----------------------------------------------------------------------


def test_compose_runs_every_service_on_its_port(compose: dict[str, Any]) -> None:
    services = compose["services"]
    for spec in SERVICES:
        port = DEFAULT_PORTS[spec.name]
        svc = services.get(_dns(spec.name))
        assert svc is not None, f"docker-compose.yml lacks service {_dns(spec.name)}"
        assert svc["command"] == _uvicorn_command(spec.module, port), spec.name
        assert svc["environment"]["TOOLSIGHT_PORT"] == str(port)
        published = [str(p).split(":")[-1] for p in svc.get("ports", [])]
        assert str(port) in [str(p) for p in svc.get("expose", [])] + published, spec.name
        probe = " ".join(svc["healthcheck"]["test"])
        assert f"http://127.0.0.1:{port}/readyz" in probe, f"{spec.name}: healthcheck {probe}"
        assert svc["build"]["dockerfile"] == "deploy/Dockerfile"
        assert (ROOT / svc["build"]["context"] / svc["build"]["dockerfile"]).is_file()
    assert any(
        str(p).endswith(f":{DEFAULT_PORTS['gateway']}") for p in services["gateway"]["ports"]
    ), "the gateway port is not published"


def test_compose_runs_both_workers(compose: dict[str, Any]) -> None:
    for worker in WORKERS:
        svc = compose["services"].get(_dns(worker.name))
        assert svc is not None, f"docker-compose.yml lacks worker {_dns(worker.name)}"
        assert svc["command"] == ["python", "-m", worker.module]


def test_compose_env_names_are_settings_fields(compose: dict[str, Any]) -> None:
    known = _settings_env_names()
    for name, svc in compose["services"].items():
        for var in svc.get("environment", {}) or {}:
            if var.startswith("TOOLSIGHT_"):
                assert var in known, f"compose {name}: {var} is not a Settings field"


def test_compose_urls_point_at_the_right_service(compose: dict[str, Any]) -> None:
    services = compose["services"]
    env = services["worker"]["environment"]
    for spec in SERVICES:
        if spec.url_env is None:
            continue
        url = urlsplit(env[spec.url_env])
        assert url.hostname == _dns(spec.name), f"{spec.url_env}={env[spec.url_env]}"
        assert url.port == DEFAULT_PORTS[spec.name], f"{spec.url_env}={env[spec.url_env]}"
    redis = urlsplit(env["TOOLSIGHT_REDIS_URL"])
    assert redis.hostname in services and (redis.port or 6379) == 6379


def test_compose_depends_on_healthy_services(compose: dict[str, Any]) -> None:
    services = compose["services"]
    for name, svc in services.items():
        deps = svc.get("depends_on", {})
        assert isinstance(deps, dict), f"{name}: depends_on must use conditions"
        for dep, cond in deps.items():
            assert dep in services, f"{name} depends on unknown {dep}"
            if services[dep].get("restart") == "no":  # a one-shot (internal-token): its exit
                assert cond == {"condition": "service_completed_successfully"}, (name, dep)
                continue
            assert cond == {"condition": "service_healthy"}, f"{name} -> {dep}: {cond}"
            assert "healthcheck" in services[dep], f"{name} waits for {dep} without healthcheck"
        if name not in ("redis", "internal-token"):
            assert "redis" in deps, f"{name} does not wait for redis"
    stages = {_dns(s.name) for s in SERVICES} - {"gateway"}
    assert stages <= set(services["worker"]["depends_on"])


def test_compose_persists_redis_and_the_model_store(compose: dict[str, Any]) -> None:
    services = compose["services"]
    redis = services["redis"]
    cmd = redis["command"]
    assert cmd[cmd.index("--appendonly") + 1] == "yes"
    data_volume = next(v for v in redis["volumes"] if v.endswith(":/data"))
    assert data_volume.split(":")[0] in compose["volumes"]
    for name in [_dns(s.name) for s in SERVICES] + [_dns(w.name) for w in WORKERS]:
        svc = services[name]
        store = svc["environment"]["TOOLSIGHT_MODEL_STORE"]
        mounts = {v.split(":")[1]: v.split(":")[0] for v in svc["volumes"]}
        assert store in mounts, f"{name}: model store {store} not mounted"
        assert mounts[store] in compose["volumes"], f"{name}: model store is not a named volume"


def test_compose_images_are_pinned(compose: dict[str, Any]) -> None:
    for name, svc in compose["services"].items():
        image = svc.get("image", "")
        tag = _image_tag(image)
        assert tag != "latest" and PINNED_TAG.fullmatch(tag), f"{name}: image {image!r} not pinned"
        if "build" in svc:
            # the image built from deploy/Dockerfile carries the package version, CPU variant
            assert image == f"toolsight:{VERSION}", f"{name}: {image}"
            assert svc["build"].get("args", {}).get("ONNX_EXTRA") == "onnx", name


def test_compose_file_matches_the_compose_spec() -> None:
    """check-jsonschema's vendored compose-spec schema: no network needed."""
    proc = subprocess.run(
        [sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec"]
        + [str(COMPOSE)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


# -- Dockerfile ------------------------------------------------------------------------------


def _dockerfile() -> list[tuple[str, str]]:
    """The Dockerfile's instructions as (INSTRUCTION, arguments): continuations joined, comments
    and blank lines dropped, runs of whitespace collapsed."""
    out: list[tuple[str, str]] = []
    cur = ""
    for raw in DOCKERFILE.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.endswith("\\"):
            cur += line[:-1] + " "
            continue
        instr, _, args = (cur + line).partition(" ")
        out.append((instr.upper(), " ".join(args.split())))
        cur = ""
    assert not cur, "Dockerfile ends in a line continuation"
    return out


def _stages() -> list[tuple[str, str | None, list[tuple[str, str]]]]:
    """(image, stage name, instructions) per FROM."""
    stages: list[tuple[str, str | None, list[tuple[str, str]]]] = []
    for instr, args in _dockerfile():
        if instr == "FROM":
            words = [w for w in args.split() if not w.startswith("--platform")]
            name = words[2] if len(words) == 3 and words[1].lower() == "as" else None
            stages.append((words[0], name, []))
        else:
            assert stages or instr == "ARG", f"{instr} before the first FROM"
            if stages:
                stages[-1][2].append((instr, args))
    return stages


def _env_args(args: str) -> dict[str, str]:
    """`ENV K=V K2=V2` as a dict."""
    return dict(w.split("=", 1) for w in shlex.split(args))


def _copy_sources(args: str) -> list[str]:
    words = [w for w in args.split() if not w.startswith("--")]
    return words[:-1]


def _image_tag(image: str) -> str:
    """The tag of an image reference ("" when it has none: Docker then pulls `latest`)."""
    last = image.split("@")[0].rsplit("/", 1)[-1]
    return last.partition(":")[2]


def test_dockerfile_builds_one_image_with_the_extras() -> None:
    text = DOCKERFILE.read_text()
    for lib in ("libegl1", "libegl-mesa0", "libgbm1", "libgl1-mesa-dri"):
        assert lib in text, f"Dockerfile does not install {lib}"
    copied = set()
    for instr, args in _dockerfile():
        if instr == "COPY" and "--from=" not in args:
            for src in _copy_sources(args):
                assert (ROOT / src).exists(), f"Dockerfile copies missing {src}"
                copied.add(Path(src).name)
    assert {"toolsight", "services", "pyproject.toml", "uv.lock"} <= copied
    # the runtime stage: the processes and settings docker-compose.yml and deploy/k8s rely on
    runtime = _stages()[-1][2]
    assert ("USER", "10001") in runtime
    exposed = {int(p) for instr, args in runtime if instr == "EXPOSE" for p in args.split()}
    assert exposed == set(DEFAULT_PORTS.values())
    cmd = [args for instr, args in runtime if instr == "CMD"]
    assert len(cmd) == 1 and json.loads(cmd[0]) == _uvicorn_command("services.gateway.app", 8000)
    env = {k: v for instr, args in runtime if instr == "ENV" for k, v in _env_args(args).items()}
    assert env["TOOLSIGHT_MODEL_STORE"] == "/data/model_store"
    assert env["TOOLSIGHT_MODELS_DIR"] == "/models"


def test_dockerfile_pins_its_base_images() -> None:
    stages = _stages()
    names = {name for _, name, _ in stages if name}
    images = [image for image, _, _ in stages if image not in names]
    assert images
    for image in images:
        if "@sha256:" in image:
            continue
        tag = _image_tag(image)
        assert tag != "latest" and PINNED_TAG.fullmatch(tag), (
            f"FROM {image}: not a pinned version tag (e.g. python:3.11.11-slim-bookworm)"
        )
    python = (ROOT / ".python-version").read_text().strip()
    for image in images:
        assert image.startswith(f"python:{python}."), f"FROM {image}: not Python {python}"
    # the build stage's venv links the interpreter of its image: the runtime must be the same
    assert len(set(images)) == 1, f"build and runtime stages use different images: {images}"


def _uv_syncs() -> list[tuple[int, list[str]]]:
    return [
        (i, shlex.split(args))
        for i, (instr, args) in enumerate(_dockerfile())
        if instr == "RUN" and re.search(r"\buv sync\b", args)
    ]


def test_dockerfile_installs_the_locked_set_with_uv() -> None:
    lines = _dockerfile()
    instructions = " ".join(args for _, args in lines)
    for fetch in ("curl", "wget", "astral.sh", "ghcr.io"):
        assert fetch not in instructions, f"Dockerfile fetches with {fetch}: uv comes from PyPI"
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    m = re.search(r"^UV_VERSION=(\S+)$", setup, re.M)
    assert m, "scripts/setup.sh pins no UV_VERSION"
    pip = [args for instr, args in lines if instr == "RUN" and re.search(r"\bpip3? install", args)]
    assert pip == [f"pip install uv=={m.group(1)}"], f"pip installs more than uv: {pip}"

    syncs = _uv_syncs()
    assert len(syncs) == 2, "expected a dependency layer and a project layer of `uv sync`"
    for _, words in syncs:
        assert {"--locked", "--no-dev"} <= set(words), " ".join(words)
        extras = [words[k + 1] for k, w in enumerate(words) if w == "--extra"]
        assert extras == ["services", "${ONNX_EXTRA}"], " ".join(words)
    (deps_at, deps), (project_at, project) = syncs
    assert "--no-install-project" in deps and "--no-install-project" not in project
    assert "--no-editable" in project

    def copied_before(at: int) -> set[str]:
        return {
            Path(src).name
            for instr, args in lines[:at]
            if instr == "COPY" and "--from=" not in args
            for src in _copy_sources(args)
        }

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    # the dependency layer caches: only the lock and the project metadata before it
    assert copied_before(deps_at) == {"pyproject.toml", "uv.lock"}
    # building the project needs its readme and licence files (the wheel holds no `services`)
    needed = {"toolsight", meta["readme"], *meta.get("license-files", [])}
    assert needed <= copied_before(project_at), sorted(needed - copied_before(project_at))


def test_dockerfile_onnx_extra_selects_one_onnx_runtime() -> None:
    assert ("ARG", "ONNX_EXTRA=onnx") in _dockerfile(), "ARG ONNX_EXTRA must default to onnx"
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    extras = meta["project"]["optional-dependencies"]
    assert any(d.startswith("onnxruntime>") for d in extras["onnx"])
    assert any(d.startswith("onnxruntime-gpu") for d in extras["onnx-gpu"])
    conflicts = [{c.get("extra") for c in group} for group in meta["tool"]["uv"]["conflicts"]]
    assert {"onnx", "onnx-gpu"} in conflicts, "uv must refuse to install both ONNX Runtimes"


def test_dockerfile_puts_the_venv_on_path() -> None:
    build, runtime = _stages()[0], _stages()[-1]
    env = {k: v for instr, args in build[2] if instr == "ENV" for k, v in _env_args(args).items()}
    venv = env.get("UV_PROJECT_ENVIRONMENT")
    assert venv, "the build stage sets no UV_PROJECT_ENVIRONMENT (where `uv sync` installs)"
    assert env.get("UV_PYTHON_DOWNLOADS") == "never", "uv must use the image's Python"
    assert ("COPY", f"--from={build[1]} {venv} {venv}") in runtime[2]
    path = [
        _env_args(args)["PATH"] for instr, args in runtime[2] if instr == "ENV" and "PATH=" in args
    ]
    assert path and path[-1].split(":")[0] == f"{venv}/bin", path


def test_pyproject_has_the_services_extra() -> None:
    """The services' dependencies; the `services` sources are not in the wheel (see
    tests/test_packaging.py) but copied into the image, on PYTHONPATH."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    runtime = _stages()[-1][2]
    assert ("COPY", "services ./services") in runtime and ("WORKDIR", "/app") in runtime
    env = {k: v for instr, args in runtime if instr == "ENV" for k, v in _env_args(args).items()}
    assert "/app" in env.get("PYTHONPATH", "").split(":"), "the image cannot import services"
    extras = meta["project"]["optional-dependencies"]
    assert {"services", "onnx"} <= set(extras)
    deps = " ".join(extras["services"])
    for dist in ("fastapi", "uvicorn", "pydantic-settings", "redis", "httpx"):
        assert dist in deps, f"services extra lacks {dist}"


# -- Kubernetes ------------------------------------------------------------------------------


def _container(deploy: dict[str, Any]) -> dict[str, Any]:
    containers = deploy["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1
    return dict(containers[0])


def _configmap(k8s: dict[tuple[str, str], dict[str, Any]]) -> dict[str, str]:
    return dict(k8s[("ConfigMap", "toolsight-env")]["data"])


def _check_pod_common(
    name: str, deploy: dict[str, Any], k8s: dict[tuple[str, str], dict[str, Any]]
) -> None:
    pod = deploy["spec"]["template"]
    labels = pod["metadata"]["labels"]
    assert deploy["spec"]["selector"]["matchLabels"].items() <= labels.items(), name
    c = _container(deploy)
    assert c["image"].split(":")[0] == "toolsight"
    assert [e["configMapRef"]["name"] for e in c["envFrom"]] == ["toolsight-env"]
    known = _settings_env_names()
    for e in c.get("env", []):
        if e["name"].startswith("TOOLSIGHT_"):
            assert e["name"] in known, f"{name}: {e['name']} is not a Settings field"
    for kind in ("requests", "limits"):
        assert {"cpu", "memory"} <= set(c["resources"][kind]), f"{name}: resources.{kind}"
    store = _configmap(k8s)["TOOLSIGHT_MODEL_STORE"]
    volumes = {v["name"]: v for v in pod["spec"]["volumes"]}
    mount = next(m for m in c["volumeMounts"] if m["mountPath"] == store)
    claim = volumes[mount["name"]]["persistentVolumeClaim"]["claimName"]
    pvc = k8s[("PersistentVolumeClaim", claim)]
    assert "ReadWriteMany" in pvc["spec"]["accessModes"], "model store must be shared by all pods"


def _check_hpa(name: str, k8s: dict[tuple[str, str], dict[str, Any]]) -> None:
    hpa = k8s.get(("HorizontalPodAutoscaler", name))
    assert hpa is not None, f"no HorizontalPodAutoscaler for {name}"
    assert hpa["apiVersion"] == "autoscaling/v2"
    target = hpa["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", name)
    assert 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]


@pytest.mark.parametrize("spec", SERVICES, ids=lambda s: s.name)
def test_k8s_stage_has_deployment_service_hpa_and_probes(
    spec: Any, k8s: dict[tuple[str, str], dict[str, Any]]
) -> None:
    name, port = _dns(spec.name), DEFAULT_PORTS[spec.name]
    deploy = k8s.get(("Deployment", name))
    assert deploy is not None, f"no Deployment {name}"
    _check_pod_common(name, deploy, k8s)
    c = _container(deploy)
    assert c["command"] == _uvicorn_command(spec.module, port)
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"http": port}
    assert {"name": "TOOLSIGHT_PORT", "value": str(port)} in c["env"]
    routes = _routes(spec.module)
    for probe, path in (("livenessProbe", "/healthz"), ("readinessProbe", "/readyz")):
        get = c[probe]["httpGet"]
        assert (get["path"], get["port"]) == (path, "http"), f"{name}.{probe}"
        assert get["path"] in routes
    svc = k8s.get(("Service", name))
    assert svc is not None, f"no Service {name}"
    assert (
        svc["spec"]["selector"].items() <= deploy["spec"]["template"]["metadata"]["labels"].items()
    )
    assert [(p["port"], p["targetPort"]) for p in svc["spec"]["ports"]] == [(port, "http")]
    _check_hpa(name, k8s)


@pytest.mark.parametrize("worker", WORKERS, ids=lambda w: w.name)
def test_k8s_workers(worker: Any, k8s: dict[tuple[str, str], dict[str, Any]]) -> None:
    name = _dns(worker.name)
    deploy = k8s.get(("Deployment", name))
    assert deploy is not None, f"no Deployment {name}"
    _check_pod_common(name, deploy, k8s)
    assert _container(deploy)["command"] == ["python", "-m", worker.module]
    _check_hpa(name, k8s)


def test_k8s_configmap_matches_settings_and_services(
    k8s: dict[tuple[str, str], dict[str, Any]],
) -> None:
    data = _configmap(k8s)
    unknown = set(data) - _settings_env_names()
    assert not unknown, f"ConfigMap keys that are not Settings fields: {sorted(unknown)}"
    Settings.model_validate({k.removeprefix("TOOLSIGHT_").lower(): v for k, v in data.items()})
    for spec in SERVICES:
        if spec.url_env is None:
            continue
        url = urlsplit(data[spec.url_env])
        svc = k8s[("Service", url.hostname or "")]
        assert url.port in [p["port"] for p in svc["spec"]["ports"]], spec.url_env
    redis_url = urlsplit(data["TOOLSIGHT_REDIS_URL"])
    redis_svc = k8s[("Service", redis_url.hostname or "")]
    assert (redis_url.port or 6379) in [p["port"] for p in redis_svc["spec"]["ports"]]


def test_k8s_redis_is_persistent(k8s: dict[tuple[str, str], dict[str, Any]]) -> None:
    sts = k8s[("StatefulSet", "redis")]
    assert sts["spec"]["replicas"] == 1, "one Redis pod (no HPA scales it)"
    c = sts["spec"]["template"]["spec"]["containers"][0]
    assert c["args"][c["args"].index("--appendonly") + 1] == "yes"
    claims = {t["metadata"]["name"] for t in sts["spec"]["volumeClaimTemplates"]}
    assert {m["name"] for m in c["volumeMounts"] if m["mountPath"] == "/data"} <= claims
    assert {"cpu", "memory"} <= set(c["resources"]["requests"])


def test_kustomization_lists_every_manifest() -> None:
    kust = yaml.safe_load((K8S_BASE / "kustomization.yaml").read_text())
    files = {p.name for p in K8S_BASE.glob("*.yaml")} - {"kustomization.yaml"}
    assert sorted(kust["resources"]) == sorted(files)


def _json_patch(doc: dict[str, Any], ops: list[dict[str, Any]]) -> dict[str, Any]:
    """Apply RFC 6902 `add` and `replace` operations (all the GPU overlay uses) to a copy of doc."""
    out = copy.deepcopy(doc)
    for op in ops:
        assert op["op"] in ("add", "replace"), op
        parts = [p.replace("~1", "/").replace("~0", "~") for p in op["path"].split("/")[1:]]
        node: Any = out
        for part in parts[:-1]:
            node = node[int(part)] if isinstance(node, list) else node[part]
        last = parts[-1]
        if op["op"] == "replace":
            key: Any = int(last) if isinstance(node, list) else last
            assert isinstance(node, list) or key in node, f"replace of a missing {op['path']}"
            node[key] = op["value"]
        elif isinstance(node, list):
            node.insert(len(node) if last == "-" else int(last), op["value"])
        else:
            node[last] = op["value"]
    return out


def test_gpu_overlay_puts_model_backed_stages_on_gpu_nodes(
    k8s: dict[tuple[str, str], dict[str, Any]],
) -> None:
    kust = yaml.safe_load((K8S_GPU / "kustomization.yaml").read_text())
    assert kust["resources"] == ["../../base"]
    targets = set()
    for patch in kust["patches"]:
        body = yaml.safe_load((K8S_GPU / patch["path"]).read_text())
        if "target" not in patch:  # strategic merge: must name an existing object
            key = (body["kind"], body["metadata"]["name"])
            assert key in k8s, f"{patch['path']} patches unknown {key}"
            for var in body.get("data", {}):
                assert var in _settings_env_names(), f"{patch['path']}: {var}"
            continue
        name = patch["target"]["name"]
        targets.add(name)
        patched = _json_patch(k8s[(patch["target"]["kind"], name)], body)
        spec = patched["spec"]["template"]["spec"]
        assert spec["containers"][0]["resources"]["limits"]["nvidia.com/gpu"] == 1
        assert spec["nodeSelector"] and spec["tolerations"]
        # the GPU variant of the image: ONNX_EXTRA=onnx-gpu, tagged <version>-gpu
        assert spec["containers"][0]["image"] == f"toolsight:{VERSION}-gpu", name
    assert targets == {_dns(s) for s in MODEL_BACKED}
    text = (K8S_GPU / "kustomization.yaml").read_text()
    assert "--build-arg ONNX_EXTRA=onnx-gpu" in text and f"toolsight:{VERSION}-gpu" in text
    assert "pip install" not in text, "the GPU image is built from deploy/Dockerfile"


def _env(deploy: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {e["name"]: e for e in _container(deploy).get("env", [])}


def test_k8s_auth_keys_for_the_gateway_and_a_token_for_the_stages(
    k8s: dict[tuple[str, str], dict[str, Any]],
) -> None:
    gateway = k8s[("Deployment", "gateway")]
    env = _env(gateway)
    assert env["TOOLSIGHT_REQUIRE_AUTH"]["value"] == "true"
    keys_file = Path(env["TOOLSIGHT_API_KEYS_FILE"]["value"])
    mount = next(
        m for m in _container(gateway)["volumeMounts"] if keys_file.parent == Path(m["mountPath"])
    )
    volume = next(
        v for v in gateway["spec"]["template"]["spec"]["volumes"] if v["name"] == mount["name"]
    )
    assert volume["secret"]["secretName"] == "toolsight-auth"
    assert {"key": "api_keys", "path": keys_file.name} in volume["secret"]["items"]
    assert "TOOLSIGHT_INTERNAL_TOKEN" not in env, "the public gateway needs no internal token"
    callers = [_dns(s.name) for s in SERVICES if s.name != "gateway"] + [
        _dns(w.name) for w in WORKERS
    ]
    for name in callers:
        ref = _env(k8s[("Deployment", name)])["TOOLSIGHT_INTERNAL_TOKEN"]["valueFrom"]
        assert ref["secretKeyRef"] == {"name": "toolsight-auth", "key": "internal_token"}, name


def test_compose_passes_the_auth_settings_through(compose: dict[str, Any]) -> None:
    services = compose["services"]
    for name in [_dns(s.name) for s in SERVICES] + [_dns(w.name) for w in WORKERS]:
        env = services[name]["environment"]
        assert env["TOOLSIGHT_INTERNAL_TOKEN"] == "${TOOLSIGHT_INTERNAL_TOKEN:-}", name
        assert env["TOOLSIGHT_API_KEYS"] == "${TOOLSIGHT_API_KEYS:-}", name


def test_compose_generates_the_internal_token_into_a_shared_secret_volume(
    compose: dict[str, Any],
) -> None:
    """Issue 16 item 2: the stages refuse calls without the internal token, so compose must give
    every stage and worker the same one without the user setting it: a one-shot service writes
    a random token into a named volume that they mount and read (TOOLSIGHT_INTERNAL_TOKEN_FILE)."""
    services = compose["services"]
    init = services["internal-token"]
    assert init["restart"] == "no"
    code = init["command"][-1]
    assert "secrets.token_urlsafe" in code and "p.exists() or" in code, code
    for name in [_dns(s.name) for s in SERVICES if s.name != "gateway"] + [
        _dns(w.name) for w in WORKERS
    ]:
        svc = services[name]
        path = Path(svc["environment"]["TOOLSIGHT_INTERNAL_TOKEN_FILE"])
        assert f"'{path}'" in code, (name, path)
        mounts = {v.split(":")[1]: v.split(":")[0] for v in svc["volumes"]}
        assert mounts.get(str(path.parent)) == "internal-token", (name, mounts)
        assert mounts == {v.split(":")[1]: v.split(":")[0] for v in init["volumes"]}, (
            "the one-shot writes where the services read"
        )
        assert svc["depends_on"]["internal-token"] == {
            "condition": "service_completed_successfully"
        }, name
    assert "internal-token" in compose["volumes"]
    # the image creates the directory for the user it runs as, so the volume is writable
    dockerfile = (ROOT / "deploy" / "Dockerfile").read_text()
    assert "/data/secrets" in dockerfile and "chown -R toolsight /data" in dockerfile


# -- Kubernetes: schemas, pinned images, replicas owned by the HPAs ------------------------------


def _yaml_docs(path: Path) -> list[Any]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def _json6902_files() -> set[Path]:
    """Patch files that kustomizations apply to a target: lists of operations, not objects."""
    out = set()
    for kust in K8S.rglob("kustomization.yaml"):
        for patch in yaml.safe_load(kust.read_text()).get("patches", []):
            if "target" in patch:
                out.add((kust.parent / patch["path"]).resolve())
    return out


def _manifest_docs() -> list[tuple[str, dict[str, Any]]]:
    """(file, object) for every Kubernetes object in deploy/k8s: base and overlays, strategic
    merge patches included; kustomization.yaml files and JSON 6902 patches are not objects."""
    patches = _json6902_files()
    out = []
    for path in sorted(K8S.rglob("*.yaml")):
        if path.name == "kustomization.yaml" or path.resolve() in patches:
            continue
        for doc in _yaml_docs(path):
            assert isinstance(doc, dict) and {"apiVersion", "kind"} <= set(doc), path
            out.append((str(path.relative_to(ROOT)), doc))
    return out


def _merge(base: Any, patch: Any) -> Any:
    """A strategic merge reduced to what the overlays use: maps merge, everything else replaces."""
    if isinstance(base, dict) and isinstance(patch, dict):
        return {**base, **{k: _merge(base.get(k), v) for k, v in patch.items()}}
    return copy.deepcopy(patch)


def _render_overlay(overlay: Path) -> list[dict[str, Any]]:
    """The overlay's objects without kustomize: the base with its patches applied."""
    kust = yaml.safe_load((overlay / "kustomization.yaml").read_text())
    assert kust["resources"] == ["../../base"], "only base + patches is rendered here"
    objs: dict[tuple[str, str], dict[str, Any]] = {}
    for path in sorted(K8S_BASE.glob("*.yaml")):
        if path.name != "kustomization.yaml":
            objs.update({(d["kind"], d["metadata"]["name"]): d for d in _yaml_docs(path)})
    for patch in kust["patches"]:
        body = yaml.safe_load((overlay / patch["path"]).read_text())
        if "target" in patch:
            key = (patch["target"]["kind"], patch["target"]["name"])
            objs[key] = _json_patch(objs[key], body)
        else:
            key = (body["kind"], body["metadata"]["name"])
            objs[key] = _merge(objs[key], body)
    return list(objs.values())


def _kustomize() -> list[str] | None:
    if shutil.which("kustomize"):
        return ["kustomize", "build"]
    if shutil.which("kubectl"):
        return ["kubectl", "kustomize"]
    return None


def _kustomize_build(directory: Path) -> list[dict[str, Any]]:
    cmd = _kustomize()
    assert cmd is not None
    proc = subprocess.run(
        [*cmd, str(directory)], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr
    return [d for d in yaml.safe_load_all(proc.stdout) if d is not None]


def _schema_errors(docs: list[tuple[str, dict[str, Any]]], version: str) -> list[str]:
    import kubernetes_validate  # the dev group; ships the schemas, so no network

    errors = []
    for where, doc in docs:
        try:
            kubernetes_validate.validate(doc, version, strict=True)
        except kubernetes_validate.ValidationError as e:
            path = ".".join(str(p) for p in e.path)
            errors.append(f"{where} {doc['kind']}/{doc['metadata']['name']} {path}: {e.message}")
        except kubernetes_validate.SchemaNotFoundError as e:
            errors.append(f"{where}: {e.message}")
    return errors


def _pod_specs(doc: dict[str, Any]) -> list[dict[str, Any]]:
    spec = doc.get("spec", {})
    if doc["kind"] == "Pod":
        return [spec]
    if doc["kind"] == "CronJob":
        return [spec["jobTemplate"]["spec"]["template"]["spec"]]
    if "template" in spec and "spec" in spec["template"]:
        return [spec["template"]["spec"]]
    return []


def _image_errors(docs: list[dict[str, Any]]) -> list[str]:
    errors = []
    for doc in docs:
        for pod in _pod_specs(doc):
            for c in pod.get("initContainers", []) + pod.get("containers", []):
                where, image = f"{doc['kind']}/{doc['metadata']['name']}", c["image"]
                tag = _image_tag(image)
                if "@sha256:" not in image and not (tag != "latest" and PINNED_TAG.fullmatch(tag)):
                    errors.append(f"{where}: image {image!r} is not pinned")
                if image.split(":")[0] == "toolsight" and tag not in (VERSION, f"{VERSION}-gpu"):
                    errors.append(f"{where}: {image} is not toolsight:{VERSION}[-gpu]")
    return errors


def _hpa_replica_errors(docs: list[dict[str, Any]]) -> list[str]:
    by_key = {(d["kind"], d["metadata"]["name"]): d for d in docs}
    errors = []
    for hpa in (d for d in docs if d["kind"] == "HorizontalPodAutoscaler"):
        ref = hpa["spec"]["scaleTargetRef"]
        target = by_key.get((ref["kind"], ref["name"]))
        if target is None:
            errors.append(f"HPA {hpa['metadata']['name']} scales a missing {ref}")
        elif "replicas" in target["spec"]:
            errors.append(
                f"{ref['kind']}/{ref['name']} sets spec.replicas but HPA "
                f"{hpa['metadata']['name']} owns the scale (a re-apply resets it)"
            )
    return errors


@pytest.mark.parametrize("version", K8S_VERSIONS)
def test_k8s_manifests_match_the_kubernetes_schemas(version: str) -> None:
    docs = _manifest_docs()
    kinds = {d["kind"] for _, d in docs}
    assert {"Deployment", "StatefulSet", "Service", "HorizontalPodAutoscaler"} <= kinds, kinds
    rendered = [(f"{K8S_GPU.relative_to(ROOT)} (rendered)", d) for d in _render_overlay(K8S_GPU)]
    errors = _schema_errors(docs + rendered, version)
    assert not errors, "\n".join(errors)


def test_k8s_images_are_pinned() -> None:
    # the rendered overlay includes the images its patches set
    docs = [d for _, d in _manifest_docs()] + _render_overlay(K8S_GPU)
    errors = _image_errors(docs)
    assert not errors, "\n".join(errors)


def test_hpa_managed_deployments_set_no_replicas() -> None:
    base = [d for where, d in _manifest_docs() if Path(where).parent == K8S_BASE.relative_to(ROOT)]
    for docs in (base, _render_overlay(K8S_GPU)):
        errors = _hpa_replica_errors(docs)
        assert not errors, "\n".join(errors)


def test_no_latest_tag_in_the_deploy_files() -> None:
    files = [DOCKERFILE, COMPOSE, ROOT / "docs" / "deploy.md", *sorted(K8S.rglob("*.yaml"))]
    for path in files:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            assert not re.search(r":latest\b", line), f"{path.relative_to(ROOT)}:{n}: {line}"


@pytest.mark.skipif(_kustomize() is None, reason="neither kustomize nor kubectl is installed")
@pytest.mark.parametrize("directory", [K8S_BASE, K8S_GPU], ids=["base", "gpu"])
def test_kustomize_output_is_valid_and_pinned(directory: Path) -> None:
    docs = _kustomize_build(directory)
    where = f"{directory.relative_to(ROOT)} (kustomize)"
    errors = _schema_errors([(where, d) for d in docs], K8S_VERSIONS[0])
    errors += _image_errors(docs) + _hpa_replica_errors(docs)
    assert not errors, "\n".join(errors)
