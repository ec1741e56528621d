# swarm-planner service image (multi-stage, no torch: the service runs its networks in numpy).
#
# Build context is the repository root:
#   podman build -f docker/Dockerfile --format docker -t swarm-planner:local .
# On the build machines (no registry), see docker/README-container.md:
#   --build-arg BASE_IMAGE=localhost/debian-bookworm:slim \
#   -v /etc/ssl/certs/ca-certificates.crt:/etc/host-ca.crt:ro -v PIPCONF:/etc/pip.conf:ro
#
# Both stages start FROM the same BASE_IMAGE so the venv's python symlink
# (/usr/bin/python3 on Debian, /usr/local/bin/python3 on python:3.11-slim) is valid in the final image.
# The base must provide Python 3.11 with the venv module.

ARG BASE_IMAGE=python:3.11-slim

# ---------------------------------------------------------------- build stage
FROM ${BASE_IMAGE} AS build

ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DEFAULT_TIMEOUT=180 \
    PYTHONDONTWRITEBYTECODE=1

# strip (binutils), in the build stage only: the wheels' shared libraries carry symbol tables that only a
# debugger reads.
RUN set -eu; \
    if ! command -v strip >/dev/null; then \
        apt-get update -q; DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends binutils; \
        rm -rf /var/lib/apt/lists/*; \
    fi

RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

# 1) the runtime dependencies, read from pyproject.toml (this layer changes only with pyproject).
COPY pyproject.toml /src/pyproject.toml
RUN set -eu; \
    python -c 'import tomllib; print("\n".join(tomllib.load(open("/src/pyproject.toml", "rb"))["project"]["dependencies"]))' \
        > /tmp/requirements.txt; \
    cat /tmp/requirements.txt; \
    pip install -r /tmp/requirements.txt

# 2) the project itself with its shipped models (package data), no dependency resolution.
#    README.md is optional in the context (pyproject names it; a stub is written when absent).
#    Slimming: the dependencies' own test suites; symbol tables of shared libraries (not of those auditwheel
#    patched, with an RPATH or in a *.libs folder: strip breaks their patched layout); pip/setuptools (the
#    venv is read-only at run time); the bytecode of modules the service never imports (prune_bytecode.py,
#    which first checks the slimmed venv: a guess, refinements and a plot in-process, then a real server's
#    /readyz and guess). Model files are made world-readable: the service runs as uid 10001 and training
#    writes them 0600.
COPY pyproject.toml README.md* /src/
COPY planner/ /src/planner/
COPY service/ /src/service/
COPY docker/prune_bytecode.py /tmp/prune_bytecode.py
RUN set -eu; \
    [ -f /src/README.md ] || echo "# swarm-planner" > /src/README.md; \
    pip install --no-deps /src; \
    pip check; \
    sp="$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"; \
    find "$sp" -depth -type d -name tests -exec rm -rf {} +; \
    find "$sp" -type f -name '*.so*' ! -path '*.libs/*' -exec sh -c \
        'for f; do readelf -d "$f" | grep -qE "RPATH|RUNPATH" || strip --strip-unneeded "$f"; done' sh {} +; \
    python -m pip uninstall -q -y pip setuptools wheel 2>/dev/null || true; \
    rm -rf "$sp"/_distutils_hack "$sp"/distutils-precedence.pth; \
    chmod -R a+rX,go-w "$sp/planner/models"; \
    cd /tmp && MPLCONFIGDIR=/tmp/matplotlib python /tmp/prune_bytecode.py; rm -rf /tmp/prune_bytecode.py /tmp/matplotlib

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

# Service settings (pydantic-settings, prefix PLANNER_). The guess models ship inside the package
# (PLANNER_MODEL_DIR overrides them). PLANNER_API_KEY is deliberately unset: pass it at run time
# (-e PLANNER_API_KEY=...) to enable key checks.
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
