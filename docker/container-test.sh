#!/usr/bin/env bash
# Container round trip (target of `make container-test`): build the image with podman, start it,
# wait for /readyz, run docker/smoke.py against it, check the process is non-root, print the image
# size, and stop/remove the container on exit.
#
# Environment knobs:
#   IMAGE=swarm-planner:local  BASE_IMAGE=localhost/debian-bookworm:slim (built by make-base.sh if missing;
#   set BASE_IMAGE=python:3.11-slim where a registry is reachable)  HOST_PORT=8001  READY_TIMEOUT_S=120
#   SKIP_BUILD=1 (reuse an existing image)  PYTHON=python3
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/.." && pwd)"
export CONTAINERS_CONF="${CONTAINERS_CONF:-$HERE/containers.conf}"

IMAGE="${IMAGE:-swarm-planner:local}"
BASE_IMAGE="${BASE_IMAGE:-localhost/debian-bookworm:slim}"
HOST_PORT="${HOST_PORT:-8001}"
READY_TIMEOUT_S="${READY_TIMEOUT_S:-120}"
PYTHON="${PYTHON:-python3}"
URL="http://127.0.0.1:${HOST_PORT}"
NAME="swarm-planner-test-$$"

fail() { echo "container-test: FAIL: $*" >&2; exit 1; }
log() { echo "container-test: $*"; }

command -v podman >/dev/null || fail "podman not installed (apt-get install -y podman buildah debootstrap runc)"

# ---------------------------------------------------------------- 1) build
if [[ "${SKIP_BUILD:-0}" != 1 ]]; then
    if [[ "$BASE_IMAGE" == localhost/* ]] && ! podman image exists "$BASE_IMAGE"; then
        log "base image $BASE_IMAGE missing, building it"
        BASE_IMAGE_TAG="$BASE_IMAGE" bash "$HERE/make-base.sh"
    fi
    build_args=(-f "$HERE/Dockerfile" --format docker -t "$IMAGE" --build-arg "BASE_IMAGE=$BASE_IMAGE")
    # host CA bundle + pip.conf pointing at it (HTTPS goes through a proxy whose CA the host trusts)
    if [[ -r /etc/ssl/certs/ca-certificates.crt ]]; then
        build_args+=(-v /etc/ssl/certs/ca-certificates.crt:/etc/host-ca.crt:ro -v "$HERE/pip.conf:/etc/pip.conf:ro")
    fi
    log "building $IMAGE (base $BASE_IMAGE)"
    t0=$(date +%s)
    nice -n 10 podman build "${build_args[@]}" "$ROOT" >/tmp/container-test-build.$$.log 2>&1 || {
        tail -40 /tmp/container-test-build.$$.log >&2; fail "podman build failed (log /tmp/container-test-build.$$.log)"; }
    rm -f /tmp/container-test-build.$$.log
    log "build took $(( $(date +%s) - t0 )) s"
fi
podman image exists "$IMAGE" || fail "image $IMAGE does not exist"

# ---------------------------------------------------------------- 2) run
if "$PYTHON" - "$HOST_PORT" <<'EOF'
import socket, sys
s = socket.socket()
try:
    s.bind(("127.0.0.1", int(sys.argv[1])))
except OSError:
    sys.exit(0)   # in use
sys.exit(1)
EOF
then fail "port 127.0.0.1:$HOST_PORT is already in use (set HOST_PORT)"; fi

cleanup() {
    local rc=$?
    if podman container exists "$NAME" 2>/dev/null; then
        if [[ $rc != 0 ]]; then
            echo "container-test: --- last container logs ---" >&2
            podman logs --tail 40 "$NAME" >&2 2>&1 || true
        fi
        podman stop -t 5 "$NAME" >/dev/null 2>&1 || true
        podman rm -f -v "$NAME" >/dev/null 2>&1 || true
        log "container $NAME removed"
    fi
    exit $rc
}
trap cleanup EXIT INT TERM

# --no-healthcheck: podman schedules HEALTHCHECK with systemd timers, which this machine lacks;
# the image's check command is run once with podman exec below instead. Anonymous /data volume removed with the container.
t_start=$(date +%s.%N)
CID="$(podman run -d --name "$NAME" --no-healthcheck -p "127.0.0.1:${HOST_PORT}:8000" \
        ${PLANNER_API_KEY:+-e PLANNER_API_KEY} "$IMAGE")" || fail "podman run failed"
log "started container ${CID:0:12} on $URL"

# ---------------------------------------------------------------- 3) wait for /readyz
ready=0
for _ in $(seq 1 $(( READY_TIMEOUT_S * 2 ))); do
    if [[ "$(podman inspect --format '{{.State.Running}}' "$NAME" 2>/dev/null)" != true ]]; then
        fail "container exited before becoming ready"
    fi
    if "$PYTHON" -c "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('$URL/readyz', timeout=2).status == 200 else 1)" 2>/dev/null; then
        ready=1; break
    fi
    sleep 0.5
done
[[ $ready == 1 ]] || fail "/readyz not 200 within ${READY_TIMEOUT_S} s"
startup=$("$PYTHON" -c "import time; print(f'{time.time() - $t_start:.1f}')")
log "ready after ${startup} s (podman run -> /readyz 200)"

# the image's own HEALTHCHECK command, run once inside the container
hc_json="$(podman image inspect --format '{{json .Config.Healthcheck}}' "$IMAGE")"
mapfile -d '' hc_cmd < <("$PYTHON" -c '
import json, sys
t = (json.loads(sys.argv[1]) or {}).get("Test") or []
cmd = t[1:] if t[:1] == ["CMD"] else (["sh", "-c", t[1]] if t[:1] == ["CMD-SHELL"] else [])
sys.stdout.write("".join(a + "\0" for a in cmd))' "$hc_json")
if (( ${#hc_cmd[@]} == 0 )); then
    fail "image $IMAGE has no HEALTHCHECK (built without --format docker?)"
fi
podman exec "$NAME" "${hc_cmd[@]}" || fail "HEALTHCHECK command (GET /healthz inside the container) failed"
log "HEALTHCHECK command: healthy"

# ---------------------------------------------------------------- 4) smoke checks
"$PYTHON" "$HERE/smoke.py" "$URL" || fail "smoke checks failed"

# ---------------------------------------------------------------- 5) non-root
uid="$(podman exec "$NAME" id -u)"
[[ "$uid" =~ ^[0-9]+$ && "$uid" != 0 ]] || fail "container process runs as uid '$uid' (want non-root)"
pid1_uid="$(podman top "$NAME" huser 2>/dev/null | awk 'NR==2 {print $1}')" || true
log "non-root: exec uid=$uid${pid1_uid:+, main process host user=$pid1_uid}"

# ---------------------------------------------------------------- 6) image size
size="$(podman image inspect --format '{{.Size}}' "$IMAGE")"
log "image $IMAGE size: $size bytes ($(( size / 1024 / 1024 )) MiB)"

log "PASS (startup ${startup} s, image ${size} bytes)"
