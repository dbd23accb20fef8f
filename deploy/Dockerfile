# One image for every toolsight service and worker; the command picks the process
# (docker-compose.yml and deploy/k8s/ set it per service). It installs exactly the locked set of
# uv.lock, like scripts/setup.sh (without the dev group and the viz extra). Build from the
# repository root, with the tag matching pyproject.toml's version:
#   docker build -f deploy/Dockerfile -t toolsight:0.1.0 .
# GPU variant (onnxruntime-gpu instead of onnxruntime; the two clash and are never both installed):
#   docker build -f deploy/Dockerfile --build-arg ONNX_EXTRA=onnx-gpu -t toolsight:0.1.0-gpu .

# -- build: the locked virtual environment in /opt/venv -----------------------------------------
FROM python:3.11.11-slim-bookworm AS build

# the ONNX Runtime extra of pyproject.toml: `onnx` (CPU) or `onnx-gpu` (CUDA)
ARG ONNX_EXTRA=onnx

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    UV_PYTHON=/usr/local/bin/python3.11 \
    UV_PYTHON_DOWNLOADS=never \
    UV_PROJECT_ENVIRONMENT=/opt/venv \
    UV_COMPILE_BYTECODE=1 \
    UV_LINK_MODE=copy \
    UV_NO_CACHE=1

# uv itself is pinned and comes from PyPI (the same version as scripts/setup.sh)
RUN pip install uv==0.13.15

WORKDIR /src
# dependencies first (their own layer: rebuilt only when pyproject.toml or uv.lock change);
# --locked fails when uv.lock does not match pyproject.toml
COPY pyproject.toml uv.lock ./
RUN uv sync --locked --no-dev --no-install-project --extra services --extra "${ONNX_EXTRA}"

# then the library itself, as a regular (non-editable) install: the runtime image needs none of
# its sources (the wheel holds `toolsight` only; the services are copied as sources below)
COPY README.md LICENSE ./
COPY toolsight ./toolsight
RUN uv sync --locked --no-dev --no-editable --extra services --extra "${ONNX_EXTRA}"

# -- runtime ------------------------------------------------------------------------------------
FROM python:3.11.11-slim-bookworm

# headless EGL rendering: Mesa llvmpipe on CPU nodes (NVIDIA EGL comes from the container
# toolkit on GPU nodes, with NVIDIA_DRIVER_CAPABILITIES including "graphics")
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
       libegl1 libegl-mesa0 libgbm1 libgl1-mesa-dri libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

# the venv first on PATH: `uvicorn ...`, `python -m services...` and `toolsight` run from it
ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    TOOLSIGHT_HOST=0.0.0.0 \
    TOOLSIGHT_MODEL_STORE=/data/model_store \
    TOOLSIGHT_MODELS_DIR=/models \
    PYTHONPATH=/app

COPY --from=build /opt/venv /opt/venv

# the services run from their sources (not part of the wheel): /app/services, importable as
# `services` from any working directory through PYTHONPATH=/app
WORKDIR /app
COPY services ./services
RUN useradd --system --uid 10001 --home-dir /app toolsight \
    && mkdir -p /data/model_store /data/secrets /models \
    && chown -R toolsight /data
USER 10001

EXPOSE 8000 8001 8002 8003 8004 8005
CMD ["uvicorn", "services.gateway.app:app", "--host", "0.0.0.0", "--port", "8000"]
