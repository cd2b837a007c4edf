# One image for every auxrl service of docker-compose.yml: the MLflow server, the Ray head (which
# also runs the driver, `auxrl submit`) and the Ray workers. PostgreSQL uses the official image.
#
#   scripts/build-image                        # what was built and run here (docs/cluster.md)
#   docker compose build                       # CPU torch (the default)
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml build   # CUDA torch, see README
#
# BASE: python:3.11-slim, or where no registry answers the equivalent scripts/build-image makes from
# Debian 12 packages (auxrl-base:bookworm). Everything goes into the virtual environment /opt/venv, so
# the steps are the same on both (Debian's own python3 refuses system-wide pip installs, PEP 668).
ARG BASE=python:3.11-slim
FROM ${BASE}

# CPU wheels by default; the GPU variant passes a CUDA index (e.g. https://download.pytorch.org/whl/cu128).
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# torch==2.13.0: the version the project pins (pyproject.toml); installed first, so that the project's
# install below finds it satisfied instead of pulling PyPI's CUDA build.
ARG TORCH_VERSION=2.13.0

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RAY_USAGE_STATS_ENABLED=0 VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH

# docker/build/: what scripts/build-image staged from the building machine (its CPU torch wheel, the CA
# its pip trusts); empty but for its README otherwise. Used by this layer and the project's, then removed.
COPY docker/build/ /tmp/build/
RUN python3 -m venv /opt/venv \
    && if [ -f /tmp/build/pip-ca.crt ]; then export PIP_CERT=/tmp/build/pip-ca.crt; fi \
    && if ls /tmp/build/wheels/torch-${TORCH_VERSION}+cpu-*.whl >/dev/null 2>&1; then \
         pip install /tmp/build/wheels/torch-${TORCH_VERSION}+cpu-*.whl; \
       else pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"; fi

WORKDIR /opt/auxrl
COPY pyproject.toml README.md ./
COPY workers ./workers
COPY orchestrator ./orchestrator
COPY dashboards ./dashboards
COPY commands ./commands
COPY auxrl ./auxrl
COPY benchmarks/results/rates.json ./benchmarks/results/rates.json
# [cluster]: Ray's dashboard, the PostgreSQL driver and the basic-auth app of the MLflow server.
RUN if [ -f /tmp/build/pip-ca.crt ]; then export PIP_CERT=/tmp/build/pip-ca.crt; fi \
    && pip install -e ".[cluster]" && rm -rf /tmp/build
COPY experiments ./experiments
COPY cluster.env ./

# Unprivileged at run time; /shared is the volume Tune's storage_path lives on (every node).
RUN useradd --create-home --uid 1000 auxrl && mkdir -p /shared /mlartifacts /mlflow-auth \
    && chown auxrl /shared /mlartifacts /mlflow-auth
USER auxrl
