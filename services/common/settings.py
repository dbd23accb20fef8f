"""Service settings from the environment (prefix `TOOLSIGHT_`), defined once (services spec).

Algorithms keep their frozen dataclass configs (docs/architecture.md code rule 5); these settings
only pick them and fail fast on bad values.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.common.api_keys import read_api_keys

#: Default port of each HTTP service (services spec).
DEFAULT_PORTS: dict[str, int] = {
    "gateway": 8000,
    "templates": 8001,
    "proposals": 8002,
    "association": 8003,
    "coarse_pose": 8004,
    "refinement": 8005,
}


class Settings(BaseSettings):
    """Every `TOOLSIGHT_*` variable the services read.

    The stage URLs may list several replicas separated by commas; the pipeline worker spreads
    calls over them round-robin (a Kubernetes Service URL is one entry).
    """

    # hide_input_in_errors: a bad entry of TOOLSIGHT_API_KEYS must not print the keys
    model_config = SettingsConfigDict(
        env_prefix="TOOLSIGHT_", extra="ignore", frozen=True, hide_input_in_errors=True
    )

    redis_url: str = "redis://127.0.0.1:6379/0"
    model_store: Path = Path("./model_store")
    models_dir: Path = Path("./models")
    namespace: str = Field("toolsight", pattern=r"^[A-Za-z0-9_.\-]{1,64}$")
    frame_ttl_s: int = Field(600, ge=1)
    job_ttl_s: int = Field(86400, ge=1)
    templates_url: str = f"http://127.0.0.1:{DEFAULT_PORTS['templates']}"
    proposals_url: str = f"http://127.0.0.1:{DEFAULT_PORTS['proposals']}"
    association_url: str = f"http://127.0.0.1:{DEFAULT_PORTS['association']}"
    coarse_pose_url: str = f"http://127.0.0.1:{DEFAULT_PORTS['coarse_pose']}"
    refinement_url: str = f"http://127.0.0.1:{DEFAULT_PORTS['refinement']}"
    log_level: str = "INFO"
    host: str = "127.0.0.1"
    port: int | None = Field(None, ge=1, le=65535)
    estimate_timeout_s: float = Field(60.0, gt=0)
    #: template views per instrument (icosphere: 12, 42, 162, 642, 2562); tests use 42.
    template_views: int = 162
    #: default backends (a request may ask for others).
    proposer: str = "classical"
    descriptor: str = "classical"
    coarse_backend: str = "classical"
    #: stale pending stream entries idle longer than this are reclaimed by another consumer.
    claim_idle_ms: int = Field(60000, ge=10)
    #: deliveries of one job before it is marked failed.
    max_attempts: int = Field(3, ge=1)
    #: HTTP timeout of one stage call from the pipeline worker, s.
    stage_timeout_s: float = Field(120.0, gt=0)
    #: max upload size of one instrument mesh (or zip), bytes.
    max_mesh_bytes: int = Field(200 * 1024 * 1024, ge=1)
    #: tracking state of a track id (`/v1/estimate` with `track_id`) expires this long after its
    #: last frame set, s (the next frame set then starts the track afresh).
    track_ttl_s: int = Field(300, ge=1)
    #: rig calibration (`/v1/rigs`): frame sets kept, and needed before the first solve
    #: (`toolsight.calibration.online.RigCalibrationConfig`; min_frame_sets <= window).
    rig_window: int = Field(12, ge=1, le=100)
    rig_min_frame_sets: int = Field(3, ge=1, le=100)
    #: Prometheus port of a worker process (0 = no metrics server).
    worker_metrics_port: int = Field(0, ge=0, le=65535)

    # --- request limits (413 beyond them) ----------------------------------------------------
    #: views per frame set.
    max_views: int = Field(16, ge=1)
    #: pixels (width x height) of one image; checked from the header before decoding.
    max_pixels_per_view: int = Field(4096 * 4096, ge=1)
    #: bytes of one estimate request body (multipart, all parts).
    max_request_bytes: int = Field(128 * 1024 * 1024, ge=1024)
    #: faces of an uploaded mesh (422 beyond: decimate it first).
    max_mesh_faces: int = Field(2_000_000, ge=4)
    #: largest uncompressed/compressed size ratio of a zip member (zip bombs -> 422).
    max_zip_ratio: float = Field(200.0, gt=1)

    # --- auth (services/gateway/auth.py) -------------------------------------------------------
    #: API keys: entries `<scopes>:<key>` separated by commas or newlines, scopes `estimate`,
    #: `admin` or `admin+estimate`; keys of 16+ characters. None configured = auth disabled.
    api_keys: SecretStr = SecretStr("")
    #: a file with more entries (one per line, `#` comments), e.g. a mounted secret.
    api_keys_file: Path | None = None
    #: refuse to start without API keys (production).
    require_auth: bool = False
    #: /healthz, /readyz, /metrics and the OpenAPI docs open without a key.
    public_health: bool = True
    #: shared token the pipeline worker sends to the stage services (`X-Internal-Token`);
    #: None = stages trust the cluster network (they bind loopback by default).
    internal_token: SecretStr | None = None
    #: a file holding the internal token (a mounted secret), used when `internal_token` is
    #: empty (compose generates one into a shared volume)
    internal_token_file: Path | None = None

    # --- backpressure and deadlines -----------------------------------------------------------
    #: estimate jobs queued or running at once; beyond -> 429 with Retry-After.
    max_queued_jobs: int = Field(32, ge=1)
    #: the Retry-After of a 429 / 503, s.
    retry_after_s: int = Field(2, ge=1)
    #: a job not finished this long after submission is dropped (status expired), s; a request
    #: may ask for less (`deadline_s`).
    job_deadline_s: float = Field(300.0, gt=0)
    #: connect timeout of a stage call, s (a stage that is down fails fast).
    stage_connect_timeout_s: float = Field(2.0, gt=0)
    #: how long the worker retries a stage that cannot be reached before failing with 503, s.
    stage_retry_s: float = Field(3.0, ge=0)
    #: a synchronous estimate gets 503 at once when no pipeline worker was seen this long
    #: (> the heartbeat period claim_idle_ms / 3), s.
    worker_liveness_s: float = Field(30.0, gt=0)
    #: period of the templates worker's re-queueing of unfinished registrations from the model
    #: store (recovers registrations lost with Redis), s.
    registry_resync_s: float = Field(30.0, gt=0)
    #: the gateway's /readyz also probes every stage's /readyz (and reads `toolsight serve`'s
    #: supervision record): 503 naming a stage that does not answer within
    #: `stage_probe_timeout_s`, or a supervised child that is down.
    readiness_probes_stages: bool = True
    #: bound of one stage health probe of the gateway's /readyz, s.
    stage_probe_timeout_s: float = Field(1.0, gt=0, le=30)

    @field_validator("log_level")
    @classmethod
    def _level(cls, v: str) -> str:
        v = v.upper()
        if v not in ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"):
            raise ValueError(f"log_level must be DEBUG/INFO/WARNING/ERROR/CRITICAL, got {v!r}")
        return v

    @field_validator("template_views")
    @classmethod
    def _views(cls, v: int) -> int:
        if v not in (12, 42, 162, 642, 2562):
            raise ValueError(f"template_views must be 12, 42, 162, 642 or 2562, got {v}")
        return v

    @field_validator(
        "templates_url", "proposals_url", "association_url", "coarse_pose_url", "refinement_url"
    )
    @classmethod
    def _urls(cls, v: str) -> str:
        urls = [u.strip().rstrip("/") for u in v.split(",") if u.strip()]
        if not urls or any(not u.startswith(("http://", "https://")) for u in urls):
            raise ValueError(f"needs one or more comma-separated http(s) URLs, got {v!r}")
        return ",".join(urls)

    @model_validator(mode="after")
    def _auth(self) -> Settings:
        # fails fast on a malformed entry or an unreadable file
        keys = read_api_keys(self.api_keys.get_secret_value(), self.api_keys_file)
        if self.require_auth and not keys:
            raise ValueError(
                "require_auth is set but no API keys are configured "
                "(TOOLSIGHT_API_KEYS or TOOLSIGHT_API_KEYS_FILE)"
            )
        return self

    def urls(self, stage: str) -> list[str]:
        """Replica URLs of a stage ("proposals", ...)."""
        return str(getattr(self, f"{stage}_url")).split(",")

    def heartbeat_s(self) -> float:
        """The period of a queue worker's heartbeat (`JobQueue.heartbeat`): a third of
        `claim_idle_ms`, so a running job is re-claimed before it counts as idle, s."""
        return max(self.claim_idle_ms / 3000, 0.05)

    def key(self, *parts: str) -> str:
        """A Redis key in this namespace: `<namespace>:<part>:<part>...`."""
        return ":".join((self.namespace, *parts))


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings (read from the environment once)."""
    return Settings()
