#!/usr/bin/env bash
# Build a minimal Debian bookworm base image from Debian's own package mirror and load it into the
# local docker daemon: for machines that can reach a Debian mirror but no image registry.
#
#   docker/make-base-image.sh [TAG]            # default TAG: equigq/debian:bookworm
#   MIRROR=http://deb.debian.org/debian docker/make-base-image.sh
#
# Then build the service on it:  docker build --build-arg BASE_IMAGE=equigq/debian:bookworm ...
#
# Needs root, debootstrap and a running docker daemon. The rootfs is debootstrap's "minbase"
# variant (apt, dpkg, coreutils; ~75 MB): the Dockerfile installs what the service needs, exactly
# as it does on debian:bookworm-slim, so both bases go through the same build steps.
set -euo pipefail

TAG="${1:-equigq/debian:bookworm}"
SUITE="${SUITE:-bookworm}"
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
SECURITY_MIRROR="${SECURITY_MIRROR:-http://deb.debian.org/debian-security}"

[ "$(id -u)" = 0 ] || { echo "make-base-image.sh: run as root (debootstrap needs it)" >&2; exit 1; }
command -v debootstrap >/dev/null || { echo "make-base-image.sh: apt-get install -y debootstrap" >&2; exit 1; }
docker info >/dev/null 2>&1 || { echo "make-base-image.sh: no docker daemon (start dockerd)" >&2; exit 1; }

ROOTFS="$(mktemp -d /tmp/equigq-rootfs.XXXXXX)"
trap 'rm -rf "$ROOTFS"' EXIT

debootstrap --variant=minbase --arch=amd64 "$SUITE" "$ROOTFS" "$MIRROR"

cat > "$ROOTFS/etc/apt/sources.list" <<EOF
deb $MIRROR $SUITE main
deb $MIRROR $SUITE-updates main
deb $SECURITY_MIRROR $SUITE-security main
EOF
# What debian:*-slim does: no docs, man pages or recommends in images, smaller layers.
cat > "$ROOTFS/etc/dpkg/dpkg.cfg.d/docker-slim" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
EOF
echo 'APT::Install-Recommends "false";' > "$ROOTFS/etc/apt/apt.conf.d/99no-recommends"
rm -rf "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/usr/share/doc/* \
       "$ROOTFS"/usr/share/man/* "$ROOTFS"/var/log/*.log "$ROOTFS"/tmp/*

# Sorted, owner-normalised, fixed-mtime tar: the same packages give the same layer bytes.
tar --sort=name --numeric-owner --mtime='2025-01-01 00:00:00Z' -C "$ROOTFS" -c . \
  | docker import \
      --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
      --change 'CMD ["/bin/bash"]' \
      --message "debootstrap --variant=minbase $SUITE $MIRROR" - "$TAG"
docker image inspect --format '{{.Id}} {{.Size}}' "$TAG"
