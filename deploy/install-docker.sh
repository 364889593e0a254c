#!/usr/bin/env bash
# What `make images` and `make test-deploy` need on a Debian 12 machine, from Debian's packages only:
# the Docker engine (docker.io), debootstrap, and Compose v2 (`docker compose`).  Bookworm ships only
# Compose v1, so the v2 plugin comes from Debian 13's docker-compose package, fetched with apt into a
# private directory (the system's sources stay as they are) and installed with dpkg: a static Go
# binary that needs nothing newer than bookworm's libc.  Starts dockerd if it is not running.
# Run as root; does nothing that is already done.
set -euo pipefail
SUITE13="${DEBIAN13_SUITE:-trixie}"
need=()
command -v dockerd >/dev/null || need+=(docker.io)
command -v debootstrap >/dev/null || need+=(debootstrap)
if [ ${#need[@]} -gt 0 ]; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}"
fi
if ! docker compose version >/dev/null 2>&1; then
  mirror="$(grep -ohE 'https?://[^ ]+/debian/?( |$)' /etc/apt/sources.list /etc/apt/sources.list.d/* 2>/dev/null |
    grep -v security | head -1 | tr -d ' ' || true)"
  dir="$(mktemp -d)"
  trap 'rm -rf "$dir"' EXIT
  mkdir -p "$dir/lists/partial" "$dir/cache/archives/partial"
  echo "deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] ${mirror:-http://deb.debian.org/debian} $SUITE13 main" \
    >"$dir/sources.list"
  opts=(-o Dir::Etc::sourcelist="$dir/sources.list" -o Dir::Etc::sourceparts=- -o Dir::State::Lists="$dir/lists"
    -o Dir::Cache="$dir/cache" -o APT::Sandbox::User=root)
  apt-get "${opts[@]}" update -qq
  (cd "$dir" && apt-get "${opts[@]}" download docker-compose)
  dpkg -i "$dir"/docker-compose_*.deb
fi
if ! docker info >/dev/null 2>&1; then
  (dockerd >/var/log/dockerd.log 2>&1 &)
  for _ in $(seq 1 30); do docker info >/dev/null 2>&1 && break; sleep 1; done
  docker info >/dev/null 2>&1 || { echo "install-docker.sh: dockerd did not start (/var/log/dockerd.log)" >&2; exit 1; }
fi
docker compose version
