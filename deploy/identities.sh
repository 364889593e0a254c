#!/usr/bin/env bash
# Carry a host's Zenoh identities from the robot computer, where the init service made the
# deployment's credentials, to the host that runs those services (the three-computer deployment).
#
#   robot computer:   deploy/identities.sh export gpu-host > gpu-host.tar      (or oct-host)
#   GPU workstation:  deploy/identities.sh import gpu-host < gpu-host.tar
#                     ZENOH_ROUTER=tcp/<robot-computer>:7447 docker compose --profile gpu-host up
#
# The archive holds passwords (and for gpu-host the operator token): move it like a key and delete
# it once imported.  Each identity lands in the compose volume of its own container only.
# Environment: COMPOSE_PROJECT_NAME (default eyesurg, the compose file's name), EYESURG_TAG.
set -euo pipefail

usage() { echo "usage: $0 export|import robot-host|oct-host|gpu-host" >&2; exit 2; }
[ $# -eq 2 ] || usage
case "$2" in
  robot-host) ids="robot" ;;
  oct-host) ids="oct camera" ;;
  gpu-host) ids="inference gateway" ;;
  *) usage ;;
esac
project="${COMPOSE_PROJECT_NAME:-eyesurg}"
version="$(sed -n 's/^version = "\(.*\)"/\1/p' "$(dirname "$0")/../pyproject.toml" | head -1)"
image="eyesurg:${EYESURG_TAG:-$version}"
mounts=()
for id in $ids; do mounts+=(-v "${project}_id-$id:/secrets/$id"); done

case "$1" in
  export)
    for id in $ids; do
      docker volume inspect "${project}_id-$id" >/dev/null 2>&1 ||
        { echo "$0: no volume ${project}_id-$id here: has the init service run (docker compose up init)?" >&2; exit 1; }
    done
    # shellcheck disable=SC2086  # one directory per identity
    docker run --rm "${mounts[@]}" --entrypoint tar "$image" -C /secrets -c $ids
    ;;
  import)
    for id in $ids; do
      docker volume create --label com.docker.compose.project="$project" \
        --label com.docker.compose.volume="id-$id" "${project}_id-$id" >/dev/null
    done
    docker run --rm -i "${mounts[@]}" --entrypoint tar "$image" -C /secrets -x
    echo "$0: imported $ids into the volumes of compose project $project" >&2
    ;;
  *) usage ;;
esac
