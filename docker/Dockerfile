# swarm-planner service image (multi-stage, CPU torch).
#
# Build context is the repository root:
#   podman build -f docker/Dockerfile --format docker -t swarm-planner:local .
# On the build machines (no registry, local wheels), see docker/README-container.md:
#   --build-arg BASE_IMAGE=localhost/debian-bookworm:base -v /opt/wheels:/opt/wheels:ro \
#   -v /etc/ssl/certs/ca-certificates.crt:/etc/host-ca.crt:ro -v PIPCONF:/etc/pip.conf:ro
#
# Both stages start FROM the same BASE_IMAGE so the venv's python symlink
# (/usr/bin/python3 on Debian, /usr/local/bin/python3 on python:3.11-slim) is valid in the final image.
# The base must provide Python 3.11 with the venv module (the torch CPU wheel is cp311).

ARG BASE_IMAGE=python:3.11-slim

# ---------------------------------------------------------------- build stage
FROM ${BASE_IMAGE} AS build

# Torch CPU build. If a folder with a torch wheel is mounted at /opt/wheels it is used
# (PIP_FIND_LINKS) and TORCH_INDEX_URL is not contacted; otherwise pip uses TORCH_INDEX_URL
# as an extra index (PyTorch's CPU index by default). PyPI alone would serve the CUDA build.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG WHEEL_DIR=/opt/wheels

ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DEFAULT_TIMEOUT=180 \
    PYTHONDONTWRITEBYTECODE=1

RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

# 1) torch alone: the heaviest layer, changes only with TORCH_VERSION.
RUN set -eu; \
    if ls "${WHEEL_DIR}"/torch-"${TORCH_VERSION}"+cpu-*.whl >/dev/null 2>&1; then \
        echo "torch: using local wheel from ${WHEEL_DIR}"; \
        export PIP_FIND_LINKS="${WHEEL_DIR}"; set --; \
    elif [ -n "${TORCH_INDEX_URL}" ]; then \
        echo "torch: using index ${TORCH_INDEX_URL}"; set -- --extra-index-url "${TORCH_INDEX_URL}"; \
    else set --; fi; \
    pip install "$@" "torch==${TORCH_VERSION}+cpu"; \
    python -c 'import torch; print("torch", torch.__version__)'

# 2) the remaining runtime dependencies, read from pyproject.toml (changes only with pyproject).
COPY pyproject.toml /src/pyproject.toml
RUN set -eu; \
    python -c 'import tomllib; deps = tomllib.load(open("/src/pyproject.toml", "rb"))["project"]["dependencies"]; print("\n".join(d for d in deps if not d.replace(" ", "").startswith("torch")))' \
        > /tmp/requirements.txt; \
    cat /tmp/requirements.txt; \
    if [ -d "${WHEEL_DIR}" ]; then export PIP_FIND_LINKS="${WHEEL_DIR}"; fi; \
    pip install -r /tmp/requirements.txt

# 3) the project itself (no dependency resolution: everything is already installed).
#    README.md is optional in the context (pyproject names it; a stub is written when absent).
#    Slimming (about 250 MB): torch's C++ headers, cmake files, C++ test binaries (torch/test, torch/bin
#    except torch_shm_manager), the packages' own test suites, and pip/setuptools (the venv is read-only).
COPY pyproject.toml README.md* /src/
COPY planner/ /src/planner/
COPY service/ /src/service/
RUN set -eu; \
    [ -f /src/README.md ] || echo "# swarm-planner" > /src/README.md; \
    pip install --no-deps /src; \
    pip check; \
    sp="$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"; \
    rm -rf "$sp/torch/include" "$sp/torch/share/cmake" "$sp/torch/test"; \
    find "$sp/torch/bin" -mindepth 1 ! -name torch_shm_manager -exec rm -rf {} +; \
    find "$sp" -depth -type d -name tests ! -path "$sp/torch/*" -exec rm -rf {} +; \
    python -m pip uninstall -q -y pip setuptools wheel 2>/dev/null || true; \
    rm -rf "$sp"/_distutils_hack "$sp"/distutils-precedence.pth; \
    python -c 'import planner, service.app, torch, numpy, scipy, osqp, fastapi, uvicorn, matplotlib, prometheus_client, orjson, threadpoolctl, safetensors; print("ok", torch.__version__)'

# ---------------------------------------------------------------- final stage
FROM ${BASE_IMAGE} AS final

LABEL org.opencontainers.image.title="swarm-planner" \
      org.opencontainers.image.description="Hybrid warm-start planner for spacecraft swarms (FastAPI service)"

ARG APP_UID=10001
RUN set -eu; \
    groupadd --gid "${APP_UID}" planner; \
    useradd --uid "${APP_UID}" --gid planner --home-dir /app --no-create-home \
            --shell /usr/sbin/nologin planner; \
    mkdir -p /app /data; chown planner:planner /data

COPY --from=build /opt/venv /opt/venv
# shipped trained models (the folder must exist in the build context). The training code writes
# model.safetensors with mode 0600 (atomic temp-file write); the service runs as uid 10001, so make
# everything world-readable (read-only: owned by root).
COPY --chown=root:root models/ /app/models/
RUN chmod -R a+rX,go-w /app/models

# Service settings (pydantic-settings, prefix PLANNER_). PLANNER_API_KEY is deliberately unset:
# pass it at run time (-e PLANNER_API_KEY=...) to enable key checks.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    LANG=C.UTF-8 \
    MPLCONFIGDIR=/tmp/matplotlib \
    PLANNER_HOST=0.0.0.0 \
    PLANNER_PORT=8000 \
    PLANNER_WORKERS=2 \
    PLANNER_QUEUE_SIZE=64 \
    PLANNER_STORE_PATH=/data/jobs.sqlite \
    PLANNER_RESULT_TTL_S=3600 \
    PLANNER_MODEL_DIR=/app/models \
    PLANNER_MAX_AGENTS=50 \
    PLANNER_MAX_HORIZON=400 \
    PLANNER_MAX_BODY_BYTES=1000000

WORKDIR /app
USER planner:planner
VOLUME /data
EXPOSE 8000

# HEALTHCHECK needs the docker image format with podman (podman build --format docker).
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; url = 'http://127.0.0.1:%s/healthz' % os.environ.get('PLANNER_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(url, timeout=4).status == 200 else 1)"]

# exec: uvicorn becomes PID 1 and receives SIGTERM directly.
CMD ["sh", "-c", "exec planner serve --host \"$PLANNER_HOST\" --port \"$PLANNER_PORT\""]
