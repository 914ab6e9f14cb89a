#!/usr/bin/env bash
# Build a local Debian bookworm + Python 3.11 base image without any image registry:
# debootstrap a minimal root file system, then `docker import` it.
#
#   deploy/docker/base-image.sh [IMAGE]        (default IMAGE: mintrl-base:bookworm)
#   docker build --build-arg BASE_IMAGE=mintrl-base:bookworm ...
#
# The root file system tarball is cached in $MINTRL_CACHE_DIR (default /var/cache/mintrl) and
# reused when present; delete it to rebuild. Needs root, debootstrap and a Debian mirror
# ($DEBIAN_MIRROR, default http://deb.debian.org/debian).
set -euo pipefail
IMAGE=${1:-mintrl-base:bookworm}
CACHE=${MINTRL_CACHE_DIR:-/var/cache/mintrl}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
DOCKER=${DOCKER:-docker}
TARBALL="$CACHE/base-bookworm-python3.tar"

if "$DOCKER" image inspect "$IMAGE" >/dev/null 2>&1; then
  echo "base image $IMAGE exists"
  exit 0
fi
if [ ! -s "$TARBALL" ]; then
  mkdir -p "$CACHE"
  root=$(mktemp -d /tmp/mintrl-rootfs.XXXXXX)
  trap 'rm -rf "$root"' EXIT
  echo "debootstrap bookworm into $root (about a minute)"
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    bookworm "$root" "$MIRROR" >"$CACHE/debootstrap.log" 2>&1 \
    || { tail -20 "$CACHE/debootstrap.log" >&2; exit 1; }
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root"/tmp/*
  tar -C "$root" --numeric-owner -cf "$TARBALL.part" .
  mv "$TARBALL.part" "$TARBALL"
fi
"$DOCKER" import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'ENV LANG=C.UTF-8' \
  --change 'CMD ["/bin/bash"]' \
  "$TARBALL" "$IMAGE" >/dev/null
echo "base image $IMAGE imported from $TARBALL"
