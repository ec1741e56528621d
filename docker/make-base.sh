#!/usr/bin/env bash
# Build the local base image localhost/debian-bookworm:slim without a registry:
# debootstrap (minbase bookworm) + python3 python3-venv ca-certificates, without docs, man pages and locales.
# Idempotent: does nothing when the image already exists (FORCE=1 rebuilds).
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
export CONTAINERS_CONF="${CONTAINERS_CONF:-$HERE/containers.conf}"

IMAGE="${BASE_IMAGE_TAG:-localhost/debian-bookworm:slim}"
SUITE="${SUITE:-bookworm}"
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
# No python3-pip: the image builds its own venv (python3 -m venv brings pip from python3-venv's wheels).
PKGS="python3,python3-venv,ca-certificates"

if [[ "${FORCE:-0}" != 1 ]] && podman image exists "$IMAGE"; then
    echo "make-base: $IMAGE already exists, skipping (FORCE=1 to rebuild)"
    exit 0
fi

for tool in debootstrap podman; do
    command -v "$tool" >/dev/null || { echo "make-base: '$tool' not found (apt-get install -y podman buildah debootstrap runc)" >&2; exit 1; }
done
[[ "$(id -u)" == 0 ]] || { echo "make-base: debootstrap needs root" >&2; exit 1; }

ROOTFS="$(mktemp -d /tmp/bookworm-rootfs.XXXXXX)"
cleanup() { rm -rf --one-file-system "$ROOTFS"; }
trap cleanup EXIT

start=$(date +%s)
echo "make-base: debootstrap --variant=minbase --include=$PKGS $SUITE -> $ROOTFS"
debootstrap --variant=minbase --include="$PKGS" "$SUITE" "$ROOTFS" "$MIRROR" >"$ROOTFS.log" 2>&1 || {
    tail -30 "$ROOTFS.log" >&2; echo "make-base: debootstrap failed (log: $ROOTFS.log)" >&2; exit 1; }

# slim down: package caches, lists, docs, man pages, message catalogues (the image runs with LANG=C.UTF-8)
rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/cache/apt/*.bin \
       "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/usr/share/doc/* "$ROOTFS"/usr/share/man/* \
       "$ROOTFS"/usr/share/info/* "$ROOTFS"/usr/share/locale/* "$ROOTFS"/var/log/*.log "$ROOTFS"/tmp/* 2>/dev/null || true
pyver="$(chroot "$ROOTFS" python3 -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
[[ "$pyver" == 3.11 ]] || { echo "make-base: expected python 3.11 in base, got $pyver (the Dockerfile targets CPython 3.11)" >&2; exit 1; }

tar -C "$ROOTFS" --numeric-owner -c . | podman import \
    --change 'ENV LANG=C.UTF-8' \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["/bin/bash"]' \
    - "$IMAGE" >/dev/null 2>&1
rm -f "$ROOTFS.log"
echo "make-base: built $IMAGE (python $pyver) in $(( $(date +%s) - start )) s, size $(podman image inspect --format '{{.Size}}' "$IMAGE") bytes"
