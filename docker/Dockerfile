# syntax=docker/dockerfile:1
#
# d2t2 trainer / worker image: the `d2t2` CLI with torch, Lightning, MLflow and Ray.
# The same image runs the MLflow server, the Ray head and workers and the evaluation worker
# (docker/compose.yaml), so every node of a cluster has the same Python packages.
#
#   docker build -f docker/Dockerfile -t d2t2:0.1.0 .                  # CPU torch
#   docker build -f docker/Dockerfile -t d2t2:0.1.0-cu128 \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .   # CUDA torch
#
# CUDA: the PyTorch CUDA wheels carry their own CUDA runtime, so the slim base is enough; the
# host needs the NVIDIA driver and the NVIDIA Container Toolkit (`docker run --gpus all`).
# BASE_IMAGE takes any Debian or Ubuntu image whose `python3` is 3.11+ and has the venv
# module (e.g. nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04 with python3-venv added).
# See docs/deploy.md.

ARG BASE_IMAGE=python:3.11-slim-trixie
FROM ${BASE_IMAGE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG RAY_VERSION=2.61.0
ARG PSYCOPG_VERSION=3.3.10
ARG PIP_VERSION=26.3
ARG D2T2_UID=1000
# A folder of wheels pip looks in besides the index, e.g. a local torch build mounted into the
# build (docker/build-check.sh: `--volume DIR:/wheels --build-arg PIP_FIND_LINKS=/wheels`). A
# build argument, not ENV: it holds for the RUN steps only and stays out of the image.
ARG PIP_FIND_LINKS=""

LABEL org.opencontainers.image.title="d2t2" \
      org.opencontainers.image.description="Offline RL training service (D2T2 and baselines): trainer, Ray node, MLflow server, evaluation worker" \
      org.opencontainers.image.licenses="Apache-2.0"

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

SHELL ["/bin/bash", "-o", "pipefail", "-c"]

# torch first, from the index that picks its build (CPU by default), so `pip install .` below
# finds torch satisfied instead of pulling PyPI's default (CUDA) build.
RUN python3 -m venv /opt/venv \
    && pip install "pip==${PIP_VERSION}" \
    && pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"

# The package, plus what the services need beyond the library: Ray's dashboard and client
# server (ray[default,client], same version as the cluster), the PostgreSQL driver for the
# MLflow server's backend store.
COPY pyproject.toml README.md /tmp/d2t2-src/
COPY src /tmp/d2t2-src/src
RUN pip install "/tmp/d2t2-src" \
        "ray[default,client,tune]==${RAY_VERSION}" \
        "psycopg[binary]==${PSYCOPG_VERSION}" \
    && rm -rf /tmp/d2t2-src \
    && d2t2 --version

# Configs (d2t2.config.config_root() reads $D2T2_CONF), the sweep files beside them (where
# `d2t2 sweep NAME` looks; docker/compose.yaml mounts ../sweeps over them, so edits need no
# rebuild) and the health check.
COPY conf /opt/d2t2/conf
COPY sweeps /opt/d2t2/sweeps
COPY docker/healthcheck.py /opt/d2t2/healthcheck.py

RUN groupadd --gid "${D2T2_UID}" d2t2 \
    && useradd --create-home --uid "${D2T2_UID}" --gid "${D2T2_UID}" --shell /bin/bash d2t2 \
    && mkdir -p /work /data/d2t2 /data/minari /data/mlartifacts \
    && chown -R d2t2:d2t2 /work /data \
    && ln -s /opt/d2t2/sweeps /work/sweeps

# GIT_PYTHON_REFRESH: the image has no git; MLflow looks for a repository to tag each run with
# and GitPython would print a 20-line warning about the missing executable on every run.
ENV D2T2_CONF=/opt/d2t2/conf \
    D2T2_HOME=/data/d2t2 \
    MINARI_DATASETS_PATH=/data/minari \
    MPLBACKEND=Agg \
    GIT_PYTHON_REFRESH=quiet

USER ${D2T2_UID}:${D2T2_UID}
WORKDIR /work

# Healthy = the CLI's environment imports, and the MLflow server named by
# $MLFLOW_TRACKING_URI (if it is one) answers /health.
HEALTHCHECK --interval=60s --timeout=15s --start-period=30s --retries=3 \
    CMD ["python", "/opt/d2t2/healthcheck.py"]

ENTRYPOINT ["d2t2"]
CMD ["--help"]
