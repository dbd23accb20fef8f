"""Traceability of a result: software version, a hash of every setting that shapes the numbers,
each instrument's mesh hash and template cache key, the SHA-256 of every ONNX file the
chosen backends can load, and the library versions and GL renderer of this (worker) process."""

from __future__ import annotations

import fnmatch
import hashlib
import json
from pathlib import Path
from threading import Lock
from typing import Any

from services.common.backends import detection_config, pipeline_config
from services.common.jobs import EstimateJob
from services.common.settings import Settings
from services.common.stage_api import PoseOptions
from services.gateway.schemas import InstrumentProvenance, Provenance
from toolsight.versions import gl_renderer, library_versions

#: File name patterns each weight-loading backend looks for under the models dir
#: (toolsight.models: sam2 ENCODER/DECODER_PATTERNS, dinov2 PATTERNS, foundationpose _FILES).
BACKEND_FILES: dict[str, tuple[str, ...]] = {
    "sam2": ("*encoder*.onnx", "*decoder*.onnx"),
    "dinov2": ("dinov2*.onnx", "model.onnx"),
    "foundationpose": (
        "refine_model.onnx",
        "score_model.onnx",
        "refiner_net.onnx",
        "score_net.onnx",
    ),
}

_hash_cache: dict[tuple[str, int, int], str] = {}
_hash_lock = Lock()


def file_sha256(path: Path) -> str:
    """SHA-256 of a file, cached per (path, size, mtime)."""
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    with _hash_lock:
        hit = _hash_cache.get(key)
    if hit is not None:
        return hit
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    out = h.hexdigest()
    with _hash_lock:
        _hash_cache[key] = out
    return out


def model_file_hashes(models_dir: Path, backends: list[str]) -> dict[str, str]:
    """{path relative to `models_dir`: sha256} of the ONNX files the `backends` may load."""
    patterns = [p for b in backends for p in BACKEND_FILES.get(b, ())]
    if not patterns or not models_dir.is_dir():
        return {}
    out = {}
    for f in sorted(models_dir.rglob("*.onnx*")):
        if f.is_file() and any(fnmatch.fnmatch(f.name, p) for p in patterns):
            out[str(f.relative_to(models_dir))] = file_sha256(f)
    return out


def config_of(settings: Settings, opts: dict[str, Any], pose_opts: PoseOptions) -> dict[str, Any]:
    """Everything besides the inputs that shapes a result (dataclass reprs are exact)."""
    from toolsight.estimator import EstimatorConfig

    det = detection_config(settings, opts["proposer"], opts["descriptor"], opts["use_depth"])
    est = EstimatorConfig()  # the refinement stage's /v1/verify uses the defaults
    return {
        "backends": {
            "proposer": opts["proposer"],
            "descriptor": opts["descriptor"],
            "coarse": opts["coarse_backend"],
        },
        "options": {k: opts[k] for k in sorted(opts)},
        "template_views": settings.template_views,
        "detection_config": repr(det),
        "pipeline_config": repr(pipeline_config(pose_opts)),
        "verification_config": repr(est.verification),
        "acceptance": repr(est.acceptance),
    }


def provenance(settings: Settings, job: EstimateJob) -> Provenance:
    """The provenance block of an estimate job's result."""
    import toolsight

    opts = job.options.to_dict()
    config = config_of(settings, opts, job.options.pose)
    digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()
    backends = [opts["proposer"], opts["descriptor"], opts["coarse_backend"]]
    return Provenance(
        software_version=toolsight.__version__,
        config_hash=digest,
        config=config,
        instruments=[InstrumentProvenance.model_validate(i) for i in job.instruments],
        model_files=model_file_hashes(Path(settings.models_dir), backends),
        libraries=library_versions(),
        gl_renderer=gl_renderer(),  # probed once per process (a throw-away EGL context)
    )
