# One image for every auxrl service of docker-compose.yml: the MLflow server, the Ray head (which
# also runs the driver, `auxrl submit`) and the Ray workers. PostgreSQL uses the official image.
#
#   docker compose build                       # CPU torch (the default)
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml build   # CUDA torch, see README
FROM python:3.11-slim

# CPU wheels by default; the GPU variant passes a CUDA index (e.g. https://download.pytorch.org/whl/cu128).
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# torch==2.13.0: the version the project pins (pyproject.toml); installed first from TORCH_INDEX so
# that the project's install below finds it satisfied instead of pulling PyPI's CUDA build.
ARG TORCH_VERSION=2.13.0

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RAY_USAGE_STATS_ENABLED=0

RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"

WORKDIR /opt/auxrl
COPY pyproject.toml README.md ./
COPY workers ./workers
COPY orchestrator ./orchestrator
COPY dashboards ./dashboards
COPY commands ./commands
# [cluster]: Ray's dashboard, the PostgreSQL driver and the basic-auth app of the MLflow server.
RUN pip install -e ".[cluster]"
COPY experiments ./experiments
COPY cluster.env ./

# Unprivileged at run time; /shared is the volume Tune's storage_path lives on (every node).
RUN useradd --create-home --uid 1000 auxrl && mkdir -p /shared /mlartifacts /mlflow-auth \
    && chown auxrl /shared /mlartifacts /mlflow-auth
USER auxrl
