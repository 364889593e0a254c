#!/usr/bin/env bash
# Build the deployment's images from Debian packages and the Python package index alone (no image
# registry): a Debian base made with debootstrap and `docker import`, then the project image on it.
#
#   deploy/build-images.sh            (what `make images` runs)
#
# Environment:
#   DEBIAN_MIRROR   Debian archive to debootstrap from (default: the first Debian URI this machine's
#                   apt uses); a snapshot such as http://snapshot.debian.org/archive/debian/20250520T000000Z
#                   rebuilds the same base on any day
#   DEBIAN_SUITE    the Debian release (default bookworm: the python3.11 the pins were made with)
#   TORCH           cpu (default) or a CUDA build such as cu128 (the GPU overlay's image)
#   EYESURG_TAG     the project image's tag (default: the version in pyproject.toml, "-cuda" for CUDA)
#   BUILD_CPUS      CPUs the build may use (default 1: the machine keeps running what it runs)
#   PIP_CERT        the CA bundle pip trusts in the build (default: this machine's, which may hold a
#                   TLS-inspecting proxy's CA); used only while installing, never left in the image
#
# The base image is tagged with the suite and the Release date of the mirror it came from, so a
# newer point release makes a new base instead of changing an old one; it is rebuilt only when
# that tag is missing.  The project image holds one virtual environment (the pinned
# requirements.txt less the development tools), the code and the trained models, and serves
# every service: the container's command names it.
set -euo pipefail
shopt -s inherit_errexit  # a failing step inside $(build_base) stops the build too

ROOT="$(cd "$(dirname "$0")/.." && pwd)"
SUITE="${DEBIAN_SUITE:-bookworm}"
TORCH="${TORCH:-cpu}"
CPUS="${BUILD_CPUS:-1}"
VERSION="$(sed -n 's/^version = "\(.*\)"/\1/p' "$ROOT/pyproject.toml" | head -1)"
TAG="${EYESURG_TAG:-$VERSION$([ "$TORCH" = cpu ] || echo "-$TORCH")}"
CTX="$ROOT/build/image-context"
# The base packages: Python 3.11 with venv and pip's certificate store; nothing else is needed at run time.
PACKAGES="python3.11 python3.11-venv ca-certificates"

command -v docker >/dev/null || { echo "build-images.sh: docker is required" >&2; exit 2; }
docker info >/dev/null 2>&1 || { echo "build-images.sh: the Docker daemon is not running (start dockerd)" >&2; exit 2; }

mirror() {
  if [ -n "${DEBIAN_MIRROR:-}" ]; then echo "$DEBIAN_MIRROR"; return; fi
  local uri
  uri="$(cat /etc/apt/sources.list /etc/apt/sources.list.d/*.sources /etc/apt/sources.list.d/*.list 2>/dev/null |
    grep -oE 'https?://[^ ]+/debian/?( |$)' | grep -v security | head -1 | tr -d ' ' || true)"
  echo "${uri:-http://deb.debian.org/debian}"
}

build_base() {
  local mirror release_date base
  mirror="$(mirror)"
  release_date="$(curl -fsS "${mirror%/}/dists/$SUITE/Release" | sed -n 's/^Date: //p')"
  [ -n "$release_date" ] || { echo "build-images.sh: no Release file for $SUITE at $mirror" >&2; exit 2; }
  base="eyesurg-base:$SUITE-$(date -u -d "$release_date" +%Y%m%d)"
  if docker image inspect "$base" >/dev/null 2>&1; then
    echo "$base"
    return
  fi
  command -v debootstrap >/dev/null || { echo "build-images.sh: debootstrap is required (apt-get install debootstrap)" >&2; exit 2; }
  root="$(mktemp -d /tmp/eyesurg-rootfs.XXXXXX)"  # global: the trap runs after the function returns
  trap 'rm -rf "$root"' EXIT  # build_base runs in $(...): its own shell, whose exit this is
  echo "build-images.sh: debootstrap $SUITE from $mirror (Release of $release_date)" >&2
  nice debootstrap --variant=minbase "$SUITE" "$root" "$mirror" >&2
  # The packages with apt in the new system (debootstrap's --include does not resolve dependencies fully).
  printf 'deb %s %s main\n' "$mirror" "$SUITE" >"$root/etc/apt/sources.list"
  cp /etc/resolv.conf "$root/etc/resolv.conf"
  chroot "$root" /usr/bin/env DEBIAN_FRONTEND=noninteractive sh -c \
    "apt-get update -qq && nice apt-get install -y -qq --no-install-recommends $PACKAGES && apt-get clean" >&2
  : >"$root/etc/resolv.conf"
  # What the image does not need: package lists and caches, documentation, logs of the bootstrap.
  rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb \
    "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/locale/* "$root"/var/log/* \
    "$root"/tmp/*
  tar --numeric-owner --sort=name --mtime="$release_date" -C "$root" -c . |
    docker import \
      --change 'ENV LANG=C.UTF-8 PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
      --change 'CMD ["/bin/bash"]' \
      --message "debootstrap --variant=minbase $SUITE $mirror ($release_date)" - "$base" >&2
  echo "$base"
}

stage_context() {
  # Only what the image needs: a clean context whatever else the working tree holds.
  rm -rf "$CTX"
  mkdir -p "$CTX/wheels"
  cp "$ROOT"/requirements.txt "$ROOT"/pyproject.toml "$ROOT"/README.md "$CTX/"
  for d in shared services eyesurg deploy models; do
    tar -C "$ROOT" --exclude=__pycache__ --exclude='*.pyc' --exclude='deploy/zenoh/tls/certs' -c "$d" | tar -C "$CTX" -x
  done
  cp "${PIP_CERT:-/etc/ssl/certs/ca-certificates.crt}" "$CTX/pip-ca.pem"
  # A CPU build of torch kept on this machine spares the download (and the CUDA build pip would pick).
  if [ "$TORCH" = cpu ] && ls /opt/wheels/torch-*+cpu-*.whl >/dev/null 2>&1; then
    cp /opt/wheels/torch-*+cpu-*.whl "$CTX/wheels/"
  fi
}

BASE="$(build_base)"
stage_context
echo "build-images.sh: eyesurg:$TAG on $BASE (torch: $TORCH)"
started=$(date +%s)
DOCKER_BUILDKIT=0 nice docker build \
  --network host \
  --cpu-period 100000 --cpu-quota $((CPUS * 100000)) \
  --build-arg BASE="$BASE" --build-arg TORCH="$TORCH" --build-arg VERSION="$VERSION" \
  --label org.opencontainers.image.version="$VERSION" \
  -f "$CTX/deploy/Dockerfile" -t "eyesurg:$TAG" "$CTX"
echo "build-images.sh: eyesurg:$TAG built in $(($(date +%s) - started)) s," \
  "$(docker image inspect -f '{{.Size}}' "eyesurg:$TAG" | awk '{printf "%.2f GB", $1 / 1e9}')"
