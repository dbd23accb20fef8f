# The whole toolsight stack on one workstation: `docker compose up --build`, then
# http://127.0.0.1:8000/docs (gateway). Ports, modules and env names are checked against the code by
# tests/services/test_deploy.py. User ONNX files: put them in ./models (or set TOOLSIGHT_MODELS_HOST_DIR).
name: toolsight

x-env: &env
  TOOLSIGHT_REDIS_URL: redis://redis:6379/0
  TOOLSIGHT_MODEL_STORE: /data/model_store
  TOOLSIGHT_MODELS_DIR: /models
  TOOLSIGHT_NAMESPACE: toolsight
  TOOLSIGHT_LOG_LEVEL: INFO
  TOOLSIGHT_HOST: 0.0.0.0
  TOOLSIGHT_TEMPLATES_URL: http://templates:8001
  TOOLSIGHT_PROPOSALS_URL: http://proposals:8002
  TOOLSIGHT_ASSOCIATION_URL: http://association:8003
  TOOLSIGHT_COARSE_POSE_URL: http://coarse-pose:8004
  TOOLSIGHT_REFINEMENT_URL: http://refinement:8005
  # auth off unless set in the calling shell: gateway API keys ("admin+estimate:<key>", ...)
  TOOLSIGHT_API_KEYS: ${TOOLSIGHT_API_KEYS:-}
  # the token the worker sends to the stages (they refuse calls without it): generated once
  # into the internal-token volume by the internal-token service, unless set in the shell
  TOOLSIGHT_INTERNAL_TOKEN: ${TOOLSIGHT_INTERNAL_TOKEN:-}
  TOOLSIGHT_INTERNAL_TOKEN_FILE: /data/secrets/internal_token

# the tag is pyproject.toml's version; the image holds the locked set of uv.lock with the CPU ONNX
# Runtime (the GPU variant, ONNX_EXTRA=onnx-gpu, is for deploy/k8s/overlays/gpu)
x-toolsight: &toolsight
  image: toolsight:0.1.0
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      ONNX_EXTRA: onnx
  restart: unless-stopped
  volumes:
    - model-store:/data/model_store
    - internal-token:/data/secrets
    - ${TOOLSIGHT_MODELS_HOST_DIR:-./models}:/models:ro

x-ready: &ready
  interval: 10s
  timeout: 5s
  retries: 5
  start_period: 120s

x-redis-healthy: &redis-healthy
  redis:
    condition: service_healthy
  internal-token:
    condition: service_completed_successfully

services:
  # one-shot: writes a random internal token into the shared volume (kept across restarts)
  internal-token:
    <<: *toolsight
    restart: "no"
    command: ["python", "-c", "import pathlib, secrets; p = pathlib.Path('/data/secrets/internal_token'); p.exists() or p.write_text(secrets.token_urlsafe(32)); p.chmod(0o600)"]

  redis:
    image: redis:7.4.2-alpine
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--save", ""]
    volumes:
      - redis-data:/data
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  templates:
    <<: *toolsight
    command: ["uvicorn", "services.templates.app:app", "--host", "0.0.0.0", "--port", "8001"]
    environment: {<<: *env, TOOLSIGHT_PORT: "8001"}
    expose: ["8001"]
    healthcheck:
      <<: *ready
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8001/readyz', timeout=4)"]
    depends_on: *redis-healthy

  proposals:
    <<: *toolsight
    command: ["uvicorn", "services.proposals.app:app", "--host", "0.0.0.0", "--port", "8002"]
    environment: {<<: *env, TOOLSIGHT_PORT: "8002"}
    expose: ["8002"]
    healthcheck:
      <<: *ready
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8002/readyz', timeout=4)"]
    depends_on: *redis-healthy

  association:
    <<: *toolsight
    command: ["uvicorn", "services.association.app:app", "--host", "0.0.0.0", "--port", "8003"]
    environment: {<<: *env, TOOLSIGHT_PORT: "8003"}
    expose: ["8003"]
    healthcheck:
      <<: *ready
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8003/readyz', timeout=4)"]
    depends_on: *redis-healthy

  coarse-pose:
    <<: *toolsight
    command: ["uvicorn", "services.coarse_pose.app:app", "--host", "0.0.0.0", "--port", "8004"]
    environment: {<<: *env, TOOLSIGHT_PORT: "8004"}
    expose: ["8004"]
    healthcheck:
      <<: *ready
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8004/readyz', timeout=4)"]
    depends_on: *redis-healthy

  refinement:
    <<: *toolsight
    command: ["uvicorn", "services.refinement.app:app", "--host", "0.0.0.0", "--port", "8005"]
    environment: {<<: *env, TOOLSIGHT_PORT: "8005"}
    expose: ["8005"]
    healthcheck:
      <<: *ready
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8005/readyz', timeout=4)"]
    depends_on: *redis-healthy

  gateway:
    <<: *toolsight
    command: ["uvicorn", "services.gateway.app:app", "--host", "0.0.0.0", "--port", "8000"]
    environment: {<<: *env, TOOLSIGHT_PORT: "8000"}
    ports: ["127.0.0.1:8000:8000"]
    healthcheck:
      <<: *ready
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
    depends_on: *redis-healthy

  # the pipeline worker consumes the job stream and calls the stage services over REST
  worker:
    <<: *toolsight
    command: ["python", "-m", "services.worker"]
    environment: *env
    depends_on:
      redis: {condition: service_healthy}
      internal-token: {condition: service_completed_successfully}
      templates: {condition: service_healthy}
      proposals: {condition: service_healthy}
      association: {condition: service_healthy}
      coarse-pose: {condition: service_healthy}
      refinement: {condition: service_healthy}

  # the templates worker consumes the registration stream and renders/caches templates
  templates-worker:
    <<: *toolsight
    command: ["python", "-m", "services.templates.worker"]
    environment: *env
    depends_on:
      redis: {condition: service_healthy}
      internal-token: {condition: service_completed_successfully}
      templates: {condition: service_healthy}

volumes:
  model-store:
  redis-data:
  internal-token:
